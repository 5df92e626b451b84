"""The neural solver on product systems: per-copy field tables in the checkpoint, and a tiny 4-D fit
scored against the exact reference ``min_i V_i``."""
from __future__ import annotations

import numpy as np
import torch

from robustreach.checkpoints import load_value
from robustreach.filter import SafetyFilter
from robustreach.grid import Grid, GridValue, SolverSettings, solve_brt
from robustreach.neural import ValueTrainingConfig, fit_value, safe_set_metrics
from robustreach.neural.fields import ProductFields, tabulated_for_training
from robustreach.neural.networks import NetworkConfig, ValueNetwork
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.neural.value import NeuralValue
from robustreach.systems import DoubleIntegrator, InvertedPendulum
from robustreach.systems.product import ProductSystem
from robustreach.value.product import ProductModel, ProductValue, product_model


def _product():
    copies = [InvertedPendulum(), DoubleIntegrator(max_accel=0.6, bound=0.8)]
    models = [synthetic_robust_model(copies[0]), synthetic_robust_model(copies[1], d1=0.1, d2=0.2, grow_dim=1)]
    return copies, models, ProductSystem(copies), product_model(models)


def test_product_checkpoint_stores_one_table_per_copy_and_loads_in_the_filter(tmp_path):
    copies, models, system, model = _product()
    torch.manual_seed(0)
    net = ValueNetwork(NetworkConfig("siren", (16, 16)), system.domain, 0.7)
    value = NeuralValue.from_model(net, model, system, table_resolution=41)
    assert isinstance(value.field_store, ProductFields)
    # What scales: a table a copy over the copy's own dims the fields depend on (the double integrator's on
    # its velocity only), not one 4-D table.
    assert [p.table.dims for p in value.field_store.parts] == [[0, 1], [1]]
    assert value.field_store.nodes == 41 * 41 + 41
    path = value.save(tmp_path / "product_neural.ckpt")
    loaded = load_value(path)
    assert isinstance(loaded.field_store, ProductFields) and loaded.failure_spec["kind"] == "system"
    x = system.domain.sample(400, torch.Generator().manual_seed(1))
    f, exact = loaded.fields(x), model.fields(x)
    assert torch.count_nonzero(f.f2[:, :2, 1]) == 0 and torch.count_nonzero(f.D2[:, 2:, 0]) == 0  # block-diagonal
    assert (f.D1 - exact.D1).abs().max() < 2e-2 and (f.D2 - exact.D2).abs().max() < 2e-2
    assert torch.equal(loaded.value(x), value.value(x))
    assert (loaded.value(x) <= system.failure(x) + 1e-6).all()  # V = min(V_net, l) with l = min_i l_i
    numpy_path, torch_path = loaded.query_np_numpy(x.numpy()), loaded.query_np_torch(x.numpy())
    for a, b in zip(numpy_path, torch_path):
        np.testing.assert_allclose(a, b, atol=2e-4)
    filt = SafetyFilter.from_checkpoint(path, system=system)
    u, flag = filt.filter(x.numpy(), np.zeros((400, 2)))
    assert u.shape == (400, 2) and flag.any()


def test_tiny_four_d_product_fit_is_scored_against_the_exact_reference(tmp_path, one_thread):
    copies, models, system, model = _product()
    settings = SolverSettings(upwind="weno5", integrator="tvd_rk3", compile=False)
    parts = []
    for sys_i, m in zip(copies, models):
        grid = Grid.from_domain(sys_i.domain, 61)
        sol = solve_brt(m, sys_i.failure, grid, settings, 0.7, device="cpu", progress=False)
        parts.append(GridValue.from_solution(sol, grid, sys_i.describe(), sys_i.controls, sys_i.domain))
    exact = ProductValue(parts)
    gen = torch.Generator().manual_seed(2)
    uniform = system.domain.sample(20_000, gen)
    band = exact.sample_band(5_000, 0.1, gen)
    assert (exact.value(band).abs() < 0.1).all()
    config = ValueTrainingConfig(steps=600, batch_points=1024, pool_size=20_000, hidden=(48, 48, 48),
                                 validation_interval=300, table_resolution=41)
    torch.manual_seed(config.seed)
    untrained = NeuralValue.from_model(ValueNetwork(config.network_config(), system.domain, 0.7), model, system,
                                       table_resolution=11)
    value = fit_value(model, system, 0.7, config, reference=exact, trainer_kwargs={"default_root_dir": str(tmp_path)})
    history = value.info["history"]
    assert [h["step"] for h in history] == [300, 600] and 0 <= history[-1]["iou"] <= 1  # scored against min_i V_i
    truth = exact.value(uniform).numpy()
    start = safe_set_metrics(untrained.value(uniform).numpy(), truth)
    end = safe_set_metrics(value.value(uniform).numpy(), truth)
    # A tiny budget (scripts/bench_highdim.py measures real ones): the fit moves the set towards the exact one.
    assert end["iou"] >= start["iou"] + 0.2 and end["iou"] >= 0.4, (start, end)


def test_training_on_the_stored_tables_keeps_one_table_per_copy(tmp_path, one_thread):
    copies, models, system, model = _product()
    tabulated = tabulated_for_training(model, 41)
    assert isinstance(tabulated, ProductModel) and len(tabulated.factors) == 2
    x = system.domain.sample(500, torch.Generator().manual_seed(2))
    a, b = tabulated.fields(x), model.fields(x)
    for key in ("f1", "f2", "D1", "D2"):  # interpolation error only
        assert (getattr(a, key) - getattr(b, key)).abs().max() < 0.1
    config = ValueTrainingConfig(steps=20, batch_points=256, pool_size=2_000, hidden=(16, 16), table_resolution=41,
                                 fields_from_table=True)
    value = fit_value(model, system, 0.7, config, trainer_kwargs={"default_root_dir": str(tmp_path)})
    assert isinstance(value.field_store, ProductFields) and value.field_store.nodes == 41 * 41 + 41
    xs = system.domain.sample(300, torch.Generator().manual_seed(3))
    torch.testing.assert_close(value.fields(xs).D2, tabulated.fields(xs).D2, rtol=0, atol=1e-5)


def test_the_copies_zero_level_sets_do_not_depend_on_the_edge_rule(one_thread):
    """Both the network and the exact reference's copies (grid solves) fold the distance to the
    non-periodic edges into ``l`` by default (tests/test_neural_edges.py). On the benchmark's kind of copies
    no safe trajectory reaches a velocity edge within the horizon, so both edge rules give the same zero
    level set off the edge nodes themselves (the documented one-layer price of conservative edges): the
    edge rule is not why the 4-D and 6-D fits failed."""
    copies, models, system, model = _product()
    for sys_i, m in zip(copies, models):
        grid = Grid.from_domain(sys_i.domain, 61)
        v = {}
        for edges in ("conservative", "extrapolate"):
            settings = SolverSettings(upwind="weno5", integrator="tvd_rk3", compile=False, edges=edges)
            v[edges] = solve_brt(m, sys_i.failure, grid, settings, 0.7, device="cpu", progress=False).value
        inner = torch.ones(grid.shape, dtype=torch.bool)  # off the edge node layers of non-periodic axes
        for axis, periodic in enumerate(grid.periodic):
            if not periodic:
                inner.index_fill_(axis, torch.tensor([0, grid.shape[axis] - 1]), False)
        same = (v["conservative"] > 0) == (v["extrapolate"] > 0)
        assert same[inner].all(), sys_i.name
        assert (v["extrapolate"][inner] > 0).any() and (v["extrapolate"][inner] <= 0).any()
