"""Conservative domain edges in the neural solver: the network solves the problem the grid solves, where
leaving the box through a non-periodic edge is failure (robustreach.systems.edges)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from robustreach.checkpoints import load_value
from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.systems import DoubleIntegrator
from robustreach.systems.edges import EdgeFoldedFailure, edge_margin
from robustreach.uncertainty.model import system_model

from edge_problems import drift_problem


def test_a_state_that_leaves_through_an_artificial_edge_is_unsafe_for_the_neural_solver(one_thread, tmp_path):
    model, never_fails = drift_problem()
    small = dict(hidden=(32, 32), batch_points=1024, pool_size=8_000, table_resolution=21, curriculum_fraction=0.5)
    value = fit_value(model, never_fails, 0.5, ValueTrainingConfig(steps=500, **small),
                      trainer_kwargs={"default_root_dir": str(tmp_path)})
    x1 = torch.linspace(0.0, 2.0, 201)
    x = torch.stack([x1, torch.zeros_like(x1)], 1)
    safe = (value.value(x) > 0).numpy()
    clear, leaves = (x1 > 0.1) & (x1 < 1.6), x1 > 1.85  # the exact boundary is 1.75
    assert safe[clear.numpy()].all() and not safe[leaves.numpy()].any(), safe
    assert value.info["edges"] == "conservative" and "caveats" not in value.info
    # The checkpoint keeps the folded failure function, and its numpy twin is the same function.
    value.save(tmp_path / "v.ckpt")
    loaded = load_value(tmp_path / "v.ckpt")
    xs = model.domain.sample(500, torch.Generator().manual_seed(1))
    torch.testing.assert_close(loaded.value(xs), value.value(xs))
    # Left out, nothing can fail, and the value says so.
    loose = fit_value(model, never_fails, 0.5, ValueTrainingConfig(steps=5, edges="extrapolate", **small),
                      trainer_kwargs={"default_root_dir": str(tmp_path)})
    assert (loose.value(x) > 0).all() and "edges" in loose.info["caveats"][0]


def test_the_folded_failure_is_min_of_l_and_the_edge_ramp_and_its_numpy_twin_agrees(one_thread):
    system = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)
    folded = EdgeFoldedFailure.of_domain(system.failure, system.domain, failure_np=system.failure_np)
    x = system.domain.sample(4000, torch.Generator().manual_seed(0)).double()
    x[:10, 1] = 2.0 + 0.1 * torch.arange(10)  # on and beyond the velocity edge
    margin = edge_margin(x, system.domain, folded.scale)
    torch.testing.assert_close(folded(x), torch.minimum(system.failure(x), margin))
    assert (folded(x[:10]) <= 0).all() and (folded(x[1:10]) < 0).all()
    # Only within the 5% band of an edge does the ramp bind.
    inner = ((x.abs() < 2.0 * 0.9).all(1))
    assert torch.equal(folded(x)[inner], system.failure(x)[inner])
    l_np, g_np = folded.failure_np(x.numpy())
    xg = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(folded(xg).sum(), xg)
    np.testing.assert_allclose(l_np, folded(x).numpy(), atol=1e-12)
    np.testing.assert_allclose(g_np, g.numpy(), atol=1e-9)


def test_the_smoothed_fold_is_below_the_hard_one_within_k_log_2_with_the_same_sign_off_the_kink(one_thread):
    """``edge_smooth``: a soft minimum, never above ``min(l, margin)`` (so never less safe), within
    ``k log 2`` of it, and equal to it where the two sides are far apart; its numpy twin is exact."""
    system = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)
    hard = EdgeFoldedFailure.of_domain(system.failure, system.domain, failure_np=system.failure_np)
    soft = EdgeFoldedFailure.of_domain(system.failure, system.domain, failure_np=system.failure_np, smooth=0.05)
    x = system.domain.sample(4000, torch.Generator().manual_seed(2)).double()
    k = 0.05 * soft.scale
    gap = hard(x) - soft(x)
    assert (gap >= -1e-12).all() and (gap <= k * np.log(2) + 1e-12).all()  # up to round-off
    far = (system.failure(x) - soft.margin(x)).abs() > 20 * k
    torch.testing.assert_close(soft(x)[far], hard(x)[far], rtol=0, atol=1e-8)
    l_np, g_np = soft.failure_np(x.numpy())
    xg = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(soft(xg).sum(), xg)
    np.testing.assert_allclose(l_np, soft(x).numpy(), atol=1e-12)
    np.testing.assert_allclose(g_np, g.numpy(), atol=1e-9)


def test_the_neural_and_grid_solvers_fold_the_same_edges(one_thread, tmp_path):
    """The network's failure function has the grid solver's zero level set on the grid's nodes."""
    from robustreach.grid import Grid
    from robustreach.systems.edges import fold_edges

    system = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)
    value = fit_value(system_model(system), system, 0.5, ValueTrainingConfig(steps=2, hidden=(8,), batch_points=64,
                                                                              pool_size=500, table_resolution=11),
                      trainer_kwargs={"default_root_dir": str(tmp_path)})
    grid = Grid.from_domain(system.domain, 41)
    pts = grid.points(dtype=torch.float64)
    on_grid = fold_edges(system.failure(pts), pts, grid)
    assert torch.equal(value.failure(pts.float()) > 0, on_grid.float() > 0)
    assert (value.value(pts.float()) <= value.failure(pts.float())).all()


def test_numpy_and_torch_queries_agree_on_a_value_with_edges_and_old_specs_load_without(one_thread, tmp_path):
    """The filter's numpy fast path and the torch path give the same ``min(V, l_edge)`` and gradient; a
    checkpoint spec without an ``edges`` entry (fitted before, or with ``extrapolate``) loads the plain l."""
    from robustreach.neural.value import NeuralValue

    system = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)
    value = fit_value(system_model(system), system, 0.5, ValueTrainingConfig(steps=30, hidden=(16, 16), batch_points=256,
                                                                              pool_size=2_000, table_resolution=11),
                      trainer_kwargs={"default_root_dir": str(tmp_path)})
    assert value.failure_spec["edges"]["rule"] == "conservative"
    xs = system.domain.sample(64, torch.Generator().manual_seed(5)).double().numpy()
    xs[:8, 1] = np.linspace(1.9, 2.0, 8)  # inside the velocity edge's ramp
    a, b = value.query_np_numpy(xs), value.query_np_torch(xs)
    np.testing.assert_allclose(a.value, b.value, atol=2e-5)
    np.testing.assert_allclose(a.gradient, b.gradient, atol=2e-3)
    assert (a.value[:8] <= value.failure(torch.as_tensor(xs[:8], dtype=torch.float32)).numpy() + 1e-6).all()
    spec = {k: v for k, v in value.failure_spec.items() if k != "edges"}
    plain = NeuralValue(value.net, spec, value.field_store, value.controls, value.domain, value.system)
    x = torch.as_tensor(xs, dtype=torch.float32)
    assert torch.equal(plain.failure(x), system.failure(x))


def test_a_varying_failure_function_without_a_graph_is_an_error():
    from robustreach.neural.networks import failure_with_gradient

    x = torch.rand(10, 2)
    with pytest.raises(ValueError, match="no autograd graph"):
        failure_with_gradient(lambda z: torch.as_tensor(z.detach().numpy()[:, 0]), x)
    l, g = failure_with_gradient(lambda z: torch.ones(z.shape[0]), x)
    assert torch.equal(g, torch.zeros_like(x))


def test_level_sampling_spends_no_adaptive_points_where_the_edge_ramp_binds(one_thread):
    """The zero level set on the ramp is the box's edge itself, known exactly; the level scorer ranks those
    candidates last (at 4-D the edges would otherwise draw a large share of the adaptive points)."""
    from robustreach.neural.fit import build_module
    from robustreach.neural.sampling import PointSet

    system = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)
    model = system_model(system)
    module = build_module(model, system, 0.5, ValueTrainingConfig(hidden=(8,), sampling="level", table_resolution=11))
    x = torch.tensor([[0.0, 0.0], [0.5, 1.99], [0.2, -1.97], [0.9, 0.1]])
    points = PointSet.evaluate(model, module.failure, x)
    score = module.score(points.batch(torch.arange(4), torch.full((4,), 0.25)))
    assert torch.isinf(score[1:3]).all() and (score[1:3] < 0).all() and torch.isfinite(score[[0, 3]]).all()


def test_fit_value_command_warns_about_extrapolated_edges(one_thread, tmp_path):
    from robustreach.commands.fit_value import fit_value_command
    from robustreach.config import LoggerConfig, SystemConfig, TrainerConfig
    from robustreach.uncertainty.config import BoundsConfig

    args = dict(system=SystemConfig(), model=BoundsConfig(kind="truth"), trainer=TrainerConfig(default_root_dir=str(tmp_path)),
                logger=LoggerConfig(kind="none"), horizon=0.7, reference=None, resume=None, certify=0, resolved_config={})
    small = dict(steps=2, hidden=(8,), batch_points=64, pool_size=500, table_resolution=11)
    with pytest.warns(UserWarning, match="edges=extrapolate"):
        fit_value_command(value=ValueTrainingConfig(edges="extrapolate", **small), out=str(tmp_path / "a.ckpt"), **args)
    import warnings
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="fit-value")
        fit_value_command(value=ValueTrainingConfig(**small), out=str(tmp_path / "b.ckpt"), **args)
    assert load_value(tmp_path / "b.ckpt").info["edges"] == "conservative"
