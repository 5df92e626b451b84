"""SafetyFilter: switching and smooth modes, the exact projection, input kinds, bad input, checkpoints.

The filter logic is tested on an analytic value function (a quadratic V with constant uncertain fields)
so it does not depend on a solver; checkpoints are tested on real grid and neural files.
"""
import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from robustreach.filter import CheckpointError, FilterInputError, SafetyFilter, closest_feasible_control
from robustreach.hamiltonian import control_terms as constraint_gains
from robustreach.systems import ControlBox, DoubleIntegrator, InvertedPendulum, StateDomain
from robustreach.uncertainty.model import ModelFields, system_model
from robustreach.value import PointQuery, ValueFunction


class QuadraticValue(ValueFunction):
    """``V(x) = c - x^T Q x / 2`` with constant fields ``f1, f2, D1, D2`` (any n, m)."""

    def __init__(self, Q, c, f1, f2, D1, D2, controls, domain, name="double_integrator"):
        self.Q, self.c = np.asarray(Q, np.float64), float(c)
        self.F = [np.asarray(a, np.float64) for a in (f1, f2, D1, D2)]
        self.controls, self.domain, self.system = controls, domain, {"name": name}

    def value(self, x):
        return self.c - 0.5 * ((x @ torch.as_tensor(self.Q, dtype=x.dtype)) * x).sum(-1)

    def gradient(self, x):
        return -(x @ torch.as_tensor(self.Q, dtype=x.dtype))

    def fields(self, x):
        return ModelFields(*(torch.as_tensor(a, dtype=x.dtype).expand(x.shape[0], *a.shape) for a in self.F))

    def save(self, path):
        raise NotImplementedError

    def query_np(self, x):
        g = -(x @ self.Q)
        return PointQuery(self.c + 0.5 * (g * x).sum(-1), g,
                          *(np.broadcast_to(a, (x.shape[0], *a.shape)) for a in self.F))


def di_value(**kw) -> QuadraticValue:
    s = DoubleIntegrator()
    return QuadraticValue(np.diag([2.0, 0.5]), 1.0, [0.0, 0.0], [[0.0], [1.0]], [0.05, 0.05], [[0.0], [0.1]],
                          s.controls, s.domain, **kw)


def two_control_value(seed: int = 0) -> QuadraticValue:
    g = np.random.default_rng(seed)
    box = ControlBox((-1.0, -0.5), (0.5, 2.0))
    dom = StateDomain((-3.0, -3.0), (3.0, 3.0))
    return QuadraticValue(np.diag([1.0, 0.7]), 0.8, g.normal(size=2), g.normal(size=(2, 2)),
                          np.abs(g.normal(size=2)) * 0.2, np.abs(g.normal(size=(2, 2))) * 0.3, box, dom, "toy2")


def robust_rate_brute(p, f1, f2, D1, D2, u) -> float:
    """``min over the vertices of the d1, d2 boxes of <p, f1 + d1 + (f2 + d2) u>`` for one state."""
    n, m = f2.shape
    best = math.inf
    for s1 in itertools.product([-1, 1], repeat=n):
        for s2 in itertools.product([-1, 1], repeat=n * m):
            d2 = np.reshape(s2, (n, m)) * D2
            best = min(best, p @ (f1 + np.array(s1) * D1 + (f2 + d2) @ u))
    return best


# ------------------------------------------------------------------ switching
def test_switch_passes_nominal_when_safe_and_applies_u_star_otherwise():
    vf = di_value()
    f = SafetyFilter(vf)
    x = np.array([[0.1, 0.2], [1.0, 0.5], [-0.5, -2.0], [0.0, 0.0]])  # V: 0.98, -0.06, -0.25, 1
    u_nom = np.array([[0.3], [0.3], [-0.7], [1.0]])
    u, act = f.filter(x, u_nom)
    v = vf.value(torch.tensor(x)).numpy()
    assert (act == (v <= 0)).all() and act.any() and (~act).any()
    ref = vf.safe_control(torch.tensor(x)).numpy()  # the torch path through ModelFields.game
    np.testing.assert_array_equal(u[act], ref[act])
    np.testing.assert_array_equal(u[~act], u_nom[~act])
    np.testing.assert_array_equal(f.safe_control(x), ref)


def test_threshold_and_certified_level_move_the_switching_surface():
    vf = di_value()
    x = np.array([0.5, 0.0])  # V = 1 - 0.25 = 0.75
    assert not SafetyFilter(vf, threshold=0.7).filter(x, [0.2])[1]
    assert SafetyFilter(vf, threshold=0.8).filter(x, [0.2])[1]
    vf.level = 0.5
    assert SafetyFilter(vf, threshold=0.3).filter(x, [0.2])[1]  # acts at 0.5 + 0.3 > 0.75
    assert SafetyFilter(vf, threshold=0.2).level == pytest.approx(0.7)


# ------------------------------------------------------------------ the exact projection
def brute_projection(v, a, s, c, lo, hi, points):
    axes = [np.unique(np.r_[np.linspace(lo[j], hi[j], points), 0.0]) for j in range(len(v))]
    U = np.array(list(itertools.product(*axes)))
    ok = constraint_gains(U, a, s).sum(-1) >= c
    return U, ok


def random_projection_problem(seed: int, m: int):
    g = np.random.default_rng(seed)
    lo = -np.abs(g.normal(size=m)) * g.choice([0.0, 1.0], size=m, p=[0.2, 0.8])
    hi = np.abs(g.normal(size=m)) + 0.1
    a, s = g.normal(size=m) * 2, np.abs(g.normal(size=m)) * g.choice([0.0, 1.0], size=m, p=[0.2, 0.8])
    v = g.uniform(lo, hi)
    U, _ = brute_projection(v, a, s, -np.inf, lo, hi, 5)
    G = constraint_gains(U, a, s).sum(-1)
    c = g.uniform(G.min() - 0.2, G.max() + 0.05)  # sometimes infeasible, mostly active
    return v, a, s, c, lo, hi


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), m=st.sampled_from([1, 2]))
def test_projection_is_feasible_and_as_close_as_brute_force(seed, m):
    v, a, s, c, lo, hi = random_projection_problem(seed, m)
    u, feasible = closest_feasible_control(v[None], a[None], s[None], np.array([c]), lo, hi)
    u, feasible = u[0], bool(feasible[0])
    points = 20001 if m == 1 else 401
    U, ok = brute_projection(v, a, s, c, lo, hi, points)
    best_possible = constraint_gains(U, a, s).sum(-1).max()
    assert np.all(u >= lo) and np.all(u <= hi)
    if not feasible:
        assert best_possible < c + 1e-9
        assert constraint_gains(u, a, s).sum() >= best_possible - 1e-12  # u* maximises the left side
        return
    assert constraint_gains(u, a, s).sum() >= c - 1e-12
    dist = np.linalg.norm(u - v)
    spacing = np.max((hi - lo) / (points - 1)) * math.sqrt(m)
    if ok.any():
        grid_best = np.linalg.norm(U[ok] - v, axis=1).min()
        # Never farther than the best grid point, never closer than the true optimum allows.
        assert dist <= grid_best + 1e-9
        assert dist >= grid_best - 2 * spacing


def test_projection_leaves_a_feasible_nominal_alone():
    v, a, s = np.array([[0.3, -0.2]]), np.array([[1.0, 2.0]]), np.array([[0.1, 0.5]])
    c = constraint_gains(v, a, s).sum(-1) - 1e-3
    u, feasible = closest_feasible_control(v, a, s, c, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    assert feasible[0] and np.array_equal(u, v)


@pytest.mark.parametrize("make", [di_value, two_control_value])
def test_smooth_mode_meets_the_class_k_rate_constraint_with_the_box_worst_case(make):
    vf = make()
    gamma = 2.0
    f = SafetyFilter(vf, mode="smooth", margin=gamma)
    g = np.random.default_rng(1)
    lo, hi = np.array(vf.controls.lo), np.array(vf.controls.hi)
    x = g.uniform(-1.2, 1.2, size=(40, 2))
    u_nom = g.uniform(lo, hi, size=(40, len(lo)))
    u, act = f.filter(x, u_nom)
    q = vf.query_np(x)
    rates = np.array([robust_rate_brute(q.gradient[i], q.f1[i], q.f2[i], q.D1[i], q.D2[i], u[i]) for i in range(40)])
    need = -gamma * (q.value - f.level)
    u_star = f.safe_control(x)
    star_rates = np.array([robust_rate_brute(q.gradient[i], q.f1[i], q.f2[i], q.D1[i], q.D2[i], u_star[i])
                           for i in range(40)])
    feasible = star_rates >= need - 1e-12
    assert np.all(rates[feasible] >= need[feasible] - 1e-9)
    np.testing.assert_allclose(u[~feasible], u_star[~feasible])  # infeasible: the safety control
    assert act[~feasible].all()
    untouched = ~act
    np.testing.assert_array_equal(u[untouched], u_nom[untouched])
    nominal_rates = np.array([robust_rate_brute(q.gradient[i], q.f1[i], q.f2[i], q.D1[i], q.D2[i], u_nom[i])
                              for i in range(40)])
    assert np.all(act == (nominal_rates < need - 1e-12) | ~feasible)
    assert act.any() and untouched.any()


def test_smooth_mode_accepts_a_callable_class_k_margin():
    vf = di_value()
    x, u_nom = np.array([0.9, 0.6]), np.array([1.0])
    linear = SafetyFilter(vf, mode="smooth", margin=3.0).filter(x, u_nom)[0]
    same = SafetyFilter(vf, mode="smooth", margin=lambda h: 3.0 * h).filter(x, u_nom)[0]
    np.testing.assert_allclose(linear, same)


# ------------------------------------------------------------------ input kinds
def test_input_kinds_round_trip():
    f = SafetyFilter(di_value())
    xb = np.array([[0.1, 0.2], [1.0, 0.5]])  # safe, unsafe
    ub = np.array([[0.3], [0.3]])
    u_np, act_np = f.filter(xb, ub)
    assert isinstance(u_np, np.ndarray) and u_np.shape == (2, 1) and act_np.dtype == bool and act_np.shape == (2,)

    u1, a1 = f.filter(xb[1], ub[1])
    assert isinstance(u1, np.ndarray) and u1.shape == (1,) and isinstance(a1, bool)
    np.testing.assert_array_equal(u1, u_np[1])
    assert f.filter(xb[1], 0.3)[0].shape == (1,)  # a scalar control for m = 1

    ut, at = f.filter(torch.tensor(xb, dtype=torch.float32), torch.tensor(ub, dtype=torch.float32))
    assert isinstance(ut, torch.Tensor) and ut.dtype == torch.float32 and ut.shape == (2, 1)
    assert at.dtype == torch.bool and at.tolist() == act_np.tolist()
    u1t, a1t = f.filter(torch.tensor(xb[1]), torch.tensor(ub[1]))
    assert u1t.shape == (1,) and u1t.dtype == torch.float64 and a1t.ndim == 0 and bool(a1t)

    assert f.filter(xb.astype(np.float32), ub)[0].dtype == np.float32
    assert f.filter(xb.tolist(), ub.tolist())[0].dtype == np.float64
    assert isinstance(f.value(xb[0]), float) and f.value(xb).shape == (2,)
    assert f.value(torch.tensor(xb[0])).ndim == 0
    assert f.safe_control(xb[0]).shape == (1,) and f.safe_control(torch.tensor(xb)).shape == (2, 1)
    assert f.is_safe(xb).tolist() == (~act_np).tolist() and f.is_safe(xb[0]) is True
    u_bc, _ = f.filter(xb, np.array([0.3]))  # one nominal control for the whole batch
    np.testing.assert_array_equal(u_bc, u_np)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("on_invalid", ["raise", "safe"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_always_raises(on_invalid, bad):
    f = SafetyFilter(di_value(), on_invalid=on_invalid)
    with pytest.raises(FilterInputError, match="NaN or inf.*x2"):
        f.filter(np.array([0.1, bad]), np.array([0.0]))
    with pytest.raises(FilterInputError, match="1 of 3 states"):
        f.filter(np.array([[0.1, 0.0], [0.2, 0.1], [bad, 0.0]]), np.zeros((3, 1)))
    with pytest.raises(FilterInputError):
        f.safe_control(torch.tensor([bad, 0.0]))
    with pytest.raises(FilterInputError):
        f.value(np.array([bad, 0.0]))


@pytest.mark.parametrize("x", [np.zeros(3), np.zeros((4, 1)), np.zeros((2, 2, 2)), np.zeros(0), 0.5])
def test_wrong_state_shape_raises(x):
    with pytest.raises(FilterInputError, match=r"shape \(2,\) or a batch"):
        SafetyFilter(di_value(), on_invalid="safe").filter(x, np.zeros(1))


def test_non_numeric_state_raises():
    f = SafetyFilter(di_value())
    with pytest.raises(FilterInputError):
        f.value(np.array(["a", "b"]))
    with pytest.raises(FilterInputError):
        f.value([[0.1, 0.2], [0.3]])


def test_state_outside_the_domain_raises_in_non_periodic_dims_and_wraps_in_periodic_ones():
    f = SafetyFilter(di_value(), on_invalid="safe")
    with pytest.raises(FilterInputError, match=r"outside the solved domain.*x1 = 2\.5"):
        f.filter(np.array([2.5, 0.0]), np.zeros(1))
    assert f.value(np.array([2.0, -2.0])) == pytest.approx(1 - 4 - 1)  # the boundary itself is inside

    pend = InvertedPendulum()
    vf = QuadraticValue(np.diag([1.0, 0.01]), 1.0, [0.0, 0.0], [[0.0], [-6.0]], [0.0, 0.1], [[0.0], [0.3]],
                        pend.controls, pend.domain, "inverted_pendulum")
    fp = SafetyFilter(vf)
    x = np.array([0.4, 1.0])
    assert fp.value(x + [2 * math.pi, 0.0]) == pytest.approx(fp.value(x))
    assert fp.value(x - [6 * math.pi, 0.0]) == pytest.approx(fp.value(x))
    with pytest.raises(FilterInputError, match="thetadot"):
        fp.value(np.array([0.0, 10.5]))


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1.5, -1.01])
def test_bad_nominal_control_raises_or_falls_back_to_the_safety_control(bad):
    x = np.array([[0.1, 0.2], [0.3, -0.1]])
    u_nom = np.array([[0.2], [bad]])
    with pytest.raises(FilterInputError, match=r"nominal control.*box for 1 of 2 states.*u\[0\]"):
        SafetyFilter(di_value()).filter(x, u_nom)
    f = SafetyFilter(di_value(), on_invalid="safe")
    d = f.decide(x, u_nom)
    assert d.invalid_nominal.tolist() == [False, True] and d.intervened.tolist() == [False, True]
    np.testing.assert_array_equal(d.control[1], f.safe_control(x[1]))
    np.testing.assert_array_equal(d.control[0], [0.2])
    assert np.isfinite(d.control).all()
    u, act = f.filter(x[1], u_nom[1])
    assert act is True and np.array_equal(u, f.safe_control(x[1]))


def test_nominal_control_at_the_bound_with_float32_rounding_is_accepted_and_clipped():
    f = SafetyFilter(di_value())
    u, act = f.filter(np.array([0.0, 0.0]), np.array([np.float32(1.0) * (1 + 1e-7)]))
    assert not act and u[0] == 1.0


@pytest.mark.parametrize("u_nom", [np.zeros(2), np.zeros((3, 1)), np.zeros((2, 2))])
def test_nominal_control_of_the_wrong_shape_always_raises(u_nom):
    f = SafetyFilter(di_value(), on_invalid="safe")
    with pytest.raises(FilterInputError, match="nominal control"):
        f.filter(np.zeros((2, 2)) if u_nom.ndim == 2 else np.zeros(2), u_nom)


def test_a_value_function_returning_nan_is_refused():
    class Broken(QuadraticValue):
        def query_np(self, x):
            q = super().query_np(x)
            return q._replace(gradient=np.full_like(q.gradient, np.nan))

    s = DoubleIntegrator()
    f = SafetyFilter(Broken(np.eye(2), 1.0, [0, 0], [[0], [1]], [0, 0], [[0], [0]], s.controls, s.domain))
    with pytest.raises(FilterInputError, match="corrupt"):
        f.filter(np.zeros(2), np.zeros(1))


def test_constructor_rejects_bad_settings():
    vf = di_value()
    for kw in ({"mode": "qp"}, {"on_invalid": "ignore"}, {"margin": 0.0}, {"margin": -1.0}, {"threshold": math.nan}):
        with pytest.raises(ValueError):
            SafetyFilter(vf, **kw)
    with pytest.raises(TypeError):
        SafetyFilter("value.npz")


# ------------------------------------------------------------------ checkpoints
def neural_checkpoint(path, system):
    from robustreach.neural.networks import NetworkConfig, ValueNetwork
    from robustreach.neural.value import NeuralValue

    torch.manual_seed(0)
    net = ValueNetwork(NetworkConfig(hidden=(16, 16)), system.domain, horizon=0.5, scale=1.0)
    return NeuralValue.from_model(net, system_model(system), system, table_resolution=9).save(path)


def test_from_checkpoint_loads_a_neural_value_and_checks_the_system(tmp_path):
    system = DoubleIntegrator()
    path = neural_checkpoint(tmp_path / "di.ckpt", system)
    f = SafetyFilter.from_checkpoint(path, system="double_integrator", threshold=0.05)
    assert f.threshold == 0.05 and f.safe_control(np.array([0.2, 0.1])).shape == (1,)
    assert SafetyFilter.from_checkpoint(path, system=system).value_function.system["name"] == "double_integrator"
    with pytest.raises(CheckpointError, match="'double_integrator'.*'inverted_pendulum'"):
        SafetyFilter.from_checkpoint(path, system="inverted_pendulum")
    with pytest.raises(CheckpointError, match=r"controls in"):
        SafetyFilter.from_checkpoint(path, system=DoubleIntegrator(max_accel=2.0))


def test_missing_truncated_and_foreign_checkpoints_raise_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no value-function checkpoint"):
        SafetyFilter.from_checkpoint(tmp_path / "nothing.npz")
    with pytest.raises(CheckpointError, match="not a file"):
        SafetyFilter.from_checkpoint(tmp_path)
    good = neural_checkpoint(tmp_path / "good.ckpt", DoubleIntegrator())
    data = good.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    np.savez(tmp_path / "foreign.npz", weights=np.zeros(3))
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "notes.txt").write_text("hello")
    torch.save({"state_dict": {}}, tmp_path / "lightning.ckpt")
    for name in ("cut.ckpt", "foreign.npz", "cut.npz", "notes.txt", "lightning.ckpt"):
        with pytest.raises(CheckpointError, match=name.replace(".", r"\.")) as err:
            SafetyFilter.from_checkpoint(tmp_path / name)
        assert isinstance(err.value, ValueError)
