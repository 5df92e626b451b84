"""Conservative domain edges: leaving the state box through a non-periodic edge counts as failure.

A solver works on a box; its non-periodic edges are artificial (a pendulum's speed range, a cart's
velocity range, a vehicle's yaw-rate range). A grid's upwind stencils extrapolate V past them and a
neural value is never trained beyond them, so a trajectory that leaves the box is never followed, and
both can report states safe whose trajectories leave it (issue 12: grid nodes near a velocity edge became
safe as the horizon grew). Every solver therefore folds the distance to those edges into the failure
function, the grid (:mod:`robustreach.grid.solver`) and the neural solver (:mod:`robustreach.neural.fit`)
alike, so both solve the same problem:

    ``l_edge(x) = min(l(x), scale * min_i d_i(x) / (EDGE_BAND * width_i))``

with ``d_i`` the signed distance to the nearer end of non-periodic axis ``i`` (negative outside the box)
and ``scale = max l``. ``l_edge <= 0`` on the edges and ``< 0`` beyond them, so any trajectory that
reaches an edge within the horizon has ``V <= 0``: it is unsafe, whatever the extrapolation does. Why this
and not a pessimistic boundary condition (ghost values far below zero):

- It changes the problem, not the scheme: the same upwinding, the same CFL step and the same code on
  every grid backend (torch eager, compiled, the fused C kernel) and the same residual for the network,
  and the set it defines is exact: in exact arithmetic ``{V > 0}`` is the set of states that avoid both
  ``{l <= 0}`` and the edges, for any band.
- Near the edges ``l_edge`` is linear, so linear ghost extrapolation continues it consistently
  (negative outside); a pessimistic ghost value would put a jump into the stencil that Lax-Friedrichs
  dissipation spreads inward by several cells even where the flow points into the box.
- The ramp only binds within ``band`` of an edge (default ``EDGE_BAND``, 5% of the axis), where it lowers ``l`` to at most
  ``scale``; where ``l`` is already below the ramp (inside a failure set that reaches the edge, as a
  vehicle's arena margin) nothing changes.

The price is one node layer on a grid: states exactly on a non-periodic edge are unsafe even where the
flow points inward. The neural solver's ``edge_smooth > 0`` replaces the minimum by a soft one, never
above it: its set is then the same or smaller near the edges, no longer exactly the grid's. The two
solvers' rollouts differ in one place: a neural value's ``failure`` is the folded ``l`` (leaving the box
is failure), a grid value's rollouts rebuild the system's own ``l`` and report leaving as ``left_domain``. ``edges="extrapolate"`` (grid ``SolverSettings``, neural ``ValueTrainingConfig``)
turns this off; such a result is flagged.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import Tensor

EDGE_BAND = 0.05  # the ramp from 0 at an edge to max l, as a fraction of the axis' width
EDGE_RULES = ("conservative", "extrapolate")


class Box(Protocol):
    """Anything with a box's bounds and periodic flags: a :class:`~robustreach.systems.StateDomain` or a grid."""

    lo: Any
    hi: Any
    periodic: Any


def _bounded_axes(box: Box) -> list[tuple[int, float, float]]:
    return [(i, float(box.lo[i]), float(box.hi[i])) for i, p in enumerate(box.periodic) if not p]


def axis_ramps(points: Tensor, box: Box, scale: float, band: float = EDGE_BAND) -> Tensor:
    """``scale * d_i / (band * width_i)`` for each non-periodic axis ``i`` at ``points`` ``(N, n)``: ``(N, A)``."""
    cols = [scale * (torch.minimum(points[:, i] - lo, hi - points[:, i]) / (band * (hi - lo)))
            for i, lo, hi in _bounded_axes(box)]
    return torch.stack(cols, -1) if cols else points.new_zeros(points.shape[0], 0)


def axis_ramps_np(x: np.ndarray, axes: list[tuple[int, float, float]], scale: float,
                  band: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`axis_ramps` ``(B, A)`` for a float64 batch and their gradients ``(B, A, n)`` (closed form)."""
    grads = np.zeros((len(x), len(axes), x.shape[1]))
    if not axes:
        return np.zeros((len(x), 0)), grads
    # All axes at once (a filter call on one state pays per numpy call, not per flop).
    idx, lo, hi = (np.array(c) for c in zip(*axes))
    k = scale / (band * (hi - lo))
    below, above = x[:, idx] - lo, hi - x[:, idx]
    low = below <= above
    grads[:, np.arange(len(axes)), idx] = np.where(low, k, -k)
    return k * np.where(low, below, above), grads


def edge_margin(points: Tensor, box: Box, scale: float, band: float = EDGE_BAND) -> Tensor | None:
    """``scale * min_i d_i / (band * width_i)`` over the non-periodic axes at ``points`` ``(N, n)``
    (negative outside the box); None when every axis is periodic (no artificial edge)."""
    ramps = axis_ramps(points, box, scale, band)
    return ramps.amin(-1) if ramps.shape[-1] else None


def fold_edges(failure: Tensor, points: Tensor, box: Box) -> Tensor:
    """``min(l, edge margin)`` on the nodes, ``scale = max l`` (``failure`` flat ``(N,)`` or grid-shaped)."""
    flat = failure.reshape(-1)
    scale = max(float(flat.max()), 1e-6)  # l <= 0 everywhere: every node fails anyway
    margin = edge_margin(points, box, scale)
    if margin is None:
        return failure
    return torch.minimum(flat, margin.to(flat.dtype)).reshape(failure.shape)


class EdgeFoldedFailure:
    """The failure function ``l_edge`` of a box: ``min(l(x), edge margin(x))`` with a fixed ``scale``.

    A callable like any failure function (torch in, torch out, differentiable), with a graph-free numpy
    twin :meth:`failure_np` (the filter's hot path) when the wrapped failure has one.
    """

    def __init__(self, failure: Callable[[Tensor], Tensor], box: Box, scale: float,
                 failure_np: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
                 band: float = EDGE_BAND, smooth: float = 0.0, parts: Callable[[Tensor], Tensor] | None = None,
                 parts_np: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        if not (math.isfinite(scale) and scale > 0 and 0 < band <= 0.5 and smooth >= 0):
            raise ValueError(f"the edge margin needs scale > 0, band in (0, 0.5] and smooth >= 0, got {scale}, "
                             f"{band}, {smooth}")
        self.base, self.box, self.scale, self.band, self._base_np = failure, box, float(scale), float(band), failure_np
        self.smooth = float(smooth)
        self.axes = _bounded_axes(box)
        self._base_parts, self._base_parts_np = parts, parts_np

    @classmethod
    def of_domain(cls, failure: Callable[[Tensor], Tensor], domain: Any, samples: int = 65536, seed: int = 0,
                  failure_np: Callable | None = None, band: float = EDGE_BAND, smooth: float = 0.0,
                  parts: Callable | None = None, parts_np: Callable | None = None) -> "EdgeFoldedFailure":
        """Scale ``max l`` over ``samples`` uniform states of ``domain`` (seeded: the same for every rank)."""
        x = domain.sample(samples, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            scale = max(float(failure(x).max()), 1e-6)
        return cls(failure, domain, scale, failure_np, band, smooth, parts, parts_np)

    def parts(self, x: Tensor) -> Tensor:
        """``l_edge`` as the parts it is the minimum of, ``(B, K)``: the base failure's parts, then one ramp per
        non-periodic axis. With ``smooth > 0`` the soft minimum does not split: one part, ``l_edge``."""
        if self.smooth > 0:
            return self(x).unsqueeze(-1)
        base = self._base_parts(x) if self._base_parts is not None else self.base(x).unsqueeze(-1)
        return torch.cat([base, axis_ramps(x, self.box, self.scale, self.band).to(base.dtype)], -1)

    def parts_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`parts` ``(B, K)`` and their gradients ``(B, K, n)`` for a float64 batch (closed form), or
        None when the base failure has no numpy twin or the minimum is soft."""
        if self.smooth > 0 or (self._base_parts_np is None and self._base_np is None):
            return None
        if self._base_parts_np is not None:
            values, grads = self._base_parts_np(x)
        else:
            l, g = self._base_np(x)
            values, grads = l[:, None], g[:, None, :]
        ramps, ramp_grads = axis_ramps_np(x, self.axes, self.scale, self.band)
        return np.concatenate([values, ramps], 1), np.concatenate([grads, ramp_grads], 1)

    def margin(self, x: Tensor) -> Tensor:
        """The edge margin alone at ``x`` ``(B, n)``; ``+inf`` where every axis is periodic."""
        m = edge_margin(x, self.box, self.scale, self.band)
        return torch.full(x.shape[:1], float("inf"), dtype=x.dtype, device=x.device) if m is None else m.to(x.dtype)

    def __call__(self, x: Tensor) -> Tensor:
        l, m = self.base(x), self.margin(x)
        if self.smooth == 0:
            return torch.minimum(l, m)
        k = self.smooth * self.scale  # -k log(e^(-l/k) + e^(-m/k)) <= min(l, m), within k log 2 of it
        return -k * torch.logaddexp(-l / k, -m.to(l.dtype) / k)

    def margin_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The edge margin ``(B,)`` and its gradient ``(B, n)`` for a float64 batch (closed form)."""
        if not self.axes:
            return np.full(len(x), np.inf), np.zeros_like(x)
        ramps, grads = axis_ramps_np(x, self.axes, self.scale, self.band)
        nearest = ramps.argmin(1)  # the first of equal ramps, as the strict comparison it replaces
        rows = np.arange(len(x))
        return ramps[rows, nearest], grads[rows, nearest]

    def failure_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``l_edge(x)`` ``(B,)`` and its gradient ``(B, n)`` for a float64 batch, by the closed form."""
        if self._base_np is None:
            raise RuntimeError("the wrapped failure function has no numpy twin")
        l, grad = self._base_np(x)
        margin, grad_m = self.margin_np(x)
        if self.smooth == 0:  # a tie shares the gradient equally, as autograd's minimum does
            w = np.where(margin < l, 1.0, np.where(margin == l, 0.5, 0.0))[:, None]
            return np.minimum(margin, l), (1 - w) * grad + w * grad_m
        k = self.smooth * self.scale
        soft = -k * np.logaddexp(-l / k, -margin / k)
        w = np.exp(np.minimum(0.0, (soft - margin) / k))  # the margin's share of the gradient, e^((soft - m) / k)
        w = np.where(np.isfinite(margin), w, 0.0)
        return soft, (1 - w)[:, None] * grad + w[:, None] * grad_m

    def describe(self) -> dict:
        """What a checkpoint stores to rebuild it around the same base failure: the rule, band and scale."""
        return {"rule": "conservative", "band": self.band, "scale": self.scale, "smooth": self.smooth}


def parts_function(failure: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """``x -> (B, K)``: the parts whose minimum is ``failure`` (an :class:`EdgeFoldedFailure`'s, a system's
    ``failure_parts`` for its bound ``failure`` method, else the one part ``failure(x)``)."""
    if isinstance(failure, EdgeFoldedFailure):
        return failure.parts
    owner = getattr(failure, "__self__", None)
    if owner is not None and getattr(owner, "failure", None) == failure and hasattr(owner, "failure_parts"):
        return owner.failure_parts
    return lambda x: failure(x).unsqueeze(-1)


def head_parts(failure: Callable[[Tensor], Tensor], domain: Any) -> Callable[[Tensor], Tensor] | None:
    """:func:`parts_function` of ``failure`` when it has at least two parts on ``domain``, else None (one
    part is the plain failure function: a network with one head trains on ``l`` itself)."""
    parts = parts_function(failure)
    return parts if part_count(parts, domain) > 1 else None


def part_count(parts: Callable[[Tensor], Tensor], domain: Any) -> int:
    """How many parts ``parts`` gives (evaluated on two seeded states of ``domain``)."""
    with torch.no_grad():
        return int(parts(domain.sample(2, generator=torch.Generator().manual_seed(0))).shape[-1])


__all__ = ["EDGE_BAND", "EDGE_RULES", "axis_ramps", "axis_ramps_np", "edge_margin", "fold_edges", "EdgeFoldedFailure", "parts_function", "head_parts",
           "part_count"]
