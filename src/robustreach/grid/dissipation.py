"""Lax-Friedrichs numerical Hamiltonians (per node, neighbourhood, global) for the time-to-go formulation.

With time-to-go ``tau`` the value obeys ``dV/dtau = H(x, grad V)`` (backward in real time), so the
monotone Lax-Friedrichs flux is ``Hhat = H(x, (p- + p+) / 2) + sum_i alpha_i (p+_i - p-_i) / 2``: the
dissipation enters with a plus sign (a minus sign is anti-diffusive and blows up; see the tests).
``alpha_i`` bounds ``|dH/dp_i|``; for the robust game that is ``max |f_i|`` over controls and
uncertainty (``ModelFields.magnitude``), which does not depend on ``p``, so it is computed once.

Which nodes the bound is taken over (``SolverSettings.dissipation``):

- ``node`` (the default): ``alpha_i(x)`` at each node, as hj_reachability's ``global_lax_friedrichs``
  for affine dynamics (its "global" is over the gradient box, its magnitudes are per state). The flux at
  a node evaluates ``H`` at that node only, so ``Hhat`` is nondecreasing in each ``p+_i`` and
  nonincreasing in each ``p-_i`` as soon as ``alpha_i`` bounds ``|dH/dp_i|`` there; with first-order
  differences and the CFL step ``cfl / max_x sum_i alpha_i(x) / dx_i`` (:func:`cfl_time_step`, as
  hj_reachability's) the forward-Euler stage is then monotone: the weight of the node's own value,
  ``1 - h sum_i alpha_i / dx_i``, stays >= 0 at every node. A larger ``alpha`` adds
  ``(alpha - |dH/dp|) (p+ - p-) / 2``: a diffusion of order ``alpha dx`` that lowers V at kinks and
  shrinks the safe set, and buys no stability.
- ``local``: the max over the node and its two neighbours along axis ``i`` (more dissipative where
  ``|f_i|`` varies along its own axis, e.g. a yaw rate's lag term).
- ``global``: the max over the whole grid (one coefficient per axis; the most dissipative).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor


def global_alpha(magnitude: Tensor) -> Tensor:
    """Global LF: one coefficient per dimension, the max of ``|f_i|`` over the grid. ``(N, n) -> (n,)``."""
    return magnitude.amax(dim=0)


def global_coefficients(magnitude: Tensor, shape: Sequence[int], periodic: Sequence[bool]) -> Tensor:
    """Global LF as ``(n, 1, ..., 1)``, broadcastable to ``(n, *shape)``."""
    return global_alpha(magnitude).reshape(-1, *([1] * len(shape)))


def local_alpha(magnitude: Tensor, shape: Sequence[int], periodic: Sequence[bool]) -> Tensor:
    """Neighbourhood LF: ``alpha_i`` at a node is the max of ``|f_i|`` over the node and its two
    neighbours along axis ``i``, wrapped on periodic axes, clamped at edges. ``(N, n) -> (n, *shape)``.

    The flux at a node needs only that node's bound (:func:`node_alpha`); the neighbourhood max is the
    interface rule of conservation laws and only adds dissipation here. Kept to compare with results
    solved with it (the benchmark references before the per-node default).
    """
    n = len(shape)
    field = magnitude.T.reshape(n, *shape)
    out = []
    for i in range(n):
        a, axis = field[i], i
        if periodic[i]:
            lo, hi = torch.roll(a, 1, axis), torch.roll(a, -1, axis)
        else:
            lo = torch.cat([a.narrow(axis, 0, 1), a.narrow(axis, 0, a.shape[axis] - 1)], axis)
            hi = torch.cat([a.narrow(axis, 1, a.shape[axis] - 1), a.narrow(axis, a.shape[axis] - 1, 1)], axis)
        out.append(torch.maximum(a, torch.maximum(lo, hi)))
    return torch.stack(out)


def node_alpha(magnitude: Tensor, shape: Sequence[int], periodic: Sequence[bool]) -> Tensor:
    """Per-node LF: ``alpha_i`` at a node is ``max |f_i|`` at that node, the least dissipation that keeps
    the node's flux monotone. ``(N, n) -> (n, *shape)``."""
    return magnitude.T.reshape(len(shape), *shape)


# name -> (magnitude (N, n), shape, periodic) -> alpha broadcastable to (n, *shape)
DISSIPATIONS: dict[str, Callable[[Tensor, Sequence[int], Sequence[bool]], Tensor]] = {
    "global": global_coefficients,
    "local": local_alpha,
    "node": node_alpha,
}


def dissipation_coefficients(magnitude: Tensor, shape: Sequence[int], periodic: Sequence[bool],
                             kind: str) -> Tensor:
    """``alpha`` broadcastable to ``(n, *shape)`` for ``kind`` = ``node``, ``local`` or ``global``."""
    if kind not in DISSIPATIONS:
        raise ValueError(f"unknown dissipation {kind!r}; known: {sorted(DISSIPATIONS)}")
    return DISSIPATIONS[kind](magnitude, shape, periodic)


def lax_friedrichs(hamiltonian_avg: Tensor, p_minus: Tensor, p_plus: Tensor, alpha: Tensor) -> Tensor:
    """``Hhat = H(p_avg) + sum_i alpha_i (p+_i - p-_i) / 2`` (time-to-go sign); ``p``: ``(n, *shape)``."""
    return hamiltonian_avg + 0.5 * (alpha * (p_plus - p_minus)).sum(0)


def cfl_time_step(alpha: Tensor, spacing: Sequence[float], cfl: float) -> float:
    """The largest stable step ``cfl / max_x sum_i alpha_i(x) / dx_i``."""
    inv = torch.tensor([1.0 / h for h in spacing], dtype=alpha.dtype, device=alpha.device)
    rate = (alpha * inv.reshape(-1, *([1] * (alpha.ndim - 1)))).sum(0).max()
    rate = float(rate)
    if rate <= 0:
        raise ValueError("the dynamics vanish on the whole grid (alpha = 0): nothing moves, no CFL step")
    return cfl / rate
