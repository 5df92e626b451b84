"""Conservative domain edges: leaving the grid through a non-periodic edge counts as failure.

A grid covers a box; its non-periodic edges are artificial (a pendulum's speed range, a cart's velocity
range). The upwind stencils extrapolate V past them, so a trajectory that leaves the box is never
followed, and the extrapolation can feed optimistic values inward (issue 12: nodes near a velocity edge
became safe as the horizon grew).

Fix chosen: fold the distance to those edges into the failure function,
``l_edge(x) = min(l(x), scale * min_i d_i(x) / (EDGE_BAND * width_i))``, where ``d_i`` is the distance to
the nearer end of non-periodic axis ``i`` and ``scale = max l``. ``l_edge <= 0`` exactly on the edges, so
any trajectory that reaches an edge within the horizon has ``V <= 0``: it is unsafe, whatever the
extrapolation does. Why this and not a pessimistic boundary condition (ghost values far below zero):

- It changes the problem, not the scheme: the same upwinding, the same CFL step and the same code on
  every backend (torch eager, compiled, the fused C kernel), and the set it defines is exact: in exact
  arithmetic ``{V > 0}`` is the set of states that avoid both ``{l <= 0}`` and the edges, for any band.
- Near the edges ``l_edge`` is linear, so linear ghost extrapolation continues it consistently
  (negative outside); a pessimistic ghost value would put a jump into the stencil that Lax-Friedrichs
  dissipation spreads inward by several cells even where the flow points into the box.
- The ramp only binds within ``EDGE_BAND`` of an edge (5% of the axis), where it lowers ``l`` to at most
  ``scale``; where ``l`` is already below the ramp (inside a failure set that reaches the edge, as a
  vehicle's arena margin) nothing changes.

The price is one node layer: states exactly on a non-periodic edge are unsafe even where the flow points
inward. ``SolverSettings(edges="extrapolate")`` turns this off; such a result is flagged.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .grid import Grid

EDGE_BAND = 0.05  # the ramp from 0 at an edge to max l, as a fraction of the axis' width


def edge_margin(points: Tensor, grid: Grid, scale: float) -> Tensor | None:
    """``scale * min_i d_i / (EDGE_BAND * width_i)`` over the non-periodic axes at ``points`` ``(N, n)``;
    None when every axis is periodic (no artificial edge)."""
    margin = None
    for i, periodic in enumerate(grid.periodic):
        if periodic:
            continue
        lo, hi = grid.lo[i], grid.hi[i]
        x = points[:, i]
        d = torch.minimum(x - lo, hi - x).clamp(min=0) / (EDGE_BAND * (hi - lo))
        margin = d if margin is None else torch.minimum(margin, d)
    return None if margin is None else scale * margin


def fold_edges(failure: Tensor, points: Tensor, grid: Grid) -> Tensor:
    """``min(l, edge margin)`` on the nodes (``failure`` flat ``(N,)`` or grid-shaped; same shape back)."""
    flat = failure.reshape(-1)
    scale = max(float(flat.max()), 1e-6)  # l <= 0 everywhere: every node fails anyway
    margin = edge_margin(points, grid, scale)
    if margin is None:
        return failure
    return torch.minimum(flat, margin.to(flat.dtype)).reshape(failure.shape)
