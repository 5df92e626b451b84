"""The finite-horizon safety controller: ``u*(x, t)`` from ``grad V(x, T - t)``, as the BRT prescribes.

A value solved over a horizon ``T`` promises safety for ``T`` seconds to the controller that plays the
game with the value at the remaining time-to-go. Using ``grad V(x, T)`` for the whole horizon (the
stationary filter) is exact only once the value has converged; before that, it can fail from inside the
set (the pendulum ablation at M = 1000 and 2000 did, 0.3-5% of starts). This controller reads the
snapshots a grid solve keeps (``save_times``) or a neural value's time input.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..hamiltonian import control_gains, optimal_control
from ..value import ValueFunction


class TimeVaryingSafetyController:
    """``u*(x, t) = argmax_u min_d <grad V(x, T - t), f>`` for ``t`` in ``[0, T]`` seconds since the start.

    value: a value with a time axis: a grid value solved with snapshots (``gradient_at_time_np``) or a
    neural value (``gradient(x, tau)``). horizon: ``T`` (default: the value's own). After ``T`` the
    controller keeps ``grad V(x, 0)`` (the promise has run out; it still plays the game).
    """

    time_varying = True  # rollouts call policy(x, t)

    def __init__(self, value: ValueFunction, horizon: float | None = None) -> None:
        self.value = value
        self.horizon = float(horizon if horizon is not None else value.horizon)
        if not self.horizon > 0:
            raise ValueError(f"a time-varying controller needs a positive horizon, got {self.horizon}")
        if not (hasattr(value, "gradient_at_time_np") or hasattr(value, "net")):
            raise TypeError(f"{type(value).__name__} has no time axis; solve the grid with save_times")
        self._lo = np.asarray(value.controls.lo, np.float64)
        self._hi = np.asarray(value.controls.hi, np.float64)

    def gradient(self, x: np.ndarray, t: float) -> np.ndarray:
        """``grad V(x, T - t)`` at states ``(B, n)``."""
        tau = min(max(self.horizon - t, 0.0), self.horizon)
        if hasattr(self.value, "gradient_at_time_np"):
            return self.value.gradient_at_time_np(x, tau)
        xt = torch.as_tensor(x, dtype=torch.float32)
        return self.value.gradient(xt, tau).double().numpy()

    def __call__(self, x: Tensor, t: float) -> Tensor:
        xs = x.detach().cpu().numpy().astype(np.float64)
        p = self.gradient(xs, t)
        q = self.value.query_np(xs)
        a, s = control_gains(p, q.f2, q.D2)
        return torch.as_tensor(optimal_control(a, s, self._lo, self._hi), dtype=torch.float32)


__all__ = ["TimeVaryingSafetyController"]
