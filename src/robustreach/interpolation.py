"""Multilinear interpolation of node tables on a regular grid, in numpy: the one interpolator that grid
values, the neural checkpoint's field tables and any other tabulated function share."""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

OUTSIDE_MODES = ("raise", "clip")
# A query this close to a node (in cells) is read as the node itself: a state on a grid node gets the node's
# stored value exactly, not a 1e-16 blend (V = 0 on a conservative edge must not read as safe).
NODE_SNAP = 1e-9


class RegularAxes(Protocol):
    """What the interpolator needs of a grid (:class:`robustreach.grid.Grid` and :class:`NodeAxes` have it)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]

    @property
    def ndim(self) -> int: ...

    @property
    def spacing(self) -> tuple[float, ...]: ...


@dataclass(frozen=True)
class NodeAxes:
    """Regular nodes over ``[lo, hi]`` (periodic axes: ``[lo, hi)``), with no solver constraints on their count."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def spacing(self) -> tuple[float, ...]:
        return tuple((b - a) / (n if p else max(n - 1, 1))
                     for a, b, n, p in zip(self.lo, self.hi, self.shape, self.periodic))


class Interpolator:
    """Locates states on a grid: flat indices of the ``2^n`` surrounding nodes and their weights.

    Periodic axes wrap (the cell between the last node and ``hi`` interpolates towards the first node).
    A state beyond a non-periodic bound raises a ``ValueError`` naming the dimension
    (``outside="raise"``) or is clamped to the bound (``"clip"``); states within a round-off
    tolerance of a bound are always clamped.
    """

    def __init__(self, grid: RegularAxes, names: Sequence[str] | None = None) -> None:
        self.grid = grid
        self.names = tuple(names) if names is not None else tuple(f"x{i}" for i in range(grid.ndim))
        self.lo = np.asarray(grid.lo, dtype=np.float64)
        self.hi = np.asarray(grid.hi, dtype=np.float64)
        self.inv_h = 1.0 / np.asarray(grid.spacing, dtype=np.float64)
        self.size = np.asarray(grid.shape, dtype=np.int64)
        self.periodic = np.asarray(grid.periodic, dtype=bool)
        self.bounded = ~self.periodic
        self.tol = 1e-6 * (self.hi - self.lo)
        self.strides = np.asarray([int(np.prod(grid.shape[i + 1:])) for i in range(grid.ndim)], dtype=np.int64)
        # Corner c takes the upper node along axis d where bit d of c is set.
        self.bits = np.asarray(list(itertools.product((0, 1), repeat=grid.ndim)), dtype=np.int64)  # (K, n)
        self._axis = np.arange(grid.ndim)
        # Plain-Python copies for the single-state path (numpy call overhead dominates at B = 1).
        self._py = list(zip(grid.lo, grid.hi, (1.0 / h for h in grid.spacing), grid.shape, grid.periodic,
                            (1e-6 * (b - a) for a, b in zip(grid.lo, grid.hi)), self.strides.tolist()))
        self._bits_py = [tuple(row) for row in self.bits.tolist()]

    def check(self, x: np.ndarray, outside: str) -> np.ndarray:
        """Clamp (or reject) coordinates beyond the non-periodic bounds; ``x`` is ``(B, n)``."""
        if outside not in OUTSIDE_MODES:
            raise ValueError(f"outside must be one of {OUTSIDE_MODES}, got {outside!r}")
        if not np.isfinite(x).all():
            raise ValueError("states must be finite (got NaN or inf)")
        below, above = x < self.lo - self.tol, x > self.hi + self.tol
        bad = (below | above) & self.bounded
        if outside == "raise" and bad.any():
            b, d = np.argwhere(bad)[0]
            raise ValueError(f"state {b} is outside the grid in dimension {d} ({self.names[d]}): {x[b, d]:.6g} "
                             f"not in [{self.lo[d]:.6g}, {self.hi[d]:.6g}]; pass outside='clip' to clamp")
        return np.where(self.bounded, np.clip(x, self.lo, self.hi), x)

    def locate(self, x: np.ndarray, outside: str = "raise") -> tuple[np.ndarray, np.ndarray]:
        """Flat node indices ``(B, K)`` and weights ``(B, K)`` (``K = 2^n``) for states ``(B, n)``."""
        x = self.check(x, outside)
        s = _snap(np.asarray((x - self.lo) * self.inv_h))
        i0 = np.floor(s)
        # Non-periodic: the last cell holds the upper bound. Periodic: wrap the cell index.
        i0 = np.where(self.bounded, np.clip(i0, 0, self.size - 2), i0)
        frac = s - i0
        i0 = i0.astype(np.int64) % self.size
        i1 = (i0 + 1) % self.size
        idx = np.stack([i0, i1], axis=-1)                        # (B, n, 2)
        wts = np.stack([1.0 - frac, frac], axis=-1)              # (B, n, 2)
        corner_idx = idx[:, self._axis, self.bits]               # (B, K, n)
        corner_w = wts[:, self._axis, self.bits]                 # (B, K, n)
        return corner_idx @ self.strides, corner_w.prod(axis=-1)

    def locate_one(self, x: Sequence[float], outside: str = "raise") -> tuple[list[int], np.ndarray]:
        """:meth:`locate` for one state in plain Python: corner flat indices and weights ``(K,)``."""
        lows, fracs, steps = [], [], []
        for d, (xd, (lo, hi, inv_h, size, periodic, tol, stride)) in enumerate(zip(x, self._py)):
            if not math.isfinite(xd):
                raise ValueError("states must be finite (got NaN or inf)")
            if not periodic and not lo <= xd <= hi:
                if outside == "raise" and not lo - tol <= xd <= hi + tol:
                    self.check(np.asarray([x], dtype=np.float64), outside)  # raises with the message
                xd = min(max(xd, lo), hi)
            s = (xd - lo) * inv_h
            if abs(s - round(s)) < NODE_SNAP:
                s = float(round(s))
            i0 = math.floor(s)
            if periodic:
                frac, i0 = s - i0, i0 % size
                step = stride * (1 - size) if i0 == size - 1 else stride  # wrap to node 0
            else:
                i0 = min(max(i0, 0), size - 2)
                frac, step = s - i0, stride
            lows.append(i0 * stride)
            fracs.append(frac)
            steps.append(step)
        base = sum(lows)
        flat, weights = [], []
        for bits in self._bits_py:
            idx, w = base, 1.0
            for b, f, st in zip(bits, fracs, steps):
                if b:
                    idx, w = idx + st, w * f
                else:
                    w *= 1.0 - f
            flat.append(idx)
            weights.append(w)
        return flat, np.asarray(weights)

    def interpolate(self, table: np.ndarray, x: np.ndarray, outside: str = "raise") -> np.ndarray:
        """Interpolate ``table`` (``(N,)`` or ``(N, C)``, C-order flat nodes) at ``x`` ``(B, n)``."""
        if x.shape[0] == 1:
            flat1, w1 = self.locate_one(x[0].tolist(), outside)
            return (w1 @ table[flat1])[None]
        flat, w = self.locate(x, outside)
        rows = table[flat]                                       # (B, K[, C])
        if rows.ndim == 2:
            return (rows * w).sum(axis=-1)
        return np.einsum("bk,bkc->bc", w, rows)


def _snap(s: np.ndarray) -> np.ndarray:
    """Cell coordinates within :data:`NODE_SNAP` of a node moved onto it, in place."""
    r = np.rint(s)
    near = np.abs(s - r) < NODE_SNAP
    s[near] = r[near]
    return s


def central_gradient(values: np.ndarray, grid: RegularAxes) -> np.ndarray:
    """Central-difference gradient on the nodes, ``(*shape, n)``; periodic axes wrap, edges one-sided."""
    out = []
    for axis, (h, periodic) in enumerate(zip(grid.spacing, grid.periodic)):
        if periodic:
            out.append((np.roll(values, -1, axis) - np.roll(values, 1, axis)) / (2 * h))
        else:
            out.append(np.gradient(values, h, axis=axis, edge_order=1))
    return np.stack(out, axis=-1)
