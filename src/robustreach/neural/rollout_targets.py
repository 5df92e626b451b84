"""Value targets from the network's own saddle rollouts: what its strategies achieve, as supervision.

Why: at 4-D the residual fit's safety controller is far better than its value. On 4,000 states of the
band ``|V_ref| < 0.05`` of the 2-copy product (bench_highdim, one head a copy, Adam 2e-4, 4,000 steps), the
outcome ``J(x) = min_t l(x(t))`` of the rollout under the network's own saddle strategies has IoU 0.931
with the exact safe set against the network's 0.625; where the network is too low (``V_net - V_ref <
-0.05``, 27% of the band, mean -0.124) ``J - V_ref`` averages +0.003. The residual's errors accumulate
along the horizon (the low bias grows with the time-to-go), while a rollout integrates the dynamics.

A rollout from ``x_0`` over ``tau_0`` with time-varying strategies at ``grad V(x, tau_0 - t)`` gives one
target for every state it passes: the point ``(x_k, tau_0 - k dt)`` gets ``J_k = min_{j >= k} l(x_j)``,
the outcome of the same strategies from there. ``J`` is neither bound on the true value (the network's
control is not optimal, nor is its disturbance the worst), so it is a target next to the residual, not a
constraint, and a fit with it is certified like any other.

With failure parts (a network with heads), each point also gets one outcome per part, ``J_k = min_{j >= k}
l_k(x_j)`` under the same strategies: what the minimum's own strategies do to each part. ``min_k J_k = J``, so
these label every head, not only the one that attains the minimum (``ValueTrainingConfig.rollout_head_weight``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from ..integrators import rk4_step
from ..systems.base import ControlBox
from ..uncertainty.model import UncertainModel
from .networks import ValueNetwork, failure_with_gradient, parts_with_gradient

Failure = Callable[[Tensor], Tensor]


@dataclass
class RolloutTargets:
    """Points on saddle rollouts with their outcomes: states ``(N, n)``, times-to-go ``(N,)``, the failure
    values the network takes ``(N,)`` or parts ``(N, K)``, targets ``J`` ``(N,)``, and with parts each part's
    own outcome ``part_target`` ``(N, K)`` (None without parts)."""

    x: Tensor
    tau: Tensor
    l: Tensor
    target: Tensor
    starts: int = 0  # the first ``starts`` points are the rollouts' start states (at the largest time-to-go)
    part_target: Tensor | None = None

    @property
    def size(self) -> int:
        return int(self.x.shape[0])

    def draw(self, count: int, generator: torch.Generator) -> "RolloutTargets":
        """``count`` points: half of them start states (the time-to-go that is scored), half from anywhere."""
        pick = torch.randint(0, self.size, (count,), generator=generator)
        if self.starts:
            n_start = count // 2
            pick[:n_start] = torch.randint(0, self.starts, (n_start,), generator=generator)
        # index_select: a third of advanced indexing's time here
        take = lambda t: None if t is None else t.index_select(0, pick)  # noqa: E731
        return RolloutTargets(take(self.x), take(self.tau), take(self.l), take(self.target),
                              part_target=take(self.part_target))

    def to(self, device: torch.device | str) -> "RolloutTargets":
        part = None if self.part_target is None else self.part_target.to(device)
        return RolloutTargets(self.x.to(device), self.tau.to(device), self.l.to(device), self.target.to(device),
                              self.starts, part)


def later_minimum(values: Tensor) -> Tensor:
    """``out[:, k] = min_{j >= k} values[:, j]`` along dim 1 (the outcome from each point of a trajectory on)."""
    return torch.flip(torch.cummin(torch.flip(values, [1]), 1).values, [1])


SaddleStep = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]


def rollout_steps(tau0: float, dt: float) -> int:
    """RK4 steps of a saddle rollout over ``tau0``: the fewest of length at most ``dt`` (at least one)."""
    return max(1, math.ceil(tau0 / dt - 1e-9))


def saddle_step(net: ValueNetwork, model: UncertainModel, controls: ControlBox, failure: Failure,
                parts: Failure | None = None) -> SaddleStep:
    """One step of a saddle rollout, ``(x, tau, dt) -> (l(x) or its parts, x after dt)``: both players'
    inputs at ``p = grad V(x, tau)`` held over one RK4 step. A plain function of tensors, so a caller can
    ``torch.compile`` it once for many rollouts (:class:`~robustreach.neural.module.ValueModule` does)."""
    domain = model.domain

    def step(x: Tensor, tau: Tensor, dt: Tensor) -> tuple[Tensor, Tensor]:
        l, grad_l = parts_with_gradient(parts, x) if parts is not None else failure_with_gradient(failure, x)
        _, p, _ = net.value_and_derivatives(x, tau, l, grad_l)
        sol = model.fields(x).game(p, controls)
        return l, domain.wrap(rk4_step(lambda z: model.fields(z).played(sol), x, dt)).to(torch.float32)

    return step


@torch.no_grad()
def saddle_rollout_targets(net: ValueNetwork, model: UncertainModel, controls: ControlBox, failure: Failure,
                           x0: Tensor, tau0: float, dt: float, parts: Failure | None = None,
                           step: SaddleStep | None = None, part_labels: bool = False) -> RolloutTargets:
    """Roll ``x0`` out over ``tau0`` under the network's saddle strategies and label every point passed.

    Both players' inputs are held over each RK4 step of length ``tau0 / ceil(tau0 / dt)`` (as the
    certification's rollouts), at ``p = grad V(x, tau0 - t)``. ``failure``: the fit's ``l`` (its edges
    folded in, so leaving the box fails); ``parts``: its parts, for a network with heads; ``part_labels`` (with
    ``parts``): also give each point every part's outcome, ``part_target``. Targets are floored like the network
    (``max(J, -c)``). The end points (``tau = 0``, where ``V = l`` exactly) are left out. ``step``:
    :func:`saddle_step` of the same arguments, possibly compiled (built here if None).
    """
    step = step or saddle_step(net, model, controls, failure, parts)
    steps = rollout_steps(tau0, dt)
    dt = tau0 / steps
    x = x0.to(torch.float32)
    dt_t = torch.tensor(dt, dtype=x.dtype, device=x.device)  # a tensor: a compiled step does not recompile per dt
    states, taus, ls = [], [], []
    for k in range(steps):
        tau = torch.full((x.shape[0],), tau0 - k * dt, dtype=x.dtype, device=x.device)
        l, x_next = step(x, tau, dt_t)
        states.append(x)
        taus.append(tau)
        ls.append(l)
        x = x_next
    path = torch.stack(states + [x], 1)  # (B, steps + 1, n)
    flat = path.reshape(-1, path.shape[-1])
    outcome = later_minimum(failure(flat).reshape(path.shape[:2]))[:, :steps]
    part_outcome = None
    if part_labels and parts is not None:  # (B, steps, K), then in the points' order (step-major, as torch.cat)
        part_outcome = later_minimum(parts(flat).reshape(*path.shape[:2], -1))[:, :steps]
        part_outcome = part_outcome.transpose(0, 1).reshape(-1, part_outcome.shape[-1])
    if net.floor is not None:
        outcome = outcome.clamp(min=-net.floor)
        part_outcome = None if part_outcome is None else part_outcome.clamp(min=-net.floor)
    return RolloutTargets(torch.cat(states), torch.cat(taus), torch.cat(ls), outcome.T.reshape(-1), x0.shape[0],
                          part_outcome)


__all__ = ["RolloutTargets", "SaddleStep", "later_minimum", "rollout_steps", "saddle_rollout_targets", "saddle_step"]
