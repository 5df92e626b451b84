"""Upwind one-sided first derivatives on a grid: first order, ENO2, ENO3, WENO3, WENO5.

Every scheme is a function of the first divided differences ``v_k = (phi[j+1] - phi[j]) / dx`` at a
few half-nodes ``j = i + offset_k``. The left (backward) derivative at ``i`` uses the offsets as given; by
mirror symmetry the right (forward) derivative is the same function of the differences at
``i - offset_k - 1``. So one formula serves both sides and all axes at once: the solver stacks the
stencils of every axis and side and evaluates the scheme a single time (few large ops in eager mode).

Boundaries: periodic axes wrap. Other axes extend the grid with ghost nodes (``SolverSettings.boundary``):

- ``linear`` (the default): the line through the two edge nodes (the edge difference repeated). It keeps
  the edge slope instead of inventing a flat value beyond the domain; with the conservative edges of
  :mod:`.edges` it continues the folded margin's drop past the edge, so failure at an outflow edge
  propagates inward (tests: a state that must leave the grid is unsafe).
- ``away``: hj_reachability's default ``extrapolate_away_from_zero``, ``ghost_m = V_edge + sign(V_edge)
  |V_edge - V_next| m``: the extrapolation never changes the sign of V. Where ``V_edge = 0`` exactly (the
  folded margin) its ghosts are flat. On an inflow edge that helps (no steep artificial gradient for
  the Lax-Friedrichs dissipation to carry inward: the TurtleBot 4-D omega edges, where it is the whole
  remaining difference from hj_reachability), but on an outflow edge the zero no longer propagates:
  states that must leave the grid stay safe. Kept as an option to reproduce hj_reachability exactly.
- ``constant``: flat (zero differences beyond the edge).

In difference form every rule fills the ghost differences with one value per side. Extrapolation alone
does not make leaving the grid unsafe: the solver folds the distance to the edges into ``l`` for that.

The fused C kernel (:mod:`.fused_source`) evaluates these same formulas; keep the two in step.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor

WENO_EPS = 1e-6  # regularises the WENO weights where the smoothness indicators vanish


class UpwindScheme(NamedTuple):
    """A scheme: difference offsets of the left stencil, the ghost width it needs, and its formula."""

    offsets: tuple[int, ...]
    ghost: int
    combine: Callable[..., Tensor]


def _first_order(v1: Tensor) -> Tensor:
    return v1


def _smaller(a: Tensor, b: Tensor) -> Tensor:
    """The argument of smaller magnitude (ENO's choice of the smoother stencil)."""
    return torch.where(a.abs() <= b.abs(), a, b)


def _eno2(v1: Tensor, v2: Tensor, v3: Tensor) -> Tensor:
    return v2 + 0.5 * _smaller(v2 - v1, v3 - v2)


def _eno3(v1: Tensor, v2: Tensor, v3: Tensor, v4: Tensor, v5: Tensor) -> Tensor:
    a, b = v3 - v2, v4 - v3
    left = a.abs() <= b.abs()
    second = 0.5 * torch.where(left, a, b)
    mid = b - a  # the third-difference candidate both branches share
    third = torch.where(left, _smaller(a - (v2 - v1), mid) / 3.0, -_smaller(mid, (v5 - v4) - b) / 6.0)
    return v3 + second + third


def _weno3(v1: Tensor, v2: Tensor, v3: Tensor) -> Tensor:
    a1 = (1.0 / 3.0) / ((v2 - v1).square() + WENO_EPS).square()
    a2 = (2.0 / 3.0) / ((v3 - v2).square() + WENO_EPS).square()
    return (a1 * (1.5 * v2 - 0.5 * v1) + a2 * (0.5 * (v2 + v3))) / (a1 + a2)


def _weno5(v1: Tensor, v2: Tensor, v3: Tensor, v4: Tensor, v5: Tensor) -> Tensor:
    # Jiang-Shu smoothness indicators and the three third-order candidate stencils.
    s1 = (13.0 / 12.0) * (v1 - 2 * v2 + v3).square() + 0.25 * (v1 - 4 * v2 + 3 * v3).square()
    s2 = (13.0 / 12.0) * (v2 - 2 * v3 + v4).square() + 0.25 * (v2 - v4).square()
    s3 = (13.0 / 12.0) * (v3 - 2 * v4 + v5).square() + 0.25 * (3 * v3 - 4 * v4 + v5).square()
    a1 = 0.1 / (s1 + WENO_EPS).square()
    a2 = 0.6 / (s2 + WENO_EPS).square()
    a3 = 0.3 / (s3 + WENO_EPS).square()
    # The candidates' common 1/6 goes into the one final division (three fewer divisions a point).
    p1 = 2 * v1 - 7 * v2 + 11 * v3
    p2 = -v2 + 5 * v3 + 2 * v4
    p3 = 2 * v3 + 5 * v4 - v5
    return (a1 * p1 + a2 * p2 + a3 * p3) / (6 * (a1 + a2 + a3))


SCHEMES: dict[str, UpwindScheme] = {
    "first_order": UpwindScheme((-1,), 1, _first_order),
    "eno2": UpwindScheme((-2, -1, 0), 2, _eno2),
    "eno3": UpwindScheme((-3, -2, -1, 0, 1), 3, _eno3),
    "weno3": UpwindScheme((-2, -1, 0), 2, _weno3),
    "weno5": UpwindScheme((-3, -2, -1, 0, 1), 3, _weno5),
}


def get_scheme(scheme: "str | UpwindScheme") -> UpwindScheme:
    """The scheme of that name (a scheme object passes through: settings resolve names once)."""
    if isinstance(scheme, UpwindScheme):
        return scheme
    if scheme not in SCHEMES:
        raise ValueError(f"unknown upwind scheme {scheme!r}; known: {sorted(SCHEMES)}")
    return SCHEMES[scheme]


def padded_differences(v: Tensor, axis: int, dx: float, periodic: bool, ghost: int,
                       boundary: str = "linear") -> Tensor:
    """First divided differences along ``axis`` with ``ghost`` ghost nodes each side.

    Entry ``m`` is the difference at half-node ``m - ghost + 1/2``; the result has ``N + 2 ghost - 1``
    entries along ``axis``. ``boundary`` (non-periodic axes): ``linear``, ``away`` or ``constant``.
    """
    n = v.shape[axis]
    if periodic:
        d = (torch.roll(v, -1, axis) - v) / dx  # d[j] = phi[j+1] - phi[j], wrapped
        return torch.cat([d.narrow(axis, n - ghost, ghost), d, d.narrow(axis, 0, ghost - 1)], dim=axis)
    d = torch.diff(v, dim=axis) / dx
    first, last = d.narrow(axis, 0, 1), d.narrow(axis, n - 2, 1)
    if boundary == "away":  # |edge slope|, signed so the ghosts move away from zero
        first = -torch.sign(v.narrow(axis, 0, 1)) * first.abs()
        last = torch.sign(v.narrow(axis, n - 1, 1)) * last.abs()
    elif boundary == "constant":
        first, last = torch.zeros_like(first), torch.zeros_like(last)
    elif boundary != "linear":
        raise ValueError(f"unknown boundary extrapolation {boundary!r}; use 'linear', 'away' or 'constant'")
    sizes = list(v.shape)
    sizes[axis] = ghost
    return torch.cat([first.expand(sizes), d, last.expand(sizes)], dim=axis)


def _stencils(v: Tensor, axis: int, dx: float, periodic: bool, scheme: UpwindScheme,
              boundary: str) -> tuple[list[Tensor], list[Tensor]]:
    """The scheme's difference views for the left and the right derivative along one axis."""
    d = padded_differences(v, axis, dx, periodic, scheme.ghost, boundary)
    n, g = v.shape[axis], scheme.ghost
    left = [d.narrow(axis, g + o, n) for o in scheme.offsets]
    right = [d.narrow(axis, g - o - 1, n) for o in scheme.offsets]
    return left, right


def upwind_first(v: Tensor, axis: int, dx: float, periodic: bool, scheme: "str | UpwindScheme" = "weno5",
                 boundary: str = "linear") -> tuple[Tensor, Tensor]:
    """Left and right derivatives of ``v`` along one ``axis`` (each ``v``'s shape)."""
    sch = get_scheme(scheme)
    left, right = _stencils(v, axis, dx, periodic, sch, boundary)
    return sch.combine(*left), sch.combine(*right)


def upwind_gradients(v: Tensor, spacing: Sequence[float], periodic: Sequence[bool],
                     scheme: "str | UpwindScheme" = "weno5", boundary: str = "linear",
                     stack: bool = True) -> tuple[Tensor, Tensor]:
    """Left and right derivatives along every axis, each ``(ndim, *v.shape)``.

    ``stack``: stack the stencils of all axes and both sides so the scheme runs once on one big tensor
    (fewest ops, best in eager mode). Without it each axis and side is evaluated on its own, which
    ``torch.compile`` fuses straight from the differences without materialising the stacks.
    """
    sch = get_scheme(scheme)
    per_axis = [_stencils(v, i, spacing[i], periodic[i], sch, boundary) for i in range(v.ndim)]
    if not stack:
        return (torch.stack([sch.combine(*left) for left, _ in per_axis]),
                torch.stack([sch.combine(*right) for _, right in per_axis]))
    stacked = [torch.stack([lr[0][k] for lr in per_axis] + [lr[1][k] for lr in per_axis])
               for k in range(len(sch.offsets))]
    out = sch.combine(*stacked)
    return out[: v.ndim], out[v.ndim:]
