"""Local Lipschitz bounds of the tabulated rate field, for the held-step boxes: per cell, over a window of cells.

For a held control ``u`` the rate is ``g + d`` with ``g = f1 + f2 u`` and ``|d| <= delta = D1 + D2 |u|``,
all multilinear interpolants of node tables. Inside one cell the partial derivative of a multilinear
interpolant along axis ``k`` is a convex combination of the cell's edge differences along ``k`` over the
spacing (the same weights for every field), so per cell

    ``E1[i, k] = max over the cell's edges along k of (|dif f1_i| + |dif D1_i|) / h_k``,
    ``E2[i, j, k]`` likewise for ``f2_ij`` and ``D2_ij``,

give ``|d_k g_i| + |d_k delta_i| <= E1[i, k] + sum_j E2[i, j, k] |u_j|`` anywhere in the cell. The largest
``E`` over a box of cells bounds them on the box's union (convex), so for ``y, a`` there
``|g_i(y) - g_i(a)| + delta_i(y) - delta_i(a) <= sum_k M[i, k] |y_k - a_k|``, ``M = E1 + E2 |u|``: the
``M`` of :func:`~robustreach.grid.discrete_boxes.hold_boxes`. Beyond a non-periodic edge the interpolant is
clamped (constant along that axis), so a window that contains an edge cell also covers everything past it.

:class:`LocalLipschitz` keeps, per cell, the maximum of ``E`` over the cells within ``window`` cells of it
along each axis (float32, rounded up), and :meth:`LocalLipschitz.reach` which part of the state space (in
index coordinates) a window anchored in a cell is valid on. A ReLU ensemble with a sharp feature somewhere
then widens only the boxes near that feature, not every box of the grid, as global constants do.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from .grid import Grid


def _up32(t: Tensor) -> Tensor:
    """float64 -> float32, never below (so maxima of the float32 copies bound the true maxima)."""
    low = t.float()
    return torch.where(low.double() < t, torch.nextafter(low, torch.full_like(low, math.inf)), low)


def window_max(x: Tensor, axis: int, lo: int, hi: int, periodic: bool, out_len: int | None = None) -> Tensor:
    """``out[c] = max over o in [lo, hi] of x[c + o]`` along ``axis`` (indices wrap on a periodic axis; on
    others the terms outside ``x`` are left out). ``out_len``: the output's length along ``axis`` (default
    ``x``'s; at most it, and ``lo <= 0 <= hi``, so the ``o = 0`` term always exists)."""
    L = x.shape[axis]
    if periodic:
        out = x.clone()
        for o in range(lo, hi + 1):
            if o % L:
                out = torch.maximum(out, torch.roll(x, -o, axis))
        return out
    n_out = L if out_len is None else out_len
    out = x.narrow(axis, 0, n_out).clone()
    for o in range(lo, hi + 1):
        c0, c1 = max(0, -o), min(n_out, L - o)
        if o == 0 or c1 <= c0:
            continue
        part = out.narrow(axis, c0, c1 - c0)
        torch.maximum(part, x.narrow(axis, c0 + o, c1 - c0), out=part)
    return out


class LocalLipschitz:
    """Windowed per-cell bounds ``E1 (cells, n, n)`` and ``E2 (cells, n, m, n)`` of a grid's node fields.

    grid: the nodes; f1, D1 ``(N, n)``, f2, D2 ``(N, n, m)`` float64 node tables; window: per-axis
    half-widths in cells (at least 0). :meth:`at` gives ``M = E1 + E2 |u|`` at the cells of anchor states,
    :meth:`reach` the index-coordinate interval on which that ``M`` holds.
    """

    def __init__(self, grid: Grid, f1: Tensor, f2: Tensor, D1: Tensor, D2: Tensor, window: Sequence[int]) -> None:
        n = grid.ndim
        if len(window) != n or min(int(w) for w in window) < 0:
            raise ValueError(f"window needs {n} non-negative half-widths, got {tuple(window)}")
        self.grid, self.window = grid, tuple(int(w) for w in window)
        shape, per = tuple(grid.shape), tuple(grid.periodic)
        self.cells = tuple(s if p else s - 1 for s, p in zip(shape, per))
        self.e1 = self._table(shape, f1.reshape(*shape, n), D1.reshape(*shape, n))
        m = f2.shape[-1]
        self.e2 = self._table(shape, f2.reshape(*shape, n * m), D2.reshape(*shape, n * m)).reshape(-1, n, m, n)
        dev = f1.device
        self._strides = torch.tensor([math.prod(self.cells[d + 1:]) for d in range(n)], dtype=torch.int64, device=dev)
        self._cells = torch.tensor(self.cells, dtype=torch.int64, device=dev)
        self._win = torch.tensor(self.window, dtype=torch.float64, device=dev)
        self._per = torch.tensor(per, dtype=torch.bool, device=dev)
        # A window that wraps a whole periodic axis, or reaches a non-periodic edge cell, covers all of it.
        self._whole = torch.tensor([p and 2 * w + 1 >= c for p, w, c in zip(per, self.window, self.cells)],
                                   dtype=torch.bool, device=dev)

    def _table(self, shape: tuple[int, ...], f: Tensor, D: Tensor) -> Tensor:
        """``(cells, F, n)`` float32: per cell and component, the window maximum of the edge bounds along each axis."""
        grid, n = self.grid, self.grid.ndim
        out = torch.empty(*self.cells, f.shape[-1], n, dtype=torch.float32, device=f.device)
        for k, (h, periodic) in enumerate(zip(grid.spacing, grid.periodic)):
            if periodic:
                e = ((torch.roll(f, -1, k) - f).abs() + (torch.roll(D, -1, k) - D).abs()) / h
            else:
                e = (torch.diff(f, dim=k).abs() + torch.diff(D, dim=k).abs()) / h
            e = _up32(e)  # along k: one entry per cell (an edge); along the others: per node
            for a in range(n):
                w, p = self.window[a], grid.periodic[a]
                if a == k:
                    e = window_max(e, a, -w, w, p)
                else:  # cell c spans nodes c and c + 1
                    e = window_max(e, a, -w, w + 1, p, out_len=self.cells[a])
            out[..., k] = e
        return out.reshape(-1, f.shape[-1], n)

    def cell_of(self, s: Tensor) -> Tensor:
        """The cell ``(B, n)`` int64 of index coordinates ``s`` (clamped into the grid on non-periodic axes)."""
        c = torch.floor(s).long()
        return torch.where(self._per, torch.remainder(c, self._cells), c.clamp(min=0).minimum(self._cells - 1))

    def at(self, cell: Tensor, u_abs: Tensor) -> Tensor:
        """``M = E1 + E2 |u|`` ``(B, n, n)`` float64 at cells ``(B, n)`` for controls ``|u|`` ``(B, m)``."""
        flat = (cell * self._strides).sum(1)
        e1, e2 = self.e1[flat].double(), self.e2[flat].double()
        return e1 + torch.einsum("bijk,bj->bik", e2, u_abs)

    def reach(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """``(lo, hi)`` ``(B, n)``: index coordinates on which the window anchored at ``s``'s cell holds
        (unwrapped like ``s`` on periodic axes; infinite past a non-periodic edge the window reaches)."""
        c = torch.floor(s)
        last = (self._cells - 1).to(s.dtype)
        lo, hi = c - self._win, c + self._win + 1
        cc = c.clamp(min=0).minimum(last)  # the clamped anchor cell, on non-periodic axes
        lo = torch.where(self._per, lo, torch.where(cc - self._win <= 0, -math.inf, cc - self._win))
        hi = torch.where(self._per, hi, torch.where(cc + self._win >= last, math.inf, cc + self._win + 1))
        lo = torch.where(self._whole, -math.inf, lo)
        hi = torch.where(self._whole, math.inf, hi)
        return lo, hi

    @property
    def nbytes(self) -> int:
        return self.e1.numel() * 4 + self.e2.numel() * 4


def auto_window(grid: Grid, f1: Tensor, f2: Tensor, D1: Tensor, D2: Tensor, u_max: Tensor, h: float,
                quantile: float = 0.999) -> tuple[int, ...]:
    """Per-axis half-widths (cells) that hold a sub-step's enclosure from almost every node: the enclosure
    reaches about half a sub-step's motion from its anchor, ``(h / 2) |rate|`` (with margin), at the
    ``quantile`` of the nodes (so one outlier does not widen every window; the few nodes that move
    farther fall back to the global constants)."""
    rate = f1.abs() + torch.einsum("bnm,m->bn", f2.abs(), u_max) + D1 + torch.einsum("bnm,m->bn", D2, u_max)
    drop = min(rate.shape[0] - 1, max(1, int((1 - quantile) * rate.shape[0])))  # at least the largest one
    top = torch.kthvalue(rate, rate.shape[0] - drop, dim=0).values
    spacing = torch.tensor(grid.spacing, dtype=top.dtype, device=top.device)
    cells = (1.5 * 0.5 * h * top / spacing).ceil().long().clamp(min=1)
    return tuple(int(w) for w in cells.tolist())


__all__ = ["LocalLipschitz", "auto_window", "window_max"]
