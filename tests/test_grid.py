"""Grid solver and grid value function: problems with known answers and checkpoint round trips."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robustreach.grid import Grid, SolverSettings, solve_brt
from robustreach.grid import solver as solver_module
from robustreach.grid.derivatives import SCHEMES, upwind_first
from robustreach.grid.time_integration import tvd_rk1, tvd_rk2, tvd_rk3
from robustreach.grid.value import GridValue
from robustreach.systems import ControlBox, DoubleIntegrator, InvertedPendulum, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel, system_model
from robustreach.checkpoints import load_value

from edge_problems import drift_problem

QUIET = dict(progress=False, device="cpu")


# ---- helpers ---------------------------------------------------------------------------------------
def advection_model(speed: float = 1.0, spread: float = 0.5, lo: float = 0.0) -> UncertainModel:
    """``x1' = speed + d``, ``|d| <= spread``, x1 periodic on ``[lo, lo + 2 pi)``; ``x2`` does not move.

    With ``l = cos(x1)`` the exact value is ``V(x, tau) = min of cos over [x1, x1 + (speed + spread) tau]``
    (the disturbance can hold any speed in ``[speed - spread, speed + spread]``, all positive).
    """
    domain = StateDomain((lo, -1.0), (lo + 2 * math.pi, 1.0), (True, False))

    def fields(x: torch.Tensor) -> ModelFields:
        f1 = torch.zeros_like(x)
        f1[:, 0] = speed
        D1 = torch.zeros_like(x)
        D1[:, 0] = spread
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        return ModelFields(f1, f2, D1, torch.zeros_like(f2))

    return UncertainModel(fields, ControlBox((-1.0,), (1.0,)), domain, "advection")


def exact_advection(x1: np.ndarray, reach: float) -> np.ndarray:
    """``min cos`` over ``[x1, x1 + reach]``: -1 if the interval holds an odd multiple of pi."""
    end = x1 + reach
    holds_trough = np.floor((end - math.pi) / (2 * math.pi)) >= np.ceil((x1 - math.pi) / (2 * math.pi))
    return np.where(holds_trough, -1.0, np.minimum(np.cos(x1), np.cos(end)))


def cos_failure(x: torch.Tensor) -> torch.Tensor:
    return torch.cos(x[:, 0])


def near_boundary(truth: np.ndarray, cells: int) -> np.ndarray:
    """Cells within ``cells`` nodes (each axis) of a cell of the other class."""
    t = torch.as_tensor(truth, dtype=torch.float32)[None, None]
    k = 2 * cells + 1
    any_true = torch.nn.functional.max_pool2d(t, k, 1, cells)[0, 0] > 0
    any_false = torch.nn.functional.max_pool2d(1 - t, k, 1, cells)[0, 0] > 0
    return (any_true & any_false).numpy()


def pendulum_value(shape=(41, 41), horizon=0.5, save_times=None) -> tuple[GridValue, object]:
    p = InvertedPendulum()
    grid = Grid.from_domain(p.domain, shape)
    sol = solve_brt(system_model(p), p.failure, grid, SolverSettings(), horizon, save_times=save_times, **QUIET)
    gv = GridValue.from_solution(sol, grid, p.describe(), p.controls, p.domain, {"horizon": horizon})
    return gv, sol


# ---- grid and derivatives --------------------------------------------------------------------------
def test_periodic_axis_excludes_its_upper_end_and_bounded_axis_includes_both():
    grid = Grid.from_domain(InvertedPendulum().domain, (8, 5))
    theta, speed = grid.axes_np()
    assert theta[0] == pytest.approx(-math.pi) and theta[-1] == pytest.approx(math.pi - 2 * math.pi / 8)
    assert speed[0] == -10 and speed[-1] == 10 and grid.spacing[1] == pytest.approx(5.0)
    assert grid.points().shape == (40, 2)


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_upwind_derivatives_are_exact_on_quadratics_and_wrap_periodically(scheme):
    x = torch.linspace(-1, 1, 41, dtype=torch.float64)
    h = float(x[1] - x[0])
    v = (x**2)[:, None].expand(41, 6).contiguous()
    left, right = upwind_first(v, 0, h, periodic=False, scheme=scheme)
    exact = 2 * x[:, None].expand(41, 6)
    inner = slice(3, -3)  # ghost nodes are linear extrapolations, exact only for linear data
    tol = 2 * h if scheme == "first_order" else 1e-4  # WENO's eps perturbs its weights slightly
    assert torch.allclose(left[inner], exact[inner], atol=tol) and torch.allclose(right[inner], exact[inner], atol=tol)
    # Periodic: derivative of sin on a full period, along axis 1, approximates cos everywhere incl. the seam.
    theta = torch.arange(64, dtype=torch.float64) * (2 * math.pi / 64)
    s = torch.sin(theta)[None].expand(3, 64)
    left, right = upwind_first(s, 1, 2 * math.pi / 64, periodic=True, scheme=scheme)
    err = max((left - torch.cos(theta)).abs().max(), (right - torch.cos(theta)).abs().max())
    assert err < (0.06 if scheme == "first_order" else 5e-3)


def test_tvd_runge_kutta_orders_on_exponential_decay():
    rate = lambda v: -v  # noqa: E731
    v0 = torch.ones(3, dtype=torch.float64)
    for order, integrator in enumerate((tvd_rk1, tvd_rk2, tvd_rk3), start=1):
        errors = []
        for h in (0.1, 0.05):
            v = v0
            for _ in range(round(1.0 / h)):
                v = integrator(rate, v, torch.tensor(h, dtype=torch.float64))
            errors.append(float((v - math.exp(-1.0)).abs().max()))
        assert errors[0] / errors[1] == pytest.approx(2**order, rel=0.15)


# ---- solver on problems with known answers -----------------------------------------------------------
def test_double_integrator_safe_set_matches_analytic_and_refines():
    di = DoubleIntegrator()
    errors = []
    for n in (41, 81):
        grid = Grid.from_domain(di.domain, (n, n))
        sol = solve_brt(system_model(di), di.failure, grid, SolverSettings(), None, **QUIET)
        assert sol.converged and sol.stop_time < SolverSettings().max_horizon
        truth = di.analytic_safe(grid.points(dtype=torch.float64)).reshape(n, n).numpy()
        wrong = (sol.value.numpy() > 0) != truth
        assert not (wrong & ~near_boundary(truth, 2)).any(), "misclassified cells away from the boundary"
        errors.append(wrong.mean())
    assert errors[1] < 0.7 * errors[0]
    # The neighbourhood and grid-max coefficients (alpha varies with x2 here) give a safe set as good.
    grid = Grid.from_domain(di.domain, (41, 41))
    truth = di.analytic_safe(grid.points(dtype=torch.float64)).reshape(41, 41).numpy()
    for kind in ("local", "global"):
        other = solve_brt(system_model(di), di.failure, grid, SolverSettings(dissipation=kind), None, **QUIET)
        wrong = (other.value.numpy() > 0) != truth
        assert not (wrong & ~near_boundary(truth, 2)).any() and wrong.mean() <= errors[0] * 1.2


def test_periodic_advection_with_uncertainty_matches_exact_value_across_the_seam():
    tau = 2.0  # the reach 3 tau = 6 rad wraps around the seam for most states
    for lo in (0.0, -math.pi):  # two different seam positions give the same answer
        model = advection_model(lo=lo)
        grid = Grid.from_domain(model.domain, (96, 5))
        sol = solve_brt(model, cos_failure, grid, SolverSettings(), tau, **QUIET)
        x1 = grid.axes_np()[0]
        err = np.abs(sol.value.numpy()[:, 2] - exact_advection(x1, 1.5 * tau))
        assert err.max() < 0.03 and err.mean() < 0.005
        seam_jump = abs(float(sol.value[0, 2] - sol.value[-1, 2]))
        assert seam_jump < 2 * abs(float(sol.value[1, 2] - sol.value[0, 2])) + 1e-3


@pytest.mark.parametrize("accuracy", ["low", "medium", "high", "very_high"])
@pytest.mark.parametrize("dissipation", ["node", "local", "global"])
def test_every_preset_and_dissipation_approximates_the_exact_value(accuracy, dissipation):
    model = advection_model()
    grid = Grid.from_domain(model.domain, (64, 5))
    sol = solve_brt(model, cos_failure, grid, SolverSettings.preset(accuracy, dissipation=dissipation), 0.5, **QUIET)
    err = np.abs(sol.value.numpy()[:, 2] - exact_advection(grid.axes_np()[0], 0.75))
    assert err.mean() < (0.005 if accuracy == "low" else 0.002 if accuracy == "medium" else 0.001)


def test_eno3_and_first_order_rk3_combinations_run():
    model = advection_model()
    grid = Grid.from_domain(model.domain, (64, 5))
    for upwind, integrator in (("eno3", "tvd_rk3"), ("weno5", "tvd_rk1"), ("first_order", "tvd_rk3")):
        sol = solve_brt(model, cos_failure, grid, SolverSettings(upwind=upwind, integrator=integrator), 0.5, **QUIET)
        err = np.abs(sol.value.numpy()[:, 2] - exact_advection(grid.axes_np()[0], 0.75))
        assert err.mean() < 0.02


def test_tube_never_grows_with_horizon():
    _, sol = pendulum_value(horizon=1.0, save_times=6)
    v = sol.values.numpy()
    assert np.allclose(sol.times.numpy(), np.linspace(0, 1.0, 6)) and np.allclose(v[-1], sol.value.numpy())
    safe = v > 0
    assert (safe[1:] <= safe[:-1]).all() and safe[-1].sum() < safe[1].sum()
    # The tube form only lowers V: exactly, at every node (the VI form let kinks rise by O(h)).
    assert (np.diff(v, axis=0) <= 0).all() and sol.max_increase <= 0
    assert (v <= sol.failure.numpy()).all()


def cartpole_model(umax: float = 4.0) -> UncertainModel:
    """Cart-pole-like truth dynamics ``[x, theta, xdot, thetadot]``: ``xddot = u``,
    ``thetaddot = (g sin theta - u cos theta) / L``. The velocity ranges are artificial edges that
    trajectories leave (gravity and the cart's push carry the speeds out of the box)."""
    domain = StateDomain((-1.0, -0.35, -1.5, -2.5), (1.0, 0.35, 1.5, 2.5), (False,) * 4)

    def fields(x: torch.Tensor) -> ModelFields:
        th = x[:, 1]
        f1 = torch.stack([x[:, 2], x[:, 3], torch.zeros_like(th), (9.8 / 0.6) * torch.sin(th)], -1)
        f2 = torch.zeros(x.shape[0], 4, 1, dtype=x.dtype)
        f2[:, 2, 0], f2[:, 3, 0] = 1.0, -torch.cos(th) / 0.6
        return ModelFields(f1, f2, torch.zeros_like(f1), torch.zeros_like(f2))

    return UncertainModel(fields, ControlBox((-umax,), (umax,)), domain, "cartpole")


def cartpole_failure(x: torch.Tensor) -> torch.Tensor:
    return torch.minimum(0.9 - x[:, 0].abs(), 4.5 * (0.2 - x[:, 1].abs()))


def test_safe_set_never_grows_with_the_horizon_in_4d_where_velocity_edges_matter():
    model = cartpole_model()
    grid = Grid.from_domain(model.domain, (13,) * 4)
    sol = solve_brt(model, cartpole_failure, grid, SolverSettings(), 1.5, save_times=7, **QUIET)
    safe = sol.values > 0
    assert safe[-1].sum() > 0 and not (safe[1:] & ~safe[:-1]).any()
    assert (sol.values[1:] <= sol.values[:-1]).all() and sol.max_increase <= 0
    # The check has teeth: the form used before (VI step, extrapolated edges) fails it on this problem,
    # as the code before the tube form did (nodes newly safe between snapshots, V rising by 0.3).
    old = solve_brt(model, cartpole_failure, grid, SolverSettings(formulation="vi", edges="extrapolate"), 1.5,
                    save_times=7, **QUIET)
    old_safe = old.values > 0
    assert (old_safe[1:] & ~old_safe[:-1]).sum() > 100 and old.max_increase > 0
    assert old.caveats and not sol.caveats


def test_a_state_that_leaves_through_an_artificial_edge_is_unsafe():
    """``x1' = 1 + u``, ``|u| <= 0.5``, on ``[0, 2] x [-1, 1]`` with nothing to fail inside (``l = 1``):
    within 0.5 s a state leaves through the right edge whatever the control iff ``x1 > 1.75``."""
    model, never_fails = drift_problem()
    grid = Grid.from_domain(model.domain, (81, 9))
    sol = solve_brt(model, never_fails, grid, SolverSettings(), 0.5, **QUIET)
    x1 = grid.axes_np()[0]
    safe = sol.value.numpy() > 0
    inner = slice(1, -1)  # nodes on an edge are the one layer the conservative edge costs, even where flow enters
    assert safe[(x1 > 0) & (x1 < 1.75 - 0.06), inner].all() and not safe[x1 > 1.75 + 0.06].any()
    assert not safe[:, 0].any() and not safe[:, -1].any() and not safe[0].any() and sol.edges == "conservative"
    # hj_reachability's ghosts (away from zero) are flat where V = 0 on the edge: the exit does not propagate.
    away = solve_brt(model, never_fails, grid, SolverSettings(boundary="away"), 0.5, **QUIET).value.numpy() > 0
    assert away[x1 > 1.75 + 0.06, inner].sum() > 10
    # Extrapolated edges never see the exit: every node stays "safe", and the solution says so.
    loose = solve_brt(model, never_fails, grid, SolverSettings(edges="extrapolate"), 0.5, **QUIET)
    assert (loose.value.numpy() > 0).all() and loose.edges == "extrapolate" and "edges" in loose.caveats[0]


def test_fixed_horizon_reports_how_much_the_set_changed_over_its_last_fifth():
    _, sol = pendulum_value(horizon=1.0, save_times=[0.0, 0.8, 1.0])
    assert sol.late_from == pytest.approx(0.8)
    before, after = (sol.values[1] > 0), (sol.values[2] > 0)
    assert sol.late_change == pytest.approx(float((before & ~after).sum()) / float(before.sum()))
    assert 0 < sol.late_change < 0.5
    assert solve_brt(system_model(DoubleIntegrator()), DoubleIntegrator().failure, Grid.from_domain(
        DoubleIntegrator().domain, (21, 21)), SolverSettings(), None, **QUIET).late_change is None


def test_lax_friedrichs_sign_keeps_the_value_bounded_and_the_wrong_sign_blows_up(monkeypatch):
    p = InvertedPendulum()
    grid = Grid.from_domain(p.domain, (41, 41))
    l_max = float(p.failure(grid.points()).abs().max())
    sol = solve_brt(system_model(p), p.failure, grid, SolverSettings(), 1.0, **QUIET)
    assert float(sol.value.abs().max()) <= l_max * (1 + 1e-3)

    def anti_dissipative(h, p_minus, p_plus, alpha):
        return h - 0.5 * (alpha * (p_plus - p_minus)).sum(0)

    monkeypatch.setattr(solver_module, "lax_friedrichs", anti_dissipative)  # the torch step's flux
    bad = solve_brt(system_model(p), p.failure, grid, SolverSettings(upwind="first_order", integrator="tvd_rk1",
                                                                     formulation="vi", compile=False), 1.0, **QUIET)
    assert not torch.isfinite(bad.value).all() or float(bad.value.abs().max()) > 10 * l_max


def test_convergence_run_reports_when_it_stopped_and_honours_the_cap():
    di = DoubleIntegrator()
    grid = Grid.from_domain(di.domain, (31, 31))
    capped = solve_brt(system_model(di), di.failure, grid, SolverSettings(max_horizon=0.3), None, **QUIET)
    assert capped.converged is False and capped.stop_time == pytest.approx(0.3)
    done = solve_brt(system_model(di), di.failure, grid, SolverSettings(tolerance=1e-2), None, **QUIET)
    assert done.converged and done.final_change < 1e-2 and 0 < done.stop_time < 100
    fixed = solve_brt(system_model(di), di.failure, grid, SolverSettings(), 0.3, **QUIET)
    assert fixed.converged is None and fixed.stop_time == pytest.approx(0.3)
    assert torch.allclose(fixed.value, capped.value, atol=1e-5)


# ---- GridValue ---------------------------------------------------------------------------------------
def linear_value(periodic=(False, False)) -> tuple[GridValue, np.ndarray, float]:
    domain = StateDomain((-1.0, 0.0), (2.0, 3.0), periodic)
    grid = Grid.from_domain(domain, (7, 9))
    pts = grid.points(dtype=torch.float64).numpy()
    a, b = np.array([0.7, -1.3]), 0.25
    value = (pts @ a + b).reshape(grid.shape)
    f1 = np.stack([pts[:, 1], 2 * pts[:, 0] - pts[:, 1]], -1)
    fields = {"f1": f1, "f2": np.ones((grid.num_points, 2, 1)), "D1": 0.1 * np.abs(f1),
              "D2": np.full((grid.num_points, 2, 1), 0.2)}
    gv = GridValue(value, grid, fields, {"name": "linear"}, ControlBox((-1.0,), (1.0,)), domain, {"k": 1})
    return gv, a, b


def test_interpolation_is_exact_on_nodes_and_on_linear_functions():
    gv, a, b = linear_value()
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1, 2, 50), rng.uniform(0, 3, 50)])
    x[:3] = [[-1, 0], [2, 3], [2, 0]]  # corners, the upper bounds included
    assert np.allclose(gv.value_np(x), x @ a + b, atol=1e-12)
    assert np.allclose(gv.gradient_np(x), np.broadcast_to(a, x.shape), atol=1e-12)
    q = gv.query_np(x)
    assert np.allclose(q.f1, np.stack([x[:, 1], 2 * x[:, 0] - x[:, 1]], -1), atol=1e-12)
    assert q.f2.shape == (50, 2, 1) and np.allclose(q.D2, 0.2)
    nodes = gv.grid.points(dtype=torch.float64).numpy()
    assert np.allclose(gv.value_np(nodes), gv.value_grid.reshape(-1), atol=1e-12)
    # The single-state fast path agrees with the batched path.
    for xi in x[:10]:
        assert gv.value_np(xi) == pytest.approx(float(gv.value_np(xi[None])[0]), abs=1e-12)
        assert np.allclose(gv.gradient_np(xi), gv.gradient_np(xi[None])[0])


def test_periodic_dimension_wraps_and_outside_bounds_are_reported():
    gv, _, _ = linear_value(periodic=(True, False))
    h = gv.grid.spacing[0]
    x = np.array([[-1.0 + 6.5 * h, 1.0], [2.0, 1.0], [-1.0, 1.0]])  # the seam cell, hi == lo
    v = gv.value_np(x)
    nodes = gv.value_grid
    assert v[1] == pytest.approx(v[2]) and v[1] == pytest.approx(gv.value_np(np.array([-1.0 + 3 * 3.0, 1.0])))
    row = np.interp(1.0, gv.grid.axes_np()[1], nodes[6]), np.interp(1.0, gv.grid.axes_np()[1], nodes[0])
    assert v[0] == pytest.approx(0.5 * (row[0] + row[1]))
    assert gv.value_np(x[0]) == pytest.approx(v[0])
    with pytest.raises(ValueError, match=r"dimension 1 \(x1\)"):
        gv.value_np(np.array([0.0, 3.5]))
    with pytest.raises(ValueError, match="dimension 1"):
        gv.value(torch.tensor([[0.0, -0.5], [0.0, 1.0]]))
    clip = GridValue(gv.value_grid, gv.grid, gv.fields_grid_flat(), gv.system, gv.controls, gv.domain, outside="clip")
    assert clip.value_np(np.array([0.0, 3.5])) == pytest.approx(clip.value_np(np.array([0.0, 3.0])))


def test_torch_interface_and_safe_control_follow_the_gradient():
    gv, sol = pendulum_value()
    x = torch.tensor([[0.5, 1.0], [-0.5, -1.0], [0.2, 0.0]])
    assert gv.value(x).shape == (3,) and gv.gradient(x).shape == (3, 2) and gv.fields(x).f2.shape == (3, 2, 1)
    u = gv.safe_control(x)
    # thetaddot gains -u / inertia: leaning right (theta > 0) with dV/dthetadot < 0 calls for u = +max.
    g = gv.gradient(x)
    expect = torch.where(g[:, 1] < 0, 0.25, torch.where(g[:, 1] > 0, -0.25, 0.0))
    assert torch.allclose(u[:, 0], expect)
    assert torch.equal(gv.is_safe(x), gv.value(x) > 0)


def test_save_load_round_trip(tmp_path):
    gv, sol = pendulum_value(horizon=0.4, save_times=[0.0, 0.2, 0.4])
    path = gv.save(tmp_path / "v.npz")
    back = load_value(path)
    assert isinstance(back, GridValue) and back.horizon == pytest.approx(0.4) and back.config["horizon"] == 0.4
    assert back.config["solve"]["edges"] == "conservative" and back.config["solve"]["max_increase"] <= 0
    assert back.system == gv.system and back.domain == gv.domain and back.controls == gv.controls
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.uniform(-4, 4, 20), rng.uniform(-10, 10, 20)])
    assert np.allclose(back.value_np(x), gv.value_np(x)) and np.allclose(back.gradient_np(x), gv.gradient_np(x))
    assert np.allclose(back.query_np(x).f1, gv.query_np(x).f1)
    assert np.allclose(back.value_at_time_np(x, 0.4), back.value_np(x), atol=1e-6)
    assert np.allclose(back.gradient_at_time_np(x, 0.4), back.gradient_np(x), atol=1e-4)
    per_state = back.value_at_time(torch.tensor(x[:2]), torch.tensor([0.0, 0.4])).numpy()
    assert np.allclose(per_state, [back.value_at_time_np(x[0], 0.0), back.value_np(x[1])], atol=1e-5)
    assert np.allclose(back.value_at_time_np(x, 0.0), InvertedPendulum().failure(torch.tensor(x)).numpy(), atol=1e-5)
    mid = back.value_at_time_np(x, 0.1)
    assert np.allclose(mid, 0.5 * (back.value_at_time_np(x, 0.0) + back.value_at_time_np(x, 0.2)))
    with np.load(path) as data:
        assert str(data["format"]) == "robustreach-grid-v1" and data["f2"].shape == (41, 41, 2, 1)
    converged = GridValue(gv.value_grid, gv.grid, gv.fields_grid_flat(), gv.system, gv.controls, gv.domain)
    assert load_value(converged.save(tmp_path / "c.npz")).horizon is None
    with pytest.raises(ValueError, match="snapshots"):
        converged.value_at_time_np(x, 0.1)


def test_bad_checkpoints_raise_clear_errors(tmp_path):
    gv, _ = pendulum_value(shape=(21, 21), horizon=0.1)
    good = gv.save(tmp_path / "good.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.zeros(3))
    with np.load(good) as data:
        partial = {k: data[k] for k in data.files if k != "f1"}
    missing = tmp_path / "missing.npz"
    np.savez(missing, **partial)
    garbage = tmp_path / "garbage.npz"
    garbage.write_text("not a zip")
    for path, message in ((truncated, "not a readable"), (foreign, "not a robustreach"), (missing, "lacks f1"),
                          (garbage, "not a readable")):
        with pytest.raises(ValueError, match=message) as info:
            load_value(path)
        assert path.name in str(info.value)
