"""A Cartesian state grid with periodic dimensions."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..systems.base import StateDomain

if TYPE_CHECKING:  # a loaded grid value needs no torch; only the tensor methods import it
    import torch
    from torch import Tensor


@dataclass(frozen=True)
class Grid:
    """An axis-aligned grid of ``shape`` nodes over ``[lo, hi]``.

    A periodic axis of ``N`` nodes covers ``[lo, hi)`` with spacing ``(hi - lo) / N`` (the node at ``hi``
    would duplicate the one at ``lo``); a non-periodic axis includes both ends, spacing ``(hi - lo) / (N - 1)``.
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in self.hi))
        object.__setattr__(self, "shape", tuple(int(v) for v in self.shape))
        object.__setattr__(self, "periodic", tuple(bool(v) for v in self.periodic))
        if not len(self.lo) == len(self.hi) == len(self.shape) == len(self.periodic):
            raise ValueError("grid lo, hi, shape and periodic need one entry per dimension")
        for i, (a, b, n) in enumerate(zip(self.lo, self.hi, self.shape)):
            if not b > a:
                raise ValueError(f"grid dimension {i} is empty: [{a}, {b}]")
            if n < 5:
                raise ValueError(f"grid dimension {i} has {n} nodes; the upwind stencils need at least 5")

    @classmethod
    def from_domain(cls, domain: StateDomain, shape: Sequence[int] | int) -> "Grid":
        """The grid over a system's state domain, periodic where the domain is."""
        shape = (int(shape),) * domain.dim if isinstance(shape, int) else tuple(shape)
        if len(shape) != domain.dim:
            raise ValueError(f"grid shape {shape} has {len(shape)} dimensions; the domain has {domain.dim}")
        return cls(domain.lo, domain.hi, shape, domain.periodic)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def num_points(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacing(self) -> tuple[float, ...]:
        return tuple((b - a) / (n if p else n - 1) for a, b, n, p in zip(self.lo, self.hi, self.shape, self.periodic))

    def axes_np(self) -> list[np.ndarray]:
        """Node coordinates per axis (float64)."""
        return [a + h * np.arange(n, dtype=np.float64) for a, h, n in zip(self.lo, self.spacing, self.shape)]

    def axes(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> list[Tensor]:
        """Node coordinates per axis as tensors (``dtype`` defaults to float32)."""
        import torch

        dtype = torch.float32 if dtype is None else dtype
        return [torch.as_tensor(a, dtype=dtype, device=device) for a in self.axes_np()]

    def points(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Tensor:
        """All nodes as a ``(num_points, ndim)`` tensor in C order (the last axis varies fastest)."""
        import torch

        mesh = torch.meshgrid(*self.axes(device, dtype), indexing="ij")
        return torch.stack([m.reshape(-1) for m in mesh], dim=-1)

    def describe(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi), "shape": list(self.shape), "periodic": list(self.periodic)}
