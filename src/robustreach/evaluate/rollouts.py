"""Closed-loop rollouts: a plant under a policy or a safety filter, and the value's own worst-case game.

Both run batched over start states and stop integrating a trajectory once it fails (or leaves the
plant's domain), so a failed start never feeds an unknown state to a filter that would rightly refuse it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Sequence, Union

import torch
from torch import Tensor

from ..systems.base import ControlAffineSystem, StateDomain
from ..value import ValueFunction

Policy = Callable[[Tensor], Tensor]
Nominal = Union[Callable[[Tensor], Tensor], Tensor, Sequence[float]]
Disturbance = Union[Callable[[Tensor, Tensor, float], Tensor], Tensor, Sequence[float]]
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


def _states(x0, dim: int) -> Tensor:
    x = torch.as_tensor(x0, dtype=torch.float32)
    x = x.unsqueeze(0) if x.ndim == 1 else x
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"start states must have shape (B, {dim}) or ({dim},), got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError("start states contain NaN or inf")
    return x


def _outside(domain: StateDomain, x: Tensor) -> Tensor:
    return ~domain.contains(x)


def _disturbance_fn(disturbance: Disturbance | None, dim: int) -> Callable[[Tensor, Tensor, float], Tensor] | None:
    if disturbance is None or callable(disturbance):
        return disturbance
    d = torch.as_tensor(disturbance, dtype=torch.float32)
    if d.shape != (dim,):
        raise ValueError(f"a constant disturbance must have shape ({dim},), got {tuple(d.shape)}")
    return lambda x, u, t: d.expand_as(x)


def _nominal_fn(nominal: Nominal | None, m: int) -> Callable[[Tensor], Tensor] | None:
    if nominal is None or callable(nominal):
        return nominal
    u = torch.as_tensor(nominal, dtype=torch.float32)
    if u.shape != (m,):
        raise ValueError(f"a constant nominal control must have shape ({m},), got {tuple(u.shape)}")
    return lambda x: u.expand(x.shape[0], m)


def rk4_step(f: Callable[[Tensor], Tensor], x: Tensor, dt: float) -> Tensor:
    """Classical fourth-order Runge-Kutta step of ``x' = f(x)``."""
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _act(policy, nominal, x: Tensor, m: int) -> tuple[Tensor, Tensor | None]:
    from ..filter import SafetyFilter  # the filter imports value machinery; keep this module light

    if isinstance(policy, SafetyFilter):
        if nominal is None:  # the safety controller alone
            return policy.safe_control(x), torch.ones(x.shape[0], dtype=torch.bool)
        u, intervened = policy.filter(x, nominal(x))
        return u, intervened
    u = torch.as_tensor(policy(x), dtype=torch.float32)
    if u.shape != (x.shape[0], m):
        raise ValueError(f"the policy returned controls of shape {tuple(u.shape)}, expected ({x.shape[0]}, {m})")
    return u, None


@torch.no_grad()
def rollout(plant: ControlAffineSystem, policy: Policy | "SafetyFilter", x0, dt: float, horizon: float,  # noqa: F821
            nominal: Nominal | None = None, integrator: Integrator = "euler", disturbance: Disturbance | None = None,
            generator: torch.Generator | None = None) -> RolloutResult:
    """Simulate ``plant`` from starts ``x0 (B, n)`` for ``horizon`` seconds in steps of ``dt``.

    policy: a function of the states ``(B, n) -> (B, m)``, or a :class:`~robustreach.filter.SafetyFilter`
    that filters ``nominal`` (a function of the states, or one constant control ``(m,)``); a filter with
    no nominal applies its safety controller ``u*`` at every step. The control is held over each step.
    integrator: ``euler`` uses ``plant.step`` (the plant's own simulator, e.g. the TurtleBot's process
    noise, drawn from ``generator``); ``rk4`` integrates ``plant.dynamics`` (no process noise).
    disturbance: added to the state derivative, a function ``(x, u, t) -> (B, n)`` or a constant ``(n,)``.
    """
    if integrator not in ("euler", "rk4"):
        raise ValueError(f"integrator must be 'euler' or 'rk4', got {integrator!r}")
    n, m = plant.state_dim, plant.control_dim
    x = plant.domain.wrap(_states(x0, n))
    nominal_fn, dist_fn = _nominal_fn(nominal, m), _disturbance_fn(disturbance, n)
    from ..filter import SafetyFilter
    is_filter = isinstance(policy, SafetyFilter)

    def advance(xa: Tensor, t: float) -> tuple[Tensor, Tensor, Tensor | None]:
        ua, iva = _act(policy, nominal_fn, xa, m)
        ua = torch.as_tensor(ua, dtype=torch.float32)
        return _advance(plant, xa, ua, dt, t, integrator, dist_fn, generator), ua, iva

    return _simulate(advance, x, m, dt, num_steps(horizon, dt), plant.failure, plant.domain, is_filter)


def _simulate(advance: Callable[[Tensor, float], tuple[Tensor, Tensor, Tensor | None]], x: Tensor, m: int, dt: float,
              steps: int, failure: Callable[[Tensor], Tensor], domain: StateDomain, track: bool) -> RolloutResult:
    """The bookkeeping both rollouts share: step the running rows, record, stop at failure or domain exit."""
    B, n = x.shape
    states = torch.empty(B, steps + 1, n)
    controls = torch.zeros(B, steps, m)
    active = torch.zeros(B, steps, dtype=torch.bool)
    interventions = torch.zeros(B, steps, dtype=torch.bool) if track else None
    states[:, 0] = x
    failed = failure(x) < 0
    left = _outside(domain, x) & ~failed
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
        left = left | (run & ~newly & _outside(domain, x))
    return RolloutResult(states, controls, failed, ttf, left, active, dt, interventions)


def _advance(plant: ControlAffineSystem, x: Tensor, u: Tensor, dt: float, t: float, integrator: str,
             disturbance, generator) -> Tensor:
    if integrator == "euler":
        nxt = plant.step(x, u, dt, generator=generator)
        if disturbance is not None:
            nxt = plant.domain.wrap(nxt + dt * disturbance(x, u, t))
        return nxt

    def rate(z: Tensor) -> Tensor:
        xdot = plant.dynamics(z, u)
        return xdot if disturbance is None else xdot + disturbance(z, u, t)

    return plant.domain.wrap(rk4_step(rate, x, dt))


def _failure_of(value: ValueFunction) -> Callable[[Tensor], Tensor]:
    """The failure function a value was solved for: its own (if it carries one) or its registered system's."""
    own = getattr(value, "failure", None)
    if callable(own):
        return own
    from ..systems import make_system
    desc = value.system or {}
    try:
        return make_system(desc["name"], **desc.get("params", {})).failure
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
    x = domain.wrap(_states(x0, domain.dim))

    def game(z: Tensor) -> tuple[Tensor, Tensor]:
        fields = value.fields(z)
        sol = fields.game(value.gradient(z), value.controls)
        xdot = fields.f1 + sol.d1 + torch.einsum("bnm,bm->bn", fields.f2 + sol.d2, sol.u)
        return xdot, sol.u

    def advance(xa: Tensor, t: float) -> tuple[Tensor, Tensor, None]:
        xdot, u = game(xa)
        stepped = xa + dt * xdot if integrator == "euler" else rk4_step(lambda z: game(z)[0], xa, dt)
        return domain.wrap(stepped), u, None

    return _simulate(advance, x, value.controls.dim, dt, num_steps(horizon, dt), fail, domain, False)


__all__ = ["RolloutResult", "rollout", "worst_case_rollout", "rk4_step", "num_steps"]
