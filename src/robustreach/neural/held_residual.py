"""The discrete-time (sample-and-hold) Bellman residual of the robust value, for the neural solver.

The plant holds each control for ``dt``. The discrete-time robust value over ``k`` holds is

    ``V_0 = l``,   ``V_k(x) = min( l(x), max_{u in candidates} min_{d} V_{k-1}(x_d(dt; x, u)) )``

where ``x_d(dt; x, u)`` is the model's state after holding ``u`` for ``dt`` against a disturbance
``|d1| <= D1``, ``|d2| <= D2`` (the grid solver's recursion, :mod:`robustreach.grid.discrete`). The network
``V(x, tau)`` represents it at every time-to-go: ``tau = k dt`` is ``V_k``; any ``tau`` backs up one hold of
``h = min(tau, dt)`` onto ``V(., tau - h)``, so below ``dt`` the first hold is shortened, ``V`` is
continuous in ``tau``, and ``V(x, 0) = l(x)`` stays the network's exact boundary condition.

The inner minimum over the disturbance is taken by the adversary the continuous-time game uses: at the
nominal next state ``c`` (the held control without disturbance), ``p = grad V(c, tau - h)``, and the
disturbance ``d1 = -D1 sign(p)``, ``d2 = -D2 sign(p u^T)`` integrated over the hold (RK4, ``substeps``; full size also
where a component of ``p`` is 0).
That is the exact minimum for a value linear over the reachable box, to first order in ``dt`` otherwise:
an *estimate*, not an enclosure. Leaving the domain counts through ``l`` at the sample times only (the grid
solver also checks the states between them). What holds is therefore only what the certification checks afterwards
(worst-case held-control rollouts on the learned model, :func:`robustreach.grid.discrete_certify.
certify_sample_and_hold`), never the grid solver's rigorous guarantee.

The target is computed without gradients (semi-gradient, as in fitted value iteration): the loss moves
``V(x, tau)`` towards the one-hold backup of the network's own earlier times.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from ..integrators import rk4_step
from ..uncertainty.model import UncertainModel
from .networks import ValueNetwork, failure_with_gradient, floored
from .sampling import PointBatch


def held_step(model: UncertainModel, x: Tensor, u: Tensor, hold: Tensor, substeps: int,
              s1: Tensor | None = None, s2: Tensor | None = None) -> Tensor:
    """States after holding ``u`` ``(B, m)`` for ``hold`` ``(B,)`` seconds from ``x`` ``(B, n)`` (RK4, ``substeps``).

    ``s1`` ``(B, n)`` and ``s2`` ``(B, n, m)``, signs in ``[-1, 1]``: the disturbance ``d1 = s1 D1``,
    ``d2 = s2 D2`` (None: the nominal model). The domain's periodic axes are wrapped at the end (the fields
    are periodic there, so the sub-steps need not be). ``model.fields`` is called on ``x``'s device: on a GPU,
    train on the tabulated fields (``fields_from_table``), whose table follows the states."""
    h = (hold / substeps).unsqueeze(-1)

    z = x
    for _ in range(substeps):
        z = rk4_step(lambda y: model.fields(y).rate(u, s1, s2), z, h)
    return model.domain.wrap(z)


@torch.no_grad()
def worst_held_states(net: ValueNetwork, model: UncertainModel, failure: Callable[[Tensor], Tensor], x: Tensor,
                      us: Tensor, hold: Tensor, before: Tensor, substeps: int) -> Tensor:
    """The gradient-sign adversary's next states ``(B, n)`` after each row's held control ``us`` ``(B, m)``: the
    disturbance signs of ``-grad V(., before)`` at the nominal next state, held over the hold (module docstring)."""
    centre = held_step(model, x, us, hold, substeps)
    lc, glc = failure_with_gradient(failure, centre)
    _, p, _ = net.value_and_derivatives(centre, before, lc, glc)
    # Full-size disturbances even where a component of p is 0 (at a ridge of V, as |x| at 0, either sign
    # lowers V; sign(0) = 0 would leave the state undisturbed there).
    s1 = torch.where(p > 0, -1.0, 1.0).to(p)
    pu = p.unsqueeze(-1) * us.unsqueeze(1)
    s2 = torch.where(pu > 0, -1.0, 1.0).to(p)
    return held_step(model, x, us, hold, substeps, s1, s2)


@torch.no_grad()
def worst_held_values(net: ValueNetwork, model: UncertainModel, failure: Callable[[Tensor], Tensor], x: Tensor,
                      us: Tensor, hold: Tensor, before: Tensor, substeps: int) -> Tensor:
    """``min_d V(x_d(hold; x, u), before)`` ``(B,)`` for each row's held control ``us`` ``(B, m)``, taken by the
    gradient-sign adversary at the nominal next state (module docstring; clamped to the network's range)."""
    worst = worst_held_states(net, model, failure, x, us, hold, before, substeps)
    return net.value(worst, before, failure(worst), clamp=True)


@torch.no_grad()
def held_candidates(net: ValueNetwork, model: UncertainModel, failure: Callable[[Tensor], Tensor], x: Tensor,
                    tau: Tensor, dt: float, candidates: Tensor, substeps: int) -> tuple[Tensor, Tensor]:
    """Each candidate control ``(C, m)`` held for ``h = min(tau, dt)`` from each state ``x`` ``(B, n)``: the
    adversary's next states ``(B, C, n)`` and ``min_d V(x_d, tau - h)`` there ``(B, C)`` (module docstring)."""
    B, C = x.shape[0], candidates.shape[0]
    hold = torch.clamp(tau, max=dt).repeat_interleave(C)
    before = tau.repeat_interleave(C) - hold
    worst = worst_held_states(net, model, failure, x.repeat_interleave(C, 0), candidates.to(x).repeat(B, 1), hold,
                              before, substeps)
    v = net.value(worst, before, failure(worst), clamp=True)
    return worst.reshape(B, C, -1), v.reshape(B, C)


@torch.no_grad()
def held_backup(net: ValueNetwork, model: UncertainModel, failure: Callable[[Tensor], Tensor], x: Tensor,
                tau: Tensor, l: Tensor, dt: float, candidates: Tensor, substeps: int) -> Tensor:
    """The one-hold backup ``min(l(x), max_u min_d V(x_d, tau - h))`` ``(B,)`` (module docstring)."""
    best = held_candidates(net, model, failure, x, tau, dt, candidates, substeps)[1].amax(1)
    return torch.minimum(floored(l, None, net.floor)[0], best)  # the (floored) l the network solves for


def held_residual(net: ValueNetwork, batch: PointBatch, model: UncertainModel, failure: Callable[[Tensor], Tensor],
                  dt: float, candidates: Tensor, substeps: int,
                  target_net: ValueNetwork | None = None) -> tuple[Tensor, Tensor]:
    """``(V - backup, V)`` at a batch, both ``(B,)``; differentiable in the weights through ``V`` only.
    ``target_net``: the network the backup reads (default ``net`` itself)."""
    if batch.l.ndim != 1:
        raise ValueError("the sample-and-hold residual takes a single-head network (heads='single')")
    target = held_backup(target_net or net, model, failure, batch.x, batch.tau, batch.l, dt, candidates, substeps)
    v = net.value(batch.x, batch.tau, batch.l, clamp=False)
    return v - target, v


__all__ = ["held_step", "worst_held_states", "worst_held_values", "held_candidates", "held_backup", "held_residual"]
