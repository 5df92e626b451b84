"""Closed-loop rollouts: a plant under a policy or a safety filter, and the value's own worst-case game.

Both run batched over start states and stop integrating a trajectory once it fails (or leaves the
plant's domain), so a failed start never feeds an unknown state to a filter that would rightly refuse it.
"""
from __future__ import annotations

from typing import Callable, Sequence, Union

import torch
from torch import Tensor

from ..integrators import rk4_step
from ..simulation import Integrator, RolloutResult, check_states, num_steps, simulate, worst_case_rollout
from ..systems.base import ControlAffineSystem

Policy = Callable[[Tensor], Tensor]
Nominal = Union[Callable[[Tensor], Tensor], Tensor, Sequence[float]]
Disturbance = Union[Callable[[Tensor, Tensor, float], Tensor], Tensor, Sequence[float]]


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


def _act(policy, nominal, x: Tensor, m: int, t: float = 0.0) -> tuple[Tensor, Tensor | None]:
    from ..filter import SafetyFilter  # the filter imports value machinery; keep this module light

    if isinstance(policy, SafetyFilter):
        if nominal is None:  # the safety controller alone
            return policy.safe_control(x), torch.ones(x.shape[0], dtype=torch.bool)
        u, intervened = policy.filter(x, nominal(x))
        return u, intervened
    # A time-varying policy (e.g. the finite-horizon safety controller) also gets the time since the start.
    u = torch.as_tensor(policy(x, t) if getattr(policy, "time_varying", False) else policy(x), dtype=torch.float32)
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
    x = plant.domain.wrap(check_states(x0, n))
    nominal_fn, dist_fn = _nominal_fn(nominal, m), _disturbance_fn(disturbance, n)
    from ..filter import SafetyFilter
    is_filter = isinstance(policy, SafetyFilter)

    def advance(xa: Tensor, t: float) -> tuple[Tensor, Tensor, Tensor | None]:
        ua, iva = _act(policy, nominal_fn, xa, m, t)
        ua = torch.as_tensor(ua, dtype=torch.float32)
        return _advance(plant, xa, ua, dt, t, integrator, dist_fn, generator), ua, iva

    return simulate(advance, x, m, dt, num_steps(horizon, dt), plant.failure, plant.domain, is_filter)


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


__all__ = ["RolloutResult", "rollout", "worst_case_rollout", "rk4_step", "num_steps"]
