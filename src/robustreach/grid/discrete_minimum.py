"""The minimum of a grid function over boxes of states: the conservative look-up of the discrete solver.

``multilinear``: the exact minimum over the box of the multilinear interpolant of the node values.
Within one cell the interpolant is linear along each axis, so over ``box & cell`` its minimum lies at a
vertex; over the whole box the candidates are the points whose coordinates are, per axis, a box end or
a grid node strictly inside the box. They are evaluated separably (per axis the two ends interpolate
between their neighbouring nodes, interior nodes are kept) and the smallest is taken.

``separable`` (the solver's default): the same candidates, but the minimum along each axis is taken
as soon as that axis is interpolated. A lower bound of ``multilinear``, equal to it when along each
axis the same end is lowest at every node of the later axes (V monotone over the box), at less than
half the cost (measured on a 4-D cart-pole-like problem: values at most 0.006 lower, 1% fewer safe nodes).

``nodes``: the minimum over all nodes of the cells the box touches (below both; very cautious when a
held step moves the state less than a cell, since the next cell's values then count).

All three are never above the interpolant anywhere in the box, and never above the true function
wherever that is concave over the touched cells (multilinear interpolation of a concave function
lies below it).

Boxes are given in index coordinates (``(x - lo) / spacing``): non-periodic axes clamped to
``[0, N - 1]`` by the caller (leaving the grid is handled by the edge rule, not here), periodic axes
unwrapped (any real; node indices wrap).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

MODES = ("separable", "multilinear", "nodes")


def index_boxes(lo: Tensor, hi: Tensor, grid_lo: Tensor, spacing: Tensor, size: Tensor,
                periodic: Tensor, pad: float = 0.0) -> tuple[Tensor, Tensor]:
    """State boxes ``[lo, hi]`` ``(B, n)`` in index coordinates, widened by ``pad`` cells on each side
    (outward rounding for a lower-precision copy) and clamped to the grid on non-periodic axes."""
    s_lo = (lo - grid_lo) / spacing - pad
    s_hi = (hi - grid_lo) / spacing + pad
    last = (size - 1).to(s_lo.dtype)
    zero = torch.zeros_like(last)
    s_lo = torch.where(periodic, s_lo, torch.minimum(torch.maximum(s_lo, zero), last))
    s_hi = torch.where(periodic, s_hi, torch.minimum(torch.maximum(s_hi, zero), last))
    return s_lo, s_hi


def cell_span(s_lo: Tensor, s_hi: Tensor, size: Tensor, periodic: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(first cell, nodes spanned q >= 2, fraction of lo in the first cell, fraction of hi in the last)``.

    The box touches cells ``first .. first + q - 2``; its nodes are ``first .. first + q - 1`` (on a
    periodic axis ``first`` is wrapped into ``[0, N)`` and the nodes continue across the seam).
    """
    ca = torch.floor(s_lo)
    cb = torch.ceil(s_hi) - 1
    top = (size - 2).to(s_lo.dtype)
    zero = torch.zeros_like(top)
    ca = torch.where(periodic, ca, torch.minimum(torch.maximum(ca, zero), top))
    cb = torch.where(periodic, cb, torch.minimum(torch.maximum(cb, zero), top))
    cb = torch.maximum(cb, ca)
    cb = torch.where(periodic, torch.minimum(cb, ca + (size - 1).to(cb.dtype)), cb)  # at most a whole period
    ta = (s_lo - ca).clamp(0.0, 1.0)
    tb = (s_hi - cb).clamp(0.0, 1.0)
    first = torch.where(periodic, torch.remainder(ca.long(), size), ca.long())
    return first, (cb - ca).long() + 2, ta, tb


class PaddedGrid:
    """Node values with each periodic axis extended by copies of its first ``pad`` nodes, so that a block
    of ``span`` consecutive nodes starting anywhere on the axis never wraps: one flat base index and a
    fixed offset pattern address it."""

    def __init__(self, shape: Sequence[int], periodic: Sequence[bool], span: Sequence[int]) -> None:
        self.shape, self.periodic = tuple(int(s) for s in shape), tuple(bool(p) for p in periodic)
        self.pad = tuple(min(int(q) - 1, s) if p else 0 for q, s, p in zip(span, self.shape, self.periodic))
        self.padded = tuple(s + p for s, p in zip(self.shape, self.pad))
        self.strides = [1] * len(self.shape)
        for d in reversed(range(len(self.shape) - 1)):
            self.strides[d] = self.strides[d + 1] * self.padded[d + 1]
        self._offsets: dict[tuple[int, ...], list[int]] = {}

    def values(self, v_flat: Tensor) -> Tensor:
        """The padded flat node values (``(N,)`` or a table ``(N, F)``)."""
        v = v_flat.reshape(*self.shape, *v_flat.shape[1:])
        for d, p in enumerate(self.pad):
            if p:
                v = torch.cat([v, v.narrow(d, 0, p)], d)
        return v.reshape(-1, *v_flat.shape[1:])

    def base(self, first: Tensor) -> Tensor:
        """Flat index ``(B,)`` of each block's first node (``first``: cell indices ``(B, n)``, in range)."""
        return (first * torch.tensor(self.strides, dtype=torch.int64, device=first.device)).sum(1)

    def offsets(self, span: Sequence[int]) -> list[int]:
        """Flat offsets of a block's nodes from its first node, C order (``prod span`` of them)."""
        key = tuple(int(q) for q in span)
        if key not in self._offsets:
            off = torch.zeros((), dtype=torch.int64)
            for q, st in zip(key, self.strides):
                off = off.unsqueeze(-1) + torch.arange(q) * st
            self._offsets[key] = off.reshape(-1).tolist()
        return self._offsets[key]


def gather_block(v_pad: Tensor, offsets: list[int], base: Tensor) -> Tensor:
    """``v_pad[base + o]`` for every offset ``o``, as ``(len(offsets), B, ...)``: each row is one gather from
    a shifted view, so no index arithmetic is needed and the rows the reduction reads are contiguous."""
    L = v_pad.shape[0]
    block = torch.empty(len(offsets), base.shape[0], *v_pad.shape[1:], dtype=v_pad.dtype, device=v_pad.device)
    for k, o in enumerate(offsets):
        torch.index_select(v_pad.narrow(0, o, L - o), 0, base, out=block[k])
    return block


def block_minimum(v_pad: Tensor, offsets: list[int], base: Tensor, ta: Tensor, tb: Tensor, span: Sequence[int],
                  mode: str = "separable") -> Tensor:
    """The box minima ``(B,)`` of boxes that all span ``span`` nodes per axis (modes: module docstring).

    ta, tb: ``(n, B)``, the fractions of the box ends in their cells. Along each axis in turn, the
    candidate points (the two box ends, interpolated, and the nodes strictly inside) replace the nodes;
    ``separable`` takes the minimum over that axis at once, ``multilinear`` keeps every combination.
    """
    block = gather_block(v_pad, offsets, base).reshape(*span, base.shape[0])
    if mode == "nodes":
        return block.reshape(-1, base.shape[0]).amin(0)
    if mode == "multilinear":
        return _all_points_minimum(block, ta, tb, span)
    for d, q in enumerate(span):
        a, b = ta[d].to(block.dtype), tb[d].to(block.dtype)
        first, second = block[0], block[1]
        step = second - first
        if q == 2:  # the common case: the box lies within one cell along this axis
            block = torch.minimum(a * step, step.mul_(b)).add_(first)
        else:       # box ends interpolate between their neighbours; the nodes strictly inside count as they are
            before, last = block[q - 2], block[q - 1]
            low_end = step.mul_(a).add_(first)
            high_end = (last - before).mul_(b).add_(before)
            block = torch.minimum(low_end, high_end).minimum(block[1:q - 1].amin(0))
    return block


def _all_points_minimum(block: Tensor, ta: Tensor, tb: Tensor, span: Sequence[int]) -> Tensor:
    """The exact minimum of the interpolant over each box: every combination of the per-axis candidates."""
    for d, q in enumerate(span):
        a, b = ta[d].to(block.dtype), tb[d].to(block.dtype)
        first, second = block.narrow(d, 0, 1), block.narrow(d, 1, 1)
        if q == 2:
            step = second - first
            block = torch.cat([first + a * step, first + b * step], d)
        else:
            before, last = block.narrow(d, q - 2, 1), block.narrow(d, q - 1, 1)
            block = torch.cat([first + a * (second - first), block.narrow(d, 1, q - 2),
                               before + b * (last - before)], d)
    return block.reshape(-1, block.shape[-1]).amin(0)


def box_minimum(values: Tensor, shape: Sequence[int], periodic: Sequence[bool], s_lo: Tensor, s_hi: Tensor,
                mode: str = "separable") -> Tensor:
    """Minimum of the grid function ``values`` (``(N,)``, C order) over each box ``[s_lo, s_hi]`` ``(B, n)``
    (index coordinates, as :func:`index_boxes` gives them); boxes are grouped by the nodes they span."""
    if mode not in MODES:
        raise ValueError(f"interpolation must be one of {MODES}, got {mode!r}")
    dev = values.device
    size = torch.tensor(list(shape), dtype=torch.int64, device=dev)
    per = torch.tensor(list(periodic), dtype=torch.bool, device=dev)
    first, q, ta, tb = cell_span(s_lo, s_hi, size, per)
    grid = PaddedGrid(shape, periodic, q.amax(0).tolist())
    v_pad = grid.values(values)
    base = grid.base(first)
    out = torch.empty(s_lo.shape[0], dtype=values.dtype, device=dev)
    spans, group = torch.unique(q, dim=0, return_inverse=True)
    for g, span in enumerate(spans.tolist()):
        rows = (group == g).nonzero().squeeze(1)
        out[rows] = block_minimum(v_pad, grid.offsets(span), base[rows], ta[rows].T.contiguous(),
                                  tb[rows].T.contiguous(), span, mode)
    return out


__all__ = ["MODES", "PaddedGrid", "index_boxes", "cell_span", "gather_block", "block_minimum", "box_minimum"]
