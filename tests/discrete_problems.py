"""Shared problems of the discrete-time solver's tests (tests/test_discrete*.py): a nonlinear pendulum-like
model with state-dependent bounds and its solve."""
from __future__ import annotations

import pytest
import torch

from robustreach.grid import Grid
from robustreach.grid.discrete import DiscreteSettings, solve_discrete
from robustreach.grid.discrete_value import DiscreteGridValue
from robustreach.systems import ControlBox, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel

CPU = {"device": "cpu"}


@pytest.fixture(autouse=True)
def one_thread():
    """These problems are tiny: per-op overhead dominates and a second thread only adds contention."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---- exact discrete-time safe sets of x+ = A x + B u by polygon reasoning --------------------------


def pendulum_like() -> UncertainModel:
    """``x1' = x2``, ``x2' = 2 sin x1 + (1 + d2) u + d1`` with state-dependent bounds (a nonlinear test model)."""
    domain = StateDomain((-1.5, -3.0), (1.5, 3.0), (False, False), ("q", "qdot"))

    def fields(x: torch.Tensor) -> ModelFields:
        f1 = torch.stack([x[:, 1], 2.0 * torch.sin(x[:, 0])], 1)
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        f2[:, 1, 0] = 1.0
        D1 = torch.zeros_like(f1)
        D1[:, 1] = 0.2 + 0.2 * x[:, 0].abs()
        D2 = torch.zeros_like(f2)
        D2[:, 1, 0] = 0.1
        return ModelFields(f1, f2, D1, D2)

    return UncertainModel(fields, ControlBox((-2.0,), (2.0,)), domain, "pendulum-like")


def keep_in_q(x: torch.Tensor) -> torch.Tensor:
    return 1.0 - x[:, 0].abs()


def solve_pendulum(steps: int | None = 25, save_every: int | None = None,
                   **kw) -> tuple[DiscreteGridValue, UncertainModel]:
    model = pendulum_like()
    grid = Grid.from_domain(model.domain, (41, 41))
    settings = DiscreteSettings(dt=0.1, controls_per_axis=5, **{"substeps": 4, **kw})
    sol = solve_discrete(model, keep_in_q, grid, settings, steps=steps, save_every=save_every, **CPU)
    system = {"name": "pendulum_like_test"}
    return DiscreteGridValue.from_solution(sol, grid, system, model.controls, model.domain), model
