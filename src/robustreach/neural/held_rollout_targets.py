"""Rollout targets for a sample-and-hold fit: the outcomes of the held backup's own strategies.

The held fit (``ValueTrainingConfig.hold``) is fitted value iteration: each point moves towards the best of
several one-hold backups of the network itself. The best of noisy estimates is biased high, and the bias of
one hold feeds the next (README, sessions 8-9: on the cart-pole the fits put 41-67% of their sets outside the
discrete-time grid's). A rollout does not take a maximum over the network's errors: it plays the backup's
strategies on the model and reads the failure function only, so its outcome ``J`` is what those
strategies achieve there, optimistic or not.

From ``x_0`` at time-to-go ``tau_0`` each hold picks the candidate control with the best worst-case backup,
exactly the maximiser of :func:`~robustreach.neural.held_residual.held_backup`, holds it for
``h = min(tau, dt)`` (the backup's schedule: full holds first, the last one shortened to what is left)
against the backup's gradient-sign adversary, and goes on from that next state. Every point passed,
``(x_k, tau_k)``, gets ``J_k = min_{j >= k} l(x_j)``: the failure function at the sample times, as the
backup reads it. ``J`` is no bound on the value (neither player is optimal), so it is a target next to the
residual; the fit is certified afterwards like any other.

Bootstrapped targets (``holds > 0``, :func:`bootstrapped_held_targets`): over many holds the greedy strategies
of an approximate value fall (the cart-pole's 75 holds: even the grid's own value, read at one time-to-go, kept
only 31-36% of its set up), so whole-horizon outcomes are low everywhere. Each start then plays only ``holds``
holds from its own time-to-go, and the path ends on the network's value there:
``J_k = min(l(x_k), ..., l(x_{n-1}), V(x_n, tau_n))``, the n-step target of reinforcement learning. The control
is still chosen by the network's one-hold values, but the value the target takes is read once, holds later, so
the best-of-noisy-estimates bias of the one-hold backup is not taken at every hold.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

from ..uncertainty.model import UncertainModel
from .held_residual import held_candidates
from .networks import ValueNetwork
from .rollout_targets import RolloutTargets, later_minimum

Failure = Callable[[Tensor], Tensor]


def hold_schedule(tau0: float, dt: float) -> list[float]:
    """The times-to-go a held rollout from ``tau0`` passes before reaching 0: ``tau0, tau0 - dt, ...`` while
    positive (the backup's schedule: the last hold is ``min(tau, dt)``)."""
    if not (dt > 0 and tau0 >= 0):
        raise ValueError(f"need dt > 0 and tau0 >= 0, got {dt}, {tau0}")
    count = math.ceil(tau0 / dt - 1e-9)
    return [tau0 - k * dt for k in range(count)]


@torch.no_grad()
def held_rollout_targets(net: ValueNetwork, model: UncertainModel, failure: Failure, x0: Tensor, tau0: float,
                         dt: float, candidates: Tensor, substeps: int) -> RolloutTargets:
    """Roll ``x0`` ``(B, n)`` out from ``tau0`` under the held backup's strategies and label every point passed.

    ``failure``: the fit's ``l`` (edges folded in); ``candidates`` ``(C, m)``, ``substeps``: the fit's held
    controls and RK4 sub-steps. Targets are floored like the network (``max(J, -c)``). Points are ordered
    hold by hold (the first ``B`` are the start states at ``tau0``).
    """
    count = len(hold_schedule(tau0, dt))
    if not count:
        raise ValueError(f"a rollout needs tau0 > 0, got {tau0}")
    tau = torch.full((x0.shape[0],), float(tau0), dtype=torch.float32, device=x0.device)
    states, taus, ls, end, _ = _held_path(net, model, failure, x0, tau, dt, candidates, substeps, count)
    outcome = later_minimum(torch.stack(ls + [failure(end)], 1))[:, :-1]  # (B, holds)
    if net.floor is not None:
        outcome = outcome.clamp(min=-net.floor)
    return RolloutTargets(torch.cat(states), torch.cat(taus), torch.cat(ls), outcome.T.reshape(-1), x0.shape[0])


def _held_path(net: ValueNetwork, model: UncertainModel, failure: Failure, x: Tensor, tau: Tensor, dt: float,
               candidates: Tensor, substeps: int, holds: int) -> tuple[list, list, list, Tensor, Tensor]:
    """``holds`` holds of the held backup's strategies from ``x`` ``(B, n)`` at times-to-go ``tau`` ``(B,)``: the
    states, times-to-go and failure values at each hold's start, and the state and time-to-go after the last.
    Each hold lasts ``min(tau, dt)``, so a row stops at time-to-go 0."""
    x = x.to(torch.float32)
    rows = torch.arange(x.shape[0], device=x.device)
    states, taus, ls = [], [], []
    for _ in range(holds):
        nxt, v = held_candidates(net, model, failure, x, tau, dt, candidates, substeps)
        states.append(x)
        taus.append(tau)
        ls.append(failure(x))
        x = nxt[rows, v.argmax(1)].to(torch.float32)
        tau = tau - torch.clamp(tau, max=dt)
    return states, taus, ls, x, tau


@torch.no_grad()
def bootstrapped_held_targets(net: ValueNetwork, model: UncertainModel, failure: Failure, x0: Tensor, tau_max: float,
                              dt: float, candidates: Tensor, substeps: int, holds: int,
                              generator: torch.Generator | None = None) -> RolloutTargets:
    """``holds``-hold rollouts of ``x0`` ``(B, n)`` under the held backup's strategies, each from its own
    time-to-go drawn uniformly in ``(0, tau_max]``, labelled with the n-step outcome (module docstring).

    A row whose time-to-go reaches 0 stops there (``V(x, 0) = l(x)``); only points with time-to-go above 0 are
    labelled. Targets are floored like the network. No start states are singled out (``starts = 0``): the
    points cover every time-to-go, not only the scored one.
    """
    if holds < 1 or not (dt > 0 and tau_max > 0):
        raise ValueError(f"need holds >= 1, dt > 0 and tau_max > 0, got {holds}, {dt}, {tau_max}")
    tau = tau_max * (1.0 - torch.rand(x0.shape[0], generator=generator)).to(x0.device, torch.float32)
    states, taus, ls, x, tau = _held_path(net, model, failure, x0, tau, dt, candidates, substeps, holds)
    end = net.value(x, tau, failure(x), clamp=True)
    outcome = later_minimum(torch.stack(ls + [end], 1))[:, :-1]  # (B, holds)
    if net.floor is not None:
        outcome = outcome.clamp(min=-net.floor)
    keep = torch.stack(taus, 1) > 0
    pick = lambda items: torch.stack(items, 1)[keep]  # noqa: E731 - (B, holds, ...) -> kept points
    return RolloutTargets(pick(states), pick(taus), pick(ls), outcome[keep], 0)


__all__ = ["hold_schedule", "held_rollout_targets", "bootstrapped_held_targets"]
