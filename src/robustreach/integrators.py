"""Fixed-step ODE integrators shared by the simulators, the rollouts and the held-step backups (no imports:
any layer may use them)."""
from __future__ import annotations

from typing import Any, Callable


def rk4_step(f: Callable[[Any], Any], x: Any, dt: Any) -> Any:
    """Classical fourth-order Runge-Kutta step of ``x' = f(x)`` (``dt`` a number, or a tensor that broadcasts
    against ``x``: one step length a row)."""
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


__all__ = ["rk4_step"]
