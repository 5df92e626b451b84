"""Lax-Friedrichs coefficients: per node (the default, as hj_reachability), neighbourhood max, grid max.

The flux at a node evaluates H there only, so the node's own bound on ``|dH/dp_i|`` keeps it monotone;
the larger coefficients only add dissipation. These tests check the ordering of the three, that the
per-node solve is stable and the most accurate where a speed varies along its own axis (where they
differ), on a problem with an exact answer.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robustreach.grid import Grid, SolverSettings, solve_brt
from robustreach.grid.dissipation import cfl_time_step, dissipation_coefficients
from robustreach.systems import ControlBox, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel

QUIET = dict(progress=False, device="cpu")
KINDS = ("node", "local", "global")


def varying_speed_model(swing: float = 0.6) -> UncertainModel:
    """``x1' = 1 + swing sin(x1)`` on the periodic ``[0, 2 pi)``; ``x2`` (a bounded axis) does not move.
    The speed, and so ``|dH/dp_1|``, varies along ``x1`` itself: the three coefficient rules differ."""
    domain = StateDomain((0.0, -1.0), (2 * math.pi, 1.0), (True, False))

    def fields(x: torch.Tensor) -> ModelFields:
        f1 = torch.zeros_like(x)
        f1[:, 0] = 1.0 + swing * torch.sin(x[:, 0])
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        return ModelFields(f1, f2, torch.zeros_like(f1), torch.zeros_like(f2))

    return UncertainModel(fields, ControlBox((-1.0,), (1.0,)), domain, "varying_speed")


def exact_tube(x1: np.ndarray, tau: float, swing: float = 0.6, steps: int = 4000) -> np.ndarray:
    """``min cos`` along ``x1' = 1 + swing sin(x1)`` over ``[0, tau]`` (the path only moves forward, so the
    min over the interval it sweeps), the path integrated by RK4 in float64."""
    x, h = x1.astype(np.float64).copy(), tau / steps
    speed = lambda y: 1.0 + swing * np.sin(y)  # noqa: E731
    for _ in range(steps):
        k1 = speed(x)
        k2 = speed(x + 0.5 * h * k1)
        k3 = speed(x + 0.5 * h * k2)
        k4 = speed(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    end = x
    holds_trough = np.floor((end - math.pi) / (2 * math.pi)) >= np.ceil((x1 - math.pi) / (2 * math.pi))
    return np.where(holds_trough, -1.0, np.minimum(np.cos(x1), np.cos(end)))


def cos_failure(x: torch.Tensor) -> torch.Tensor:
    return torch.cos(x[:, 0])


def test_per_node_coefficients_are_the_smallest_bound_and_allow_the_longest_step():
    model = varying_speed_model()
    grid = Grid.from_domain(model.domain, (32, 5))
    fields = model.fields(grid.points(dtype=torch.float64))
    magnitude = fields.magnitude(model.controls)
    alpha = {k: dissipation_coefficients(magnitude, grid.shape, grid.periodic, k).expand(2, *grid.shape)
             for k in KINDS}
    # Per node is |f_i| at the node itself: the bound the node's flux needs, and nothing more.
    assert torch.equal(alpha["node"].reshape(2, -1).T, magnitude)
    assert (alpha["node"] <= alpha["local"]).all() and (alpha["local"] <= alpha["global"]).all()
    assert (alpha["node"] < alpha["local"]).any() and (alpha["local"] < alpha["global"]).any()
    steps = [cfl_time_step(alpha[k], grid.spacing, 0.8) for k in KINDS]
    assert steps[0] >= steps[1] >= steps[2]


def test_per_node_dissipation_is_stable_and_closest_to_the_exact_tube_where_speed_varies():
    model, tau = varying_speed_model(), 1.0
    grid = Grid.from_domain(model.domain, (48, 5))
    exact = exact_tube(grid.axes_np()[0], tau)
    errors = {}
    for upwind, integrator in (("first_order", "tvd_rk1"), ("weno5", "tvd_rk3")):
        for kind in KINDS:
            settings = SolverSettings(dissipation=kind, edges="extrapolate", upwind=upwind, integrator=integrator)
            sol = solve_brt(model, cos_failure, grid, settings, tau, save_times=5, **QUIET)
            v = sol.values.numpy()
            assert (np.diff(v, axis=0) <= 0).all() and sol.max_increase <= 0  # the tube never rises
            if upwind == "first_order":  # monotone with the node's own bound: no undershoot below min l
                assert v.min() >= -1 - 1e-6
            err = np.abs(sol.value.numpy()[:, 2] - exact)
            errors[upwind, kind] = (float(err.mean()), float(err.max()))
    # Less dissipation, less error: the rules differ only in how much they smear the kinks of V.
    for stat in (0, 1):
        first = [errors["first_order", k][stat] for k in KINDS]
        assert first[0] < first[1] < first[2], errors
        assert errors["weno5", "node"][stat] < errors["weno5", "global"][stat], errors
    assert errors["weno5", "node"][0] < 0.001


@pytest.mark.parametrize("kind", KINDS)
def test_every_dissipation_rule_solves_the_same_set_on_a_constant_speed(kind):
    """Where the speed does not vary, all three rules give one coefficient: the same solve, to rounding."""
    model = varying_speed_model(swing=0.0)
    grid = Grid.from_domain(model.domain, (32, 5))
    base = solve_brt(model, cos_failure, grid, SolverSettings(dissipation="global"), 0.5, **QUIET)
    sol = solve_brt(model, cos_failure, grid, SolverSettings(dissipation=kind), 0.5, **QUIET)
    assert sol.steps == base.steps and torch.allclose(sol.value, base.value, atol=1e-6, rtol=0)
