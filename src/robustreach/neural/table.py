"""Tabulated functions of the state on a tensor grid, with multilinear interpolation.

The neural checkpoint stores the uncertain model's fields this way: the fields are sampled on a grid over
only the state dimensions they depend on (found by perturbing each dimension), so the checkpoint is one
self-contained file that needs neither the ensemble's code nor its weights. For the pendulum (fields of
both dims) that is a 201 x 201 x 8 array; for a Dubins car (fields of the heading only) a 201 x 5 array.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..interpolation import Interpolator, NodeAxes
from ..systems.base import StateDomain


TABLE_MAX_POINTS = 2_000_000  # nodes of one table: 16 MB a field column in float64


def detect_dependencies(fn: Callable[[Tensor], Tensor], domain: StateDomain, generator: torch.Generator,
                        samples: int = 512, tol: float = 1e-6) -> list[int]:
    """State dimensions on which ``fn`` (states ``(B, n)`` -> ``(B, C)``) changes, by resampling one dim at a time."""
    x = domain.sample(samples, generator=generator)
    base = fn(x)
    scale = 1.0 + float(base.abs().max())
    dims = []
    for i in range(domain.dim):
        xi = x.clone()
        xi[:, i] = domain.sample(samples, generator=generator)[:, i]
        if float((fn(xi) - base).abs().max()) > tol * scale:
            dims.append(i)
    return dims


def table_axes(domain: StateDomain, dims: list[int], resolution: int, max_points: int) -> list[Tensor]:
    """Grid nodes for each tabulated dim: ``linspace(lo, hi)`` or, if periodic, ``resolution`` nodes on ``[lo, hi)``."""
    if dims:
        resolution = max(2, min(resolution, int(max_points ** (1.0 / len(dims)))))
    axes = []
    for i in dims:
        lo, hi = domain.lo[i], domain.hi[i]
        if domain.periodic[i]:
            axes.append(lo + (hi - lo) * torch.arange(resolution, dtype=torch.float64) / resolution)
        else:
            axes.append(torch.linspace(lo, hi, resolution, dtype=torch.float64))
    return axes


class StateTable:
    """Values ``(r_1, ..., r_k, C)`` at the nodes of a grid over dims ``dims`` of the state.

    Interpolation is multilinear; periodic dims wrap around, other dims are clamped to the grid (constant
    extrapolation outside the domain). Dims not in ``dims`` are ignored (the function does not depend on them).
    """

    def __init__(self, dims: list[int], axes: list[Tensor], periodic: list[bool], values: Tensor) -> None:
        if len(dims) != len(axes) or values.ndim != len(axes) + 1:
            raise ValueError("table dims, axes and values disagree")
        self.dims, self.axes, self.periodic = list(dims), [a.double() for a in axes], list(periodic)
        self.values = values.float()

    @classmethod
    def tabulate(cls, fn: Callable[[Tensor], Tensor], domain: StateDomain, generator: torch.Generator,
                 resolution: int = 201, max_points: int = TABLE_MAX_POINTS) -> "StateTable":
        """Sample ``fn`` (``(B, n)`` -> ``(B, C)``) on a grid over the dims it depends on."""
        dims = detect_dependencies(fn, domain, generator)
        axes = table_axes(domain, dims, resolution, max_points)
        # Dims the function ignores are held at the domain centre.
        centre = torch.tensor([(a + b) / 2 for a, b in zip(domain.lo, domain.hi)], dtype=torch.float32)
        if dims:
            mesh = torch.meshgrid(*axes, indexing="ij")
            pts = centre.repeat(mesh[0].numel(), 1)
            for k, i in enumerate(dims):
                pts[:, i] = mesh[k].reshape(-1).float()
            shape = [len(a) for a in axes]
        else:
            pts, shape = centre.unsqueeze(0), []
        # Small chunks: fn may be an ensemble whose activations are chunk x width x members floats.
        vals = torch.cat([fn(pts[j:j + 8192]) for j in range(0, pts.shape[0], 8192)])
        return cls(dims, axes, [domain.periodic[i] for i in dims], vals.reshape(*shape, -1))

    def __call__(self, x: Tensor) -> Tensor:
        """Interpolated values ``(B, C)`` at states ``(B, n)``."""
        vals = self.values.to(x.device)
        if not self.dims:
            return vals.reshape(1, -1).expand(x.shape[0], -1).to(x.dtype)
        lows, fracs, sizes = [], [], []
        for k, i in enumerate(self.dims):
            ax = self.axes[k].to(x.device)
            r = ax.numel()
            step = (ax[1] - ax[0]) if r > 1 else torch.tensor(1.0, dtype=ax.dtype)
            pos = (x[:, i].double() - ax[0]) / step
            if self.periodic[k]:
                pos = torch.remainder(pos, r)
            else:
                pos = pos.clamp(0, r - 1)
            low = pos.floor().clamp(max=r - 1)
            lows.append(low.long())
            fracs.append((pos - low).to(x.dtype))
            sizes.append(r)
        flat = vals.reshape(-1, vals.shape[-1])
        out = torch.zeros(x.shape[0], flat.shape[-1], dtype=x.dtype, device=x.device)
        k = len(self.dims)
        for corner in range(2 ** k):
            index = torch.zeros_like(lows[0])
            weight = torch.ones_like(fracs[0])
            for d in range(k):
                up = (corner >> d) & 1
                idx = lows[d] + up
                idx = torch.remainder(idx, sizes[d]) if self.periodic[d] else idx.clamp(max=sizes[d] - 1)
                index = index * sizes[d] + idx
                weight = weight * (fracs[d] if up else 1 - fracs[d])
            out = out + weight.unsqueeze(-1) * flat[index].to(x.dtype)
        return out

    def lookup_np(self, x: np.ndarray) -> np.ndarray:
        """:meth:`__call__` in numpy (float64) through the grid's interpolator: the filter's fast path."""
        if not self.dims:
            return np.broadcast_to(self.values.double().numpy().reshape(1, -1), (x.shape[0], self.values.shape[-1]))
        if getattr(self, "_np", None) is None:
            lo = tuple(float(a[0]) for a in self.axes)
            hi = tuple(float(a[0] + (a[1] - a[0]) * len(a)) if p else float(a[-1])
                       for a, p in zip(self.axes, self.periodic))
            axes = NodeAxes(lo, hi, tuple(len(a) for a in self.axes), tuple(self.periodic))
            self._np = (Interpolator(axes), self.values.double().numpy().reshape(-1, self.values.shape[-1]))
        interp, flat = self._np
        return interp.interpolate(flat, np.ascontiguousarray(x[:, self.dims], dtype=np.float64), outside="clip")

    def state_dict(self) -> dict:
        return {"dims": self.dims, "axes": [a.clone() for a in self.axes], "periodic": self.periodic,
                "values": self.values.clone()}

    @classmethod
    def from_state_dict(cls, d: dict) -> "StateTable":
        return cls(list(d["dims"]), list(d["axes"]), list(d["periodic"]), d["values"])
