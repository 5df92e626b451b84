"""Batched simulation shared by every consumer: RK4, the stop-at-failure bookkeeping, and the value's own
worst-case game (``u*`` against the minimising ``d1*, d2*``), used to evaluate and to certify safe sets.

It sits just above the value interface, so solvers (neural certification) and evaluation both use it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import torch
from torch import Tensor

from .integrators import rk4_step
from .systems import rebuild_system
from .systems.base import StateDomain
from .value import ValueFunction

Integrator = Literal["euler", "rk4"]


@dataclass
class RolloutResult:
    """Trajectories of a batch of starts (torch, float32 on the CPU).

    states ``(B, T + 1, n)``, controls ``(B, T, m)`` (zero after a trajectory stopped), failed ``(B,)``
    (``failure(x) < 0`` at some step, the start included), time_to_failure ``(B,)`` in seconds (``inf``
    if never), left_domain ``(B,)`` (left the plant's domain in a non-periodic dimension before failing;
    integration stops there too), interventions ``(B, T)`` when the policy was a safety filter (False
    after a trajectory stopped), active ``(B, T)`` (the step was integrated).
    """

    states: Tensor
    controls: Tensor
    failed: Tensor
    time_to_failure: Tensor
    left_domain: Tensor
    active: Tensor
    dt: float
    interventions: Tensor | None = None

    @property
    def times(self) -> Tensor:
        """``(T + 1,)`` seconds from the start."""
        return self.dt * torch.arange(self.states.shape[1], dtype=self.states.dtype)

    @property
    def failure_rate(self) -> float:
        return float(self.failed.float().mean())

    @property
    def intervention_rate(self) -> float | None:
        """Share of integrated steps at which the filter intervened (None without a filter)."""
        if self.interventions is None:
            return None
        steps = self.active.sum()
        return float(self.interventions.sum() / steps) if steps > 0 else 0.0

    def summary(self) -> dict:
        """Counts for reports: starts, failures, interventions, mean time to failure of the failures."""
        ttf = self.time_to_failure[self.failed]
        return {"starts": int(self.failed.numel()), "failures": int(self.failed.sum()),
                "failure_rate": self.failure_rate, "left_domain": int(self.left_domain.sum()),
                "mean_time_to_failure": float(ttf.mean()) if ttf.numel() else math.inf,
                "intervention_rate": self.intervention_rate,
                "interventions": None if self.interventions is None else int(self.interventions.sum())}


def num_steps(horizon: float, dt: float) -> int:
    """Steps of ``dt`` that cover ``horizon`` seconds (a horizon that is a multiple of dt gives exactly that)."""
    if not (dt > 0 and horizon >= 0 and math.isfinite(dt) and math.isfinite(horizon)):
        raise ValueError(f"need dt > 0 and a finite horizon >= 0, got dt={dt}, horizon={horizon}")
    return max(0, math.ceil(horizon / dt - 1e-9))


def simulate(advance: Callable[[Tensor, float], tuple[Tensor, Tensor, Tensor | None]], x: Tensor, m: int, dt: float,
              steps: int, failure: Callable[[Tensor], Tensor], domain: StateDomain, track: bool) -> RolloutResult:
    """The bookkeeping both rollouts share: step the running rows, record, stop at failure or domain exit."""
    B, n = x.shape
    states = torch.empty(B, steps + 1, n)
    controls = torch.zeros(B, steps, m)
    active = torch.zeros(B, steps, dtype=torch.bool)
    interventions = torch.zeros(B, steps, dtype=torch.bool) if track else None
    states[:, 0] = x
    failed = failure(x) < 0
    left = ~domain.contains(x) & ~failed
    ttf = torch.where(failed, torch.zeros(B), torch.full((B,), math.inf))
    for k in range(steps):
        run = ~(failed | left)
        idx = run.nonzero().squeeze(1)
        nxt = x.clone()
        if idx.numel():
            stepped, u, intervened = advance(x[idx], k * dt)
            nxt[idx] = stepped.float()
            controls[idx, k] = u.float()
            active[idx, k] = True
            if track and intervened is not None:
                interventions[idx, k] = torch.as_tensor(intervened, dtype=torch.bool)
        x = nxt
        states[:, k + 1] = x
        newly = run & (failure(x) < 0)
        ttf[newly] = (k + 1) * dt
        failed = failed | newly
        left = left | (run & ~newly & ~domain.contains(x))
    return RolloutResult(states, controls, failed, ttf, left, active, dt, interventions)


def check_states(x0, dim: int) -> Tensor:
    """Start states as a float32 ``(B, n)`` tensor; ``(n,)`` is one start. Refuses bad shapes and NaN/inf."""
    x = torch.as_tensor(x0, dtype=torch.float32)
    x = x.unsqueeze(0) if x.ndim == 1 else x
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"start states must have shape (B, {dim}) or ({dim},), got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError("start states contain NaN or inf")
    return x


def _failure_of(value: ValueFunction) -> Callable[[Tensor], Tensor]:
    """The failure function a value was solved for: its own (if it carries one) or its registered system's."""
    own = getattr(value, "failure", None)
    if callable(own):
        return own
    desc = value.system or {}
    try:
        return rebuild_system(desc).failure
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"cannot rebuild the failure function of system {desc.get('name')!r}; pass failure=") from err


@torch.no_grad()
def worst_case_rollout(value: ValueFunction, x0, dt: float, horizon: float,
                       failure: Callable[[Tensor], Tensor] | None = None,
                       integrator: Integrator = "euler") -> RolloutResult:
    """The game on the value's own uncertain model: ``u*`` against the minimising ``d1*, d2*``.

    ``x' = f1 + d1* + (f2 + d2*) u*`` with the saddle strategies of
    :func:`~robustreach.hamiltonian.robust_hamiltonian` at ``grad V``, both players in state feedback
    (with ``rk4`` they are re-evaluated at every stage). Starts in the robust safe set that fail here
    refute the set (used to certify it). failure: ``l(x)`` (default: the value's own, else that of its
    registered system).
    """
    if integrator not in ("euler", "rk4"):
        raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
    fail = failure or _failure_of(value)
    domain = value.domain
    x = domain.wrap(check_states(x0, domain.dim))

    def game(z: Tensor) -> tuple[Tensor, Tensor]:
        fields = value.fields(z)
        sol = fields.game(value.gradient(z), value.controls)
        return fields.played(sol), sol.u

    def advance(xa: Tensor, t: float) -> tuple[Tensor, Tensor, None]:
        xdot, u = game(xa)
        stepped = xa + dt * xdot if integrator == "euler" else rk4_step(lambda z: game(z)[0], xa, dt)
        return domain.wrap(stepped), u, None

    return simulate(advance, x, value.controls.dim, dt, num_steps(horizon, dt), fail, domain, False)


__all__ = ["RolloutResult", "simulate", "worst_case_rollout", "rk4_step", "num_steps", "check_states", "Integrator"]
