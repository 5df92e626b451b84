"""A neural value's one-hold look-ahead for :class:`~robustreach.filter.discrete.DiscreteSafetyFilter`.

Where no grid can go (6-D and up), the sample-and-hold filter asks the neural value itself: for a control
held for ``dt`` from ``x``, the next state under the gradient-sign adversary of the value's own uncertain
model (:func:`~robustreach.neural.held_residual.worst_held_values`, RK4), and the value there at the full
horizon. That is an *estimate* of the worst next value, exact for a value linear over the reachable box;
the grid's :class:`~robustreach.grid.discrete_value.HeldStep` encloses the box instead. What holds is
what the value's certified level was checked for (worst-case held-control rollouts on the learned model),
not the grid solver's guarantee.
"""
from __future__ import annotations

import numpy as np
import torch

from ..neural.held_residual import worst_held_values
from ..neural.value import NeuralValue
from ..uncertainty.model import UncertainModel


class NeuralHeldStep:
    """Worst-case next values of a :class:`NeuralValue` under controls held for ``dt`` (module docstring).

    candidates: ``(C, m)`` held controls :meth:`best` chooses from; substeps: RK4 sub-steps of a hold;
    model: the uncertain model to step (default: the one the checkpoint stores).
    """

    def __init__(self, value: NeuralValue, dt: float, candidates: np.ndarray, substeps: int = 4,
                 model: UncertainModel | None = None) -> None:
        if not (np.isfinite(dt) and dt > 0) or substeps < 1:
            raise ValueError(f"need a finite dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
        self.value, self.dt, self.substeps = value, float(dt), int(substeps)
        self.candidates = np.asarray(candidates, np.float64).reshape(-1, value.controls.dim)
        self.model = model if model is not None else value.as_uncertain_model()

    def worst_next(self, x: np.ndarray, u: np.ndarray, tau_next: float | None = None) -> np.ndarray:
        """``(B,)`` float64: the worst next value of each row's control ``u`` held from ``x``, read at the
        time-to-go ``tau_next`` (default: the full horizon, as the filter reads it)."""
        xs = torch.as_tensor(np.asarray(x), dtype=torch.float32)
        us = torch.as_tensor(np.asarray(u), dtype=torch.float32).reshape(xs.shape[0], -1)
        B = xs.shape[0]
        hold = torch.full((B,), self.dt)
        tau = torch.full((B,), float(self.value.horizon if tau_next is None else tau_next))
        v = worst_held_values(self.value.net, self.model, self.value.failure, xs, us, hold, tau, self.substeps)
        return v.double().numpy()

    def best(self, x: np.ndarray, tau_next: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(u (B, m), W (B,))``: the candidate with the highest worst next value (at ``tau_next``, default the
        horizon), and that value."""
        x = np.asarray(x, np.float64)
        B, C = x.shape[0], self.candidates.shape[0]
        w = self.worst_next(np.repeat(x, C, 0), np.tile(self.candidates, (B, 1)), tau_next).reshape(B, C)
        k = w.argmax(1)
        return self.candidates[k], w[np.arange(B), k]


__all__ = ["NeuralHeldStep"]
