"""Total-variation-diminishing Runge-Kutta steps for ``dV/dtau = rate(V)``, in Shu-Osher form.

Every stage of these schemes is the convex combination ``(1 - b) V + b E(W)`` of the step's start
``V`` and a forward-Euler step ``E(W) = W + dt rate(W)`` from the previous stage ``W``. A scheme is a
table of the weights ``b``, and the solver needs (and compiles) only the Euler step.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

Rate = Callable[[Tensor], Tensor]
Euler = Callable[[Tensor, Tensor], Tensor]  # (W, dt) -> W + dt * rate(W)

SHU_OSHER: dict[str, tuple[float, ...]] = {
    "tvd_rk1": (1.0,),                     # forward Euler
    "tvd_rk2": (1.0, 0.5),                 # Heun
    "tvd_rk3": (1.0, 0.25, 2.0 / 3.0),     # Shu-Osher third order
}
INTEGRATORS = tuple(SHU_OSHER)


def euler_step(rate: Rate) -> Euler:
    def euler(w: Tensor, dt: Tensor) -> Tensor:
        return w + dt * rate(w)

    return euler


def get_weights(name: str) -> tuple[float, ...]:
    if name not in SHU_OSHER:
        raise ValueError(f"unknown time integrator {name!r}; known: {sorted(SHU_OSHER)}")
    return SHU_OSHER[name]


def tvd_rk(euler: Euler, v: Tensor, dt: Tensor, weights: Sequence[float]) -> Tensor:
    """One step: ``W <- (1 - b) V + b E(W)`` for each stage weight ``b``, from ``W = V``."""
    w = v
    for b in weights:
        e = euler(w, dt)
        w = e if b == 1.0 else torch.lerp(v, e, b)
    return w


def tvd_rk1(rate: Rate, v: Tensor, dt: Tensor) -> Tensor:
    return tvd_rk(euler_step(rate), v, dt, SHU_OSHER["tvd_rk1"])


def tvd_rk2(rate: Rate, v: Tensor, dt: Tensor) -> Tensor:
    return tvd_rk(euler_step(rate), v, dt, SHU_OSHER["tvd_rk2"])


def tvd_rk3(rate: Rate, v: Tensor, dt: Tensor) -> Tensor:
    return tvd_rk(euler_step(rate), v, dt, SHU_OSHER["tvd_rk3"])
