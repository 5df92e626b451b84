"""Rollouts of a neural value's safety controller for certification, on :mod:`robustreach.simulation`.

:func:`robustreach.simulation.worst_case_rollout` plays the game at ``grad V(x, T)``. A finite-horizon
neural value knows ``V(x, tau)`` at every time-to-go, so certification plays it at ``grad V(x, T - t)``
(time-varying), with a sampled-data controller: both players' inputs are held over each RK4 step while the
dynamics are evaluated at every stage. The bookkeeping (recording, stop at failure) is
:func:`~robustreach.simulation.simulate`'s, the integrator :func:`~robustreach.simulation.rk4_step`, the
strategies :meth:`~robustreach.uncertainty.model.ModelFields.game`'s.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..integrators import rk4_step
from ..simulation import RolloutResult, check_states, num_steps, simulate
from ..systems.base import ControlAffineSystem, StateDomain
from ..uncertainty.model import UncertainModel
from .value import NeuralValue


def _unbounded(domain: StateDomain) -> StateDomain:
    """The domain with its non-periodic bounds removed: a rollout that leaves the box goes on (the
    tabulated fields extend constantly), and leaving is reported as ``left_domain``. With conservative
    edges (the default) the value's ``failure`` is negative outside the box, so leaving is also a failure."""
    lo = tuple(a if p else -math.inf for a, p in zip(domain.lo, domain.periodic))
    hi = tuple(b if p else math.inf for b, p in zip(domain.hi, domain.periodic))
    return StateDomain(lo, hi, domain.periodic, domain.names)


@torch.no_grad()
def controller_rollout(value: NeuralValue, x0, dt: float, model: UncertainModel | None = None,
                       plant: ControlAffineSystem | None = None, time_varying: bool = True) -> RolloutResult:
    """Simulate ``x0`` over the value's horizon under its robust safety controller.

    Without ``plant``: the uncertain ``model`` (default: the value's own tabulated fields, i.e. the
    deployed controller exactly) with both players' saddle strategies of ``model``'s game at ``p = grad V``:
    ``u*`` against ``d1* = -D1 sign(p)``, ``d2* = -D2 sign(p u*)``. With ``plant``: the deployed ``u*``
    (the value's fields) on the plant's own dynamics. ``time_varying``: ``p = grad V(x, T - t)`` (else
    ``grad V(x, T)``). ``dt`` is shortened so the steps end exactly at the horizon. ``left_domain`` in the
    result: the trajectory left the value's box in a non-periodic dim at some step (it is not stopped).
    """
    steps = max(1, num_steps(value.horizon, dt))
    dt = value.horizon / steps
    domain = value.domain
    x = domain.wrap(check_states(x0, domain.dim))
    model = model or value.as_uncertain_model()

    def advance(xa: Tensor, t: float) -> tuple[Tensor, Tensor, None]:
        tau = max(0.0, value.horizon - t) if time_varying else value.horizon
        p = value.gradient(xa, tau)
        if plant is not None:
            u = value.fields(xa).game(p, value.controls).u
            return domain.wrap(rk4_step(lambda z: plant.dynamics(z, u), xa, dt)), u, None
        sol = model.fields(xa).game(p, value.controls)

        return domain.wrap(rk4_step(lambda z: model.fields(z).played(sol), xa, dt)), sol.u, None

    result = simulate(advance, x, value.controls.dim, dt, steps, value.failure, _unbounded(domain), False)
    lo, hi = domain.tensors()
    bounded = ~torch.tensor(domain.periodic)
    outside = (((result.states < lo) | (result.states > hi)) & bounded).any(-1).any(-1)
    result.left_domain = outside
    return result


def rollout_failures(value: NeuralValue, x0: Tensor, model: UncertainModel | None = None,
                     plant: ControlAffineSystem | None = None, dt: float = 0.005,
                     time_varying: bool = True) -> tuple[Tensor, Tensor]:
    """``(failed, left_domain)`` booleans ``(B,)`` of :func:`controller_rollout`."""
    r = controller_rollout(value, x0, dt, model, plant, time_varying)
    return r.failed, r.left_domain


def rollout_outcomes(value: NeuralValue, x0: Tensor, model: UncertainModel | None = None,
                     plant: ControlAffineSystem | None = None, dt: float = 0.005,
                     time_varying: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """``(failed, left_domain, margin)`` of :func:`controller_rollout`, with ``margin = min_t l(x(t))`` ``(B,)``
    over the recorded states (negative exactly when ``failed``): how close each start came to failing."""
    r = controller_rollout(value, x0, dt, model, plant, time_varying)
    B, T, n = r.states.shape
    margin = value.failure(r.states.reshape(B * T, n)).reshape(B, T).amin(1)
    return r.failed, r.left_domain, margin


__all__ = ["controller_rollout", "rollout_failures", "rollout_outcomes"]
