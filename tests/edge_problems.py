"""The drift problem of the edge tests (tests/test_grid.py, tests/test_neural_edges.py): a state must leave
through the right edge of the box within the horizon, with nothing to fail inside."""
from __future__ import annotations

import torch

from robustreach.systems import ControlBox, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel


def drift_problem():
    """``(model, l)``: ``x1' = 1 + u``, ``|u| <= 0.5``, on ``[0, 2] x [-1, 1]`` with ``l = 1`` (nothing to
    fail inside): within 0.5 s a state leaves through the right edge whatever the control iff ``x1 > 1.75``."""
    domain = StateDomain((0.0, -1.0), (2.0, 1.0), (False, False))

    def fields(x: torch.Tensor) -> ModelFields:
        f1 = torch.zeros_like(x)
        f1[:, 0] = 1.0
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        f2[:, 0, 0] = 1.0
        return ModelFields(f1, f2, torch.zeros_like(f1), torch.zeros_like(f2))

    model = UncertainModel(fields, ControlBox((-0.5,), (0.5,)), domain, "drift")
    never_fails = lambda x: torch.ones(x.shape[0], dtype=x.dtype)  # noqa: E731
    return model, never_fails
