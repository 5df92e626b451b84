"""One value head per failure part (``heads="parts"``): ``V = min_k (l_k + (tau / T) scale NN_k)``.

Properties: the parts' minimum is the failure function (systems, products, folded edges; torch and the
closed-form numpy twins), the boundary condition stays exact, the hand-propagated derivatives and the
numpy mirror equal float64 autograd of the torch value, a checkpoint round trip keeps the heads, and a
tiny fit of a 4-D product with heads is scored against the exact ``min_i V_i``.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from robustreach.checkpoints import load_value
from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.neural.fit import solved_failure
from robustreach.neural.networks import NetworkConfig, ValueNetwork, parts_with_gradient
from robustreach.neural.numpy_forward import NumpyValueNetwork
from robustreach.neural.value import NeuralValue
from robustreach.systems import DoubleIntegrator, InvertedPendulum, make_system
from robustreach.systems.edges import EdgeFoldedFailure, parts_function
from robustreach.systems.product import ProductSystem
from robustreach.uncertainty.model import system_model


def _product() -> ProductSystem:
    return ProductSystem([InvertedPendulum(), DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)])


def _states(system, count: int, seed: int) -> torch.Tensor:
    return system.domain.sample(count, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", ["inverted_pendulum", "payload_turtlebot", "product"])
def test_the_parts_minimum_is_the_failure_function_in_torch_and_numpy(name):
    system = _product() if name == "product" else make_system(name)
    x = _states(system, 2000, 0).double()
    parts = system.failure_parts(x)
    assert torch.allclose(parts.amin(-1), system.failure(x), atol=1e-12)
    values, grads = system.failure_parts_np(x.numpy())
    np.testing.assert_allclose(values, parts.numpy(), atol=1e-12)
    _, ref = parts_with_gradient(system.failure_parts, x)
    np.testing.assert_allclose(grads, ref.numpy(), atol=1e-12)


def test_folded_edges_add_one_part_per_bounded_axis_and_keep_the_minimum():
    system = _product()
    folded = solved_failure(system, system_model(system), ValueTrainingConfig(heads="parts"))
    assert isinstance(folded, EdgeFoldedFailure) and parts_function(folded) == folded.parts
    x = _states(system, 3000, 1).double()
    parts = folded.parts(x)
    bounded = sum(not p for p in system.domain.periodic)
    assert parts.shape == (3000, 2 + bounded)
    assert torch.allclose(parts.amin(-1), folded(x), atol=1e-12)
    values, grads = folded.parts_np(x.numpy())
    _, ref = parts_with_gradient(folded.parts, x)
    np.testing.assert_allclose(values, parts.numpy(), atol=1e-12)
    np.testing.assert_allclose(grads, ref.numpy(), atol=1e-12)
    smooth = EdgeFoldedFailure(system.failure, system.domain, 1.0, system.failure_np, smooth=0.1)
    assert smooth.parts(x).shape == (3000, 1) and smooth.parts_np(x.numpy()) is None  # a soft minimum does not split


def _heads_value(seed: int = 0, trunks: str = "shared") -> tuple[NeuralValue, ProductSystem]:
    system = _product()
    folded = solved_failure(system, system_model(system), ValueTrainingConfig(heads="parts"))
    k = folded.parts(_states(system, 2, 0)).shape[-1]
    torch.manual_seed(seed)
    net = ValueNetwork(NetworkConfig("siren", (32, 32), heads=k, trunks=trunks), system.domain, horizon=0.7, scale=2.0)
    with torch.no_grad():  # larger, varied heads: several heads are the smallest somewhere
        out = net.layers.out_weight if trunks == "per_head" else net.layers.linears[-1].weight
        out.mul_(20.0)
    value = NeuralValue.from_model(net, system_model(system), system, table_resolution=9,
                                   edges=folded.describe())
    return value, system


@pytest.mark.parametrize("trunks", ["shared", "per_head"])
def test_heads_boundary_condition_and_derivatives_equal_autograd(trunks):
    value, system = _heads_value(trunks=trunks)
    net = copy.deepcopy(value.net).double()
    x = _states(system, 500, 2).double()
    parts, grad_parts = parts_with_gradient(value._parts, x)
    tau = torch.rand(500, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 0.7
    assert torch.allclose(net.value(x, torch.zeros_like(tau), parts, clamp=False), parts.amin(-1), atol=1e-12)
    v, gx, gt = net.value_and_derivatives(x, tau, parts, grad_parts)
    xg, tg = x.clone().requires_grad_(True), tau.clone().requires_grad_(True)
    v_ref = net.value(xg, tg, value._parts(xg), clamp=False)
    gx_ref, gt_ref = torch.autograd.grad(v_ref.sum(), (xg, tg))
    chosen = (net.value(x, tau, parts, clamp=False)[:, None] == parts + (tau / 0.7 * 2.0)[:, None]
              * net.correction(x, tau)).sum(-1)
    assert torch.allclose(v, v_ref, atol=1e-10)
    assert torch.allclose(gx, gx_ref, atol=1e-8) and torch.allclose(gt, gt_ref, atol=1e-8)
    assert (chosen == 1).all()  # no ties among the heads at these states: one derivative
    heads_used = (parts + (tau / 0.7 * 2.0)[:, None] * net.correction(x, tau)).argmin(-1).unique()
    assert heads_used.numel() >= 2  # the test exercises more than one head


def test_head_values_are_each_part_plus_its_correction_and_their_minimum_is_the_raw_value():
    value, system = _heads_value()
    x = _states(system, 400, 4)
    parts = value.failure_values(x)
    tau = torch.rand(400, generator=torch.Generator().manual_seed(5)) * 0.7
    heads = value.net.head_values(x, tau, parts)
    assert heads.shape == parts.shape
    assert torch.allclose(heads, parts + (tau / 0.7 * 2.0)[:, None] * value.net.correction(x, tau), atol=1e-6)
    assert torch.equal(heads.amin(-1), value.net.value(x, tau, parts, clamp=False))
    assert torch.allclose(value.net.head_values(x, torch.zeros_like(tau), parts), parts)  # l at tau = 0
    clamped = value.net.head_values(x, tau, parts, clamp=True)
    assert torch.equal(clamped, torch.minimum(heads, parts))
    assert torch.equal(clamped.amin(-1), value.net.value(x, tau, parts))


@pytest.mark.parametrize("trunks", ["shared", "per_head"])
def test_heads_numpy_mirror_and_both_query_paths_agree_with_the_torch_value(trunks):
    value, system = _heads_value(1, trunks)
    x = _states(system, 300, 4)
    mirror = NumpyValueNetwork.from_network(value.net)
    assert mirror is not None and mirror.heads == value.net.heads
    q_np, q_torch = value.query_np_numpy(x.double().numpy()), value.query_np_torch(x.double().numpy())
    v_t, g_t = value.value_and_gradient(x)
    np.testing.assert_allclose(q_np.value, v_t.double().numpy(), atol=2e-5)
    np.testing.assert_allclose(q_torch.value, v_t.double().numpy(), atol=2e-5)
    np.testing.assert_allclose(q_np.gradient, g_t.double().numpy(), atol=5e-3)
    np.testing.assert_allclose(q_torch.gradient, g_t.double().numpy(), atol=5e-3)


@pytest.mark.parametrize("trunks", ["shared", "per_head"])
def test_heads_checkpoint_round_trip(tmp_path, trunks):
    value, system = _heads_value(2, trunks)
    path = value.save(tmp_path / "heads.ckpt")
    loaded = load_value(path)
    assert loaded.net.heads == value.net.heads > 1 and loaded.net.config.trunks == trunks
    x = _states(system, 400, 5)
    assert torch.equal(loaded.value(x), value.value(x))


def test_per_head_trunks_share_no_weights_so_one_heads_trunk_moves_only_that_head():
    value, system = _heads_value(3, "per_head")
    net = value.net
    x = _states(system, 300, 6)
    tau = torch.full((300,), 0.5)
    before = net.correction(x, tau)
    with torch.no_grad():
        net.layers.weights[0][1].add_(0.3 * torch.randn_like(net.layers.weights[0][1]))  # trunk 1's hidden layer
        net.layers.first.weight[32:64].mul_(1.5)                                        # and its first layer
    after = net.correction(x, tau)
    others = [k for k in range(net.heads) if k != 1]
    assert torch.equal(after[:, others], before[:, others])
    assert not torch.allclose(after[:, 1], before[:, 1])
    shared, _ = _heads_value(3, "shared")
    assert sum(p.numel() for p in net.parameters()) > sum(p.numel() for p in shared.net.parameters())


def test_tiny_heads_fit_of_a_four_d_product_is_scored_against_the_exact_reference(one_thread):
    from robustreach.grid import Grid, GridValue, SolverSettings, solve_brt
    from robustreach.neural.validation import safe_set_metrics
    from robustreach.value.product import ProductValue

    system = _product()
    refs = []
    for copy_system in system.factors:
        grid = Grid.from_domain(copy_system.domain, 51)
        sol = solve_brt(system_model(copy_system), copy_system.failure, grid, SolverSettings(compile=False), 0.5,
                        device="cpu", progress=False)
        refs.append(GridValue.from_solution(sol, grid, copy_system.describe(), copy_system.controls,
                                            copy_system.domain, {}))
    reference = ProductValue(refs)
    cfg = ValueTrainingConfig(steps=300, batch_points=1024, pool_size=20_000, hidden=(64, 64), lr=1e-3,
                              heads="parts", table_resolution=9)
    value = fit_value(system_model(system), system, 0.5, cfg, system=system.describe())
    assert value.net.heads == 2 + sum(not p for p in system.domain.periodic)
    x = _states(system, 20_000, 6)
    m = safe_set_metrics(value.value(x).double().numpy(), reference.value(x).double().numpy())
    assert m["iou"] > 0.45, m  # 300 steps (0.60 measured): a coarse but real set, scored against min_i V_i


@pytest.mark.parametrize("settings", [{"edges": "extrapolate"}, {"edge_smooth": 0.1}])
def test_heads_of_a_one_part_failure_train_one_plain_head(settings, one_thread):
    """The pendulum's l has one primitive: without edges (or with a soft minimum) heads="parts" is one part,
    so the network is the plain single-head one and the residual stays one value a point."""
    from robustreach.neural.data import CollocationData
    from robustreach.neural.fit import build_module
    from robustreach.neural.residual import hji_residual

    system = InvertedPendulum()
    model = system_model(system)
    cfg = ValueTrainingConfig(heads="parts", pool_size=512, batch_points=64, hidden=(16,), **settings)
    module = build_module(model, system, 0.7, cfg)
    data = CollocationData(model, module.failure, cfg)
    data.setup("fit")
    batch = data.draw()
    assert module.net.heads == 1 and batch.l.shape == (64,)
    lo, hi = model.controls.tensors()
    r, v = hji_residual(module.net, batch.with_times(batch.tau * 0.7), lo, hi)
    assert r.shape == (64,) and v.shape == (64,)
    net = module.net  # a (B, 1) part is l itself
    x, tau = batch.x, batch.tau * 0.7
    a = net.value_and_derivatives(x, tau, batch.l, batch.grad_l)
    b = net.value_and_derivatives(x, tau, batch.l[:, None], batch.grad_l[:, None])
    assert all(torch.equal(p, q) for p, q in zip(a, b))


def test_a_value_fitted_on_an_already_folded_failure_stores_its_base_and_loads(tmp_path):
    system = _product()
    folded = solved_failure(system, system_model(system), ValueTrainingConfig(heads="parts"))
    k = folded.parts(_states(system, 2, 0)).shape[-1]
    net = ValueNetwork(NetworkConfig("siren", (16,), heads=k), system.domain, horizon=0.7)
    value = NeuralValue.from_model(net, system_model(system), folded, table_resolution=9)
    assert value.failure_spec["edges"] == folded.describe()  # the edges once, around the stored base
    loaded = load_value(value.save(tmp_path / "folded.ckpt"))
    x = _states(system, 300, 7)
    assert torch.allclose(loaded.failure(x), folded(x), atol=1e-3)
    assert torch.allclose(loaded.value(x), value.value(x))


def test_trunks_setting_is_checked_and_reaches_the_network():
    with pytest.raises(ValueError, match="trunks"):
        ValueTrainingConfig(trunks="separate")
    with pytest.raises(ValueError, match="bf16_hidden"):
        ValueTrainingConfig(heads="parts", trunks="per_head", bf16_hidden=True)
    with pytest.raises(ValueError, match="trunks"):
        NetworkConfig(trunks="separate")
    assert ValueTrainingConfig(heads="parts", trunks="per_head").network_config(3).trunks == "per_head"
    one = ValueNetwork(NetworkConfig(heads=1, trunks="per_head"), _product().domain, horizon=0.7)
    assert hasattr(one.layers, "linears")  # one head: the plain stack
