"""Product systems and their exact reference ``V = min_i V_i``: structure, grid agreement, checkpoints, filter."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from robustreach.checkpoints import CheckpointError, load_value
from robustreach.filter import SafetyFilter
from robustreach.grid import Grid, GridValue, SolverSettings, solve_brt
from robustreach.hamiltonian import hamiltonian_value
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.systems import ControlAffineSystem, DoubleIntegrator, InvertedPendulum, make_system, rebuild_system
from robustreach.systems.product import ProductSystem
from robustreach.value.product import ProductValue, product_model

# Global Lax-Friedrichs in both the 2-D and the 4-D solves: the 4-D test below measures the product against the
# 2-D solves' error of the same scheme (per-node dissipation sharpens the 2-D solves more than the 4-D kink
# where the copies' values cross, so the yardstick would be a different scheme's).
SETTINGS = SolverSettings(upwind="weno5", integrator="tvd_rk3", dissipation="global", compile=False)
DECLARED = {"name": "cart", "states": [{"name": "x", "lo": -1.0, "hi": 1.0}, {"name": "v", "lo": -2.0, "hi": 2.0}],
            "controls": {"names": ["a"], "lo": [-1.0], "hi": [1.0]}, "keep_in": [{"state": "x", "abs_le": 0.8}]}


def _copies() -> tuple[DoubleIntegrator, DoubleIntegrator]:
    return DoubleIntegrator(max_accel=1.0, bound=1.0), DoubleIntegrator(max_accel=0.5, bound=0.8)


def _models(a, b):
    return synthetic_robust_model(a, d1=0.2, d2=0.2, grow_dim=1), synthetic_robust_model(b, d1=0.1, d2=0.3, grow_dim=1)


def test_product_system_is_the_copies_side_by_side():
    a, b = InvertedPendulum(mass=0.6), DoubleIntegrator()
    prod = ProductSystem([a, b])
    assert (prod.state_dim, prod.control_dim) == (4, 2)
    x = prod.domain.sample(64, torch.Generator().manual_seed(0))
    u = prod.controls.sample(64, torch.Generator().manual_seed(1))
    xa, xb = x[:, :2], x[:, 2:]
    assert torch.equal(prod.dynamics(x, u), torch.cat([a.dynamics(xa, u[:, :1]), b.dynamics(xb, u[:, 1:])], -1))
    f2 = prod.f2(x)
    assert torch.count_nonzero(f2[:, :2, 1]) == 0 and torch.count_nonzero(f2[:, 2:, 0]) == 0  # no cross terms
    assert torch.equal(prod.failure(x), torch.minimum(a.failure(xa), b.failure(xb)))
    assert torch.equal(prod.step(x, u, 0.01), torch.cat([a.step(xa, u[:, :1], 0.01), b.step(xb, u[:, 1:], 0.01)], -1))


def test_product_failure_np_follows_autograd_including_ties():
    prod = ProductSystem.copies(InvertedPendulum(), 3)
    g = np.random.default_rng(0)
    x = g.uniform(np.array(prod.domain.lo) - 1, np.array(prod.domain.hi) + 1, size=(500, 6))
    x[:5] = 0.0  # all three copies tie at the upright state
    x[5, [0, 2]] = 0.4  # two of three tie
    l, grad = prod.failure_np(x)
    l_ref, g_ref = ControlAffineSystem.failure_np(prod, x)  # float64 autograd of the torch failure (amin)
    np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grad, g_ref, rtol=0, atol=1e-12)


def test_describe_rebuilds_registered_and_declared_factors():
    prod = ProductSystem([InvertedPendulum(max_torque=0.3), make_system(declaration=DECLARED), DoubleIntegrator()])
    desc = prod.describe()
    assert desc["name"] == "product" and len(desc["params"]["factors"]) == 3
    rebuilt = rebuild_system(desc)
    assert isinstance(rebuilt, ProductSystem) and rebuilt.describe() == desc
    assert rebuilt.factors[0].max_torque == 0.3 and rebuilt.factors[1].name == "cart"
    assert not rebuilt.known_dynamics  # a declared copy has unknown dynamics
    x = prod.domain.sample(32, torch.Generator().manual_seed(2))
    assert torch.equal(rebuilt.failure(x), prod.failure(x))


def test_product_model_is_block_diagonal_and_its_hamiltonian_separates():
    a, b = _copies()
    ma, mb = _models(a, b)
    pm = product_model([ma, mb])
    x = pm.domain.sample(200, torch.Generator().manual_seed(3))
    f, fa, fb = pm.fields(x), ma.fields(x[:, :2]), mb.fields(x[:, 2:])
    assert torch.equal(f.D1, torch.cat([fa.D1, fb.D1], -1))
    assert torch.equal(f.D2[:, :2, :1], fa.D2) and torch.equal(f.D2[:, 2:, 1:], fb.D2)
    assert torch.count_nonzero(f.D2[:, :2, 1:]) == 0 and torch.count_nonzero(f2 := f.f2[:, 2:, :1]) == 0, f2
    # H(p) = H_a(p_a) + H_b(p_b): why the copies' games are independent and min_i V_i is exact.
    p = torch.randn(200, 4, generator=torch.Generator().manual_seed(4))
    lo, hi = pm.controls.tensors()
    h = hamiltonian_value(p, f.f1, f.f2, f.D1, f.D2, lo, hi)
    ha = hamiltonian_value(p[:, :2], fa.f1, fa.f2, fa.D1, fa.D2, lo[:1], hi[:1])
    hb = hamiltonian_value(p[:, 2:], fb.f1, fb.f2, fb.D1, fb.D2, lo[1:], hi[1:])
    assert torch.allclose(h, ha + hb, atol=1e-5)


def test_product_fields_evaluate_each_copy_once_per_distinct_state_and_equal_the_rowwise_fields():
    a, b = _copies()
    ma, mb = _models(a, b)
    seen = []

    def counting(m):
        inner = m.fields_fn
        return dataclasses.replace(m, fields_fn=lambda z: (seen.append(z.shape[0]), inner(z))[1])

    pm = product_model([counting(ma), counting(mb)])
    g = torch.Generator().manual_seed(5)
    xa, xb = ma.domain.sample(7, g), mb.domain.sample(9, g)
    grid = torch.cat([xa.repeat_interleave(9, 0), xb.repeat(7, 1)], 1)  # a 7 x 9 product of the copies' states
    f = pm.fields(grid)
    assert seen == [7, 9]  # not 63 each
    rowwise = [pm.fields(grid[i:i + 1]) for i in range(grid.shape[0])]
    for key in ("f1", "f2", "D1", "D2"):
        assert torch.equal(getattr(f, key), torch.cat([getattr(r, key) for r in rowwise]))
    seen.clear()
    pm.fields(pm.domain.sample(50, g))  # distinct states: evaluated as they are
    assert seen == [50, 50]


def _grid_value(system, model, nodes: int, horizon: float) -> GridValue:
    grid = Grid.from_domain(system.domain, nodes)
    sol = solve_brt(model, system.failure, grid, SETTINGS, horizon, device="cpu", progress=False)
    return GridValue.from_solution(sol, grid, system.describe(), system.controls, system.domain)


def test_grid_solve_of_a_four_d_product_equals_the_min_of_the_two_d_solves(one_thread):
    """Near the zero level the 4-D solve and ``min_i V_i`` agree within the 2-D solves' own error."""
    a, b = _copies()
    ma, mb = _models(a, b)
    nodes, horizon = 15, 0.5
    coarse = [_grid_value(a, ma, nodes, horizon), _grid_value(b, mb, nodes, horizon)]
    fine = [_grid_value(a, ma, 4 * nodes - 3, horizon), _grid_value(b, mb, 4 * nodes - 3, horizon)]
    # The 2-D solves' discretisation error at this resolution: against a 4x finer solve, on the coarse nodes.
    x2 = [torch.as_tensor(c.grid.points().numpy()) for c in coarse]
    grid_error = max(float((c.value(x) - f.value(x)).abs().max()) for c, f, x in zip(coarse, fine, x2))

    prod = ProductSystem([a, b])
    grid4 = Grid.from_domain(prod.domain, nodes)
    sol = solve_brt(product_model([ma, mb]), prod.failure, grid4, SETTINGS, horizon, device="cpu", progress=False)
    pts = grid4.points()
    exact, v4 = ProductValue(coarse).value(pts).numpy(), sol.value.reshape(-1).numpy()
    near = np.abs(exact) < 0.3
    assert near.sum() > 1000
    assert np.abs(v4 - exact)[near].max() <= 1.5 * grid_error
    safe4, safe_min = v4 > 0, exact > 0
    assert (safe4 & safe_min).sum() / (safe4 | safe_min).sum() >= 0.97


def test_product_value_checkpoint_loads_in_the_filter(tmp_path):
    a, b = InvertedPendulum(max_torque=0.3), DoubleIntegrator(max_accel=0.5)
    ma, mb = synthetic_robust_model(a), synthetic_robust_model(b, d1=0.1, d2=0.1, grow_dim=1)
    va, vb = _grid_value(a, ma, 31, 0.5), _grid_value(b, mb, 31, 0.5)
    vb.level = 0.05  # a certified level of one copy: the product's set is {V_a > 0} and {V_b > 0.05}
    pv = ProductValue([va, vb], info={"note": "exact reference"})
    path = pv.save(tmp_path / "product.ckpt")
    loaded = load_value(path)
    assert isinstance(loaded, ProductValue) and loaded.info == {"note": "exact reference"}
    x = pv.domain.sample(300, torch.Generator().manual_seed(5))
    expect = torch.minimum(va.value(x[:, :2]), vb.value(x[:, 2:]) - 0.05)
    assert torch.allclose(loaded.value(x), expect, atol=1e-6)
    factors = loaded.factor_values(x)  # each copy's own value less its level, in state order
    assert torch.allclose(factors, torch.stack([va.value(x[:, :2]), vb.value(x[:, 2:]) - 0.05], -1), atol=1e-6)
    q = loaded.query_np(x.numpy())
    np.testing.assert_allclose(q.value, expect.numpy(), atol=1e-6)
    np.testing.assert_allclose(q.gradient, pv.gradient(x).numpy(), atol=1e-5)
    np.testing.assert_allclose(q.D2, pv.fields(x).D2.numpy(), atol=1e-6)

    filt = SafetyFilter.from_checkpoint(path, system=ProductSystem([a, b]))
    u, flag = filt.filter(x.numpy(), np.zeros((300, 2)))
    assert np.array_equal(flag, q.value <= 0)
    # Where it intervenes, the active copy plays its own game: u* of that copy's filter; the other copy's
    # gradient is zero, so its control is 0 (no gain).
    own = [SafetyFilter(va), SafetyFilter(vb)]
    active = loaded.active(x).numpy()
    for i, (cols, f) in enumerate(zip(([0], [1]), own)):
        rows = flag & (active == i)
        blk = x.numpy()[rows][:, 2 * i:2 * i + 2]
        np.testing.assert_allclose(u[rows][:, cols], f.safe_control(blk).reshape(-1, 1), atol=1e-9)
        np.testing.assert_allclose(u[rows][:, [1 - i]], 0.0)
    with pytest.raises(CheckpointError, match="product.ckpt"):
        SafetyFilter.from_checkpoint(path, system="inverted_pendulum")
