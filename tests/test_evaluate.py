"""Closed-loop and worst-case rollouts, set metrics and figures; the filter on solved grid values.

The grid values are solved here on a 41 x 41 double-integrator grid (a fraction of a second), whose
safe set ``|x1 + x2 |x2| / 2| <= 1`` is known in closed form.
"""
import math

import numpy as np
import pytest
import torch

from robustreach.evaluate import (compare_sets, false_safe, iou, plot_rollouts, plot_safe_sets, rollout,
                                  safe_set_recovered, worst_case_rollout)
from robustreach.evaluate.plots import _break_wraps
from robustreach.filter import CheckpointError, FilterInputError, SafetyFilter
from robustreach.grid import Grid, SolverSettings, solve_brt
from robustreach.grid.value import GridValue
from robustreach.systems import DoubleIntegrator
from robustreach.uncertainty.model import ModelFields, system_model

PLANT = DoubleIntegrator()
ACCEL_NOISE = 0.3  # half-width of an unknown acceleration in the robust model


def solve(model, nodes: int = 41, horizon: float = 2.5) -> tuple[GridValue, Grid]:
    grid = Grid.from_domain(PLANT.domain, nodes)
    sol = solve_brt(model, PLANT.failure, grid, SolverSettings.preset("medium", compile=False), horizon,
                    device="cpu", progress=False)
    return GridValue.from_solution(sol, grid, PLANT.describe(), PLANT.controls, PLANT.domain), grid


def robust_model():
    def fields(x):
        f = system_model(PLANT).fields_fn(x)
        D1 = torch.zeros_like(f.f1)
        D1[:, 1] = ACCEL_NOISE
        return ModelFields(f.f1, f.f2, D1, f.D2)

    return system_model(PLANT).with_fields(fields, "robust")


@pytest.fixture(scope="module")
def mean_value():
    return solve(system_model(PLANT, "mean"))


@pytest.fixture(scope="module")
def robust_value():
    return solve(robust_model())


def starts_inside(f: SafetyFilter, count: int, margin: float, seed: int = 0) -> torch.Tensor:
    x = PLANT.domain.sample(8 * count, torch.Generator().manual_seed(seed))
    return x[torch.as_tensor(f.value(x) > margin)][:count]


# ------------------------------------------------------------------ rollouts
def test_rk4_rollout_is_exact_on_the_double_integrator_and_euler_is_the_plant_step():
    x0 = torch.tensor([[-0.5, 0.2], [0.1, -0.3]])
    r = rollout(PLANT, lambda x: torch.full((x.shape[0], 1), -0.5), x0, 0.05, 0.5, integrator="rk4")
    t = r.times
    x1 = x0[:, :1] + x0[:, 1:] * t - 0.25 * t**2
    torch.testing.assert_close(r.states[..., 0], x1, atol=1e-5, rtol=0)
    assert r.states.shape == (2, 11, 2) and r.controls.shape == (2, 10, 1) and r.interventions is None
    e = rollout(PLANT, lambda x: torch.full((x.shape[0], 1), -0.5), x0, 0.05, 0.5)
    manual = x0.clone()
    for _ in range(10):
        manual = PLANT.step(manual, torch.full((2, 1), -0.5), 0.05)
    torch.testing.assert_close(e.states[:, -1], manual)


def test_failure_time_and_stopping():
    x0 = torch.tensor([[0.5, 1.0], [1.5, 0.0], [0.0, 0.0]])
    r = rollout(PLANT, lambda x: torch.ones(x.shape[0], 1), x0, 0.01, 1.5, integrator="rk4")
    # x1 = 0.5 + t + t^2 / 2 crosses 1 at t = sqrt(2) - 1; the first state past it is at the next step.
    assert r.failed.tolist() == [True, True, True]
    assert math.ceil((math.sqrt(2) - 1) / 0.01) * 0.01 == pytest.approx(float(r.time_to_failure[0]))
    assert r.time_to_failure[1] == 0 and not r.active[1].any()  # a failed start is never stepped
    k = round(float(r.time_to_failure[0]) / 0.01)
    assert r.active[0, :k].all() and not r.active[0, k:].any()
    assert (r.states[0, k:] == r.states[0, k]).all() and (r.controls[0, k:] == 0).all()
    assert float(r.time_to_failure[2]) == pytest.approx(math.sqrt(2.0), abs=0.011)
    s = r.summary()
    assert s["failures"] == 3 and s["starts"] == 3 and s["intervention_rate"] is None


def test_disturbance_and_leaving_the_domain():
    x0 = torch.tensor([[0.0, 0.5]])
    r = rollout(PLANT, lambda x: torch.ones(1, 1), x0, 0.01, 0.5, disturbance=[0.0, -1.0])
    torch.testing.assert_close(r.states[0, :, 1], torch.full((51,), 0.5))  # the push cancels u = +1
    r = rollout(PLANT, lambda x: torch.ones(1, 1), torch.tensor([[-1.0, 1.95]]), 0.01, 0.5)
    assert r.left_domain.tolist() == [True] and not r.failed.any() and not r.active[0, -1]
    with pytest.raises(ValueError, match="shape"):
        rollout(PLANT, lambda x: torch.ones(x.shape[0], 2), x0, 0.01, 0.1)
    with pytest.raises(ValueError, match="NaN"):
        rollout(PLANT, lambda x: torch.ones(1, 1), torch.tensor([[math.nan, 0.0]]), 0.01, 0.1)


# ------------------------------------------------------------------ the filter on solved grids
def test_grid_checkpoint_round_trip_and_system_mismatch(mean_value, tmp_path):
    value, _ = mean_value
    path = value.save(tmp_path / "di.npz")
    f = SafetyFilter.from_checkpoint(path, system="double_integrator", threshold=0.05)
    x = np.array([[0.2, 0.1], [0.9, 0.9]])
    np.testing.assert_allclose(f.value(x), value.value_np(x))
    with pytest.raises(CheckpointError, match="'double_integrator'.*'inverted_pendulum'"):
        SafetyFilter.from_checkpoint(path, system="inverted_pendulum")
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="cut.npz"):
        SafetyFilter.from_checkpoint(tmp_path / "cut.npz")


def test_single_state_calls_agree_with_the_batch_on_a_grid(mean_value):
    value, _ = mean_value
    f = SafetyFilter(value, threshold=0.05, on_invalid="safe")
    g = np.random.default_rng(0)
    x = g.uniform(-2, 2, size=(64, 2))
    u = g.uniform(-1.2, 1.2, size=(64, 1))  # some outside the box: replaced by u*
    ub, ab = f.filter(x, u)
    for i in range(64):
        ui, ai = f.filter(x[i], u[i])
        assert ai == ab[i] and np.array_equal(ui, ub[i])


def test_filter_keeps_the_double_integrator_safe_where_the_nominal_control_fails(mean_value):
    value, _ = mean_value
    f = SafetyFilter(value, threshold=0.05)
    x0 = starts_inside(f, 300, 0.0)
    assert PLANT.analytic_safe(x0).all()  # the grid set is inside the true one here
    filtered = rollout(PLANT, f, x0, 0.01, 2.0, nominal=[1.0])
    alone = rollout(PLANT, lambda x: torch.ones(x.shape[0], 1), x0, 0.01, 2.0)
    assert not filtered.failed.any()
    assert (PLANT.failure(filtered.states.reshape(-1, 2)) >= 0).all()  # |x1| <= 1 all along
    assert alone.failed.sum() > 30
    assert 0 < filtered.intervention_rate < 1
    kept = filtered.interventions.any(1)
    assert kept[alone.failed].all()  # every start the nominal control loses needed the filter


def test_smooth_mode_keeps_the_double_integrator_safe_too(mean_value):
    # At the tip (x1, x2) = (1, 0) the value equals l and the control loses authority over dV/dt, so
    # the smooth mode, like switching, needs a small threshold in discrete time (gamma = 1 let 1 of 300
    # starts overshoot by 2e-4 there; gamma = 3 none).
    f = SafetyFilter(mean_value[0], threshold=0.05, mode="smooth", margin=3.0)
    r = rollout(PLANT, f, starts_inside(f, 300, 0.0), 0.01, 2.0, nominal=[1.0])
    assert not r.failed.any() and 0 < r.intervention_rate < 1


def test_a_grid_smaller_than_the_domain_bounds_the_filter():
    grid = Grid((-1.2, -1.5), (1.2, 1.5), (25, 31), (False, False))
    sol = solve_brt(system_model(PLANT), PLANT.failure, grid, SolverSettings.preset("low", compile=False), 0.5,
                    device="cpu", progress=False)
    f = SafetyFilter(GridValue.from_solution(sol, grid, PLANT.describe(), PLANT.controls, PLANT.domain))
    assert np.isfinite(f.value(np.array([1.2, -1.5])))
    for x in (np.array([1.3, 0.0]), np.array([[0.0, 0.0], [0.0, 1.6]])):
        with pytest.raises(FilterInputError, match="outside the solved domain"):
            f.filter(x, np.zeros(1) if x.ndim == 1 else np.zeros((2, 1)))


def test_safety_controller_alone_flags_every_step_as_an_intervention(mean_value):
    f = SafetyFilter(mean_value[0])
    r = rollout(PLANT, f, starts_inside(f, 20, 0.1), 0.02, 1.0)
    assert (r.interventions == r.active).all() and not r.failed.any()


def test_robust_set_survives_the_disturbance_the_mean_set_ignores(mean_value, robust_value):
    mean, _ = mean_value
    robust, _ = robust_value
    assert robust.value_np(np.array([0.0, 0.0])) < mean.value_np(np.array([0.0, 0.0]))

    def outward(x, u, t):  # an unknown acceleration away from the centre, within the robust bound
        d = torch.zeros_like(x)
        d[:, 1] = ACCEL_NOISE * torch.sign(x[:, 0])
        return d

    fm, fr = SafetyFilter(mean), SafetyFilter(robust)
    rm = rollout(PLANT, fm, starts_inside(fm, 300, 0.0), 0.01, 2.0, disturbance=outward)
    rr = rollout(PLANT, fr, starts_inside(fr, 300, 0.0), 0.01, 2.0, disturbance=outward)
    assert rm.failed.sum() > 10
    assert not rr.failed.any()
    # The game on the robust value's own model (u* against the worst d) does not leave its safe set either.
    w = worst_case_rollout(robust, starts_inside(fr, 300, 0.0), 0.01, 2.0)
    assert not w.failed.any() and w.controls.abs().max() == 1.0


def test_worst_case_rollout_plays_the_minimising_disturbance(robust_value):
    robust, _ = robust_value
    x0 = torch.tensor([[0.3, 0.4]])
    w = worst_case_rollout(robust, x0, 0.01, 0.01)
    fields = robust.fields(x0)
    p = robust.gradient(x0)
    sol = fields.game(p, robust.controls)
    expected = x0 + 0.01 * (fields.f1 + sol.d1 + torch.einsum("bnm,bm->bn", fields.f2 + sol.d2, sol.u))
    torch.testing.assert_close(w.states[:, 1], expected)
    assert float(sol.d1[0, 1]) == pytest.approx(-ACCEL_NOISE * float(torch.sign(p[0, 1])))


# ------------------------------------------------------------------ metrics
def test_metrics_on_hand_made_masks():
    truth = np.array([[1, 1, 1, 1], [1, 1, 0, 0]], bool)    # 6 safe cells
    found = np.array([[1, 1, 0, 0], [1, 0, 1, 0]], bool)    # 4 cells: 3 right, 1 false-safe
    assert safe_set_recovered(found, truth) == pytest.approx(3 / 6)
    assert false_safe(found, truth) == pytest.approx(1 / 4)
    assert iou(found, truth) == pytest.approx(3 / 7)
    assert safe_set_recovered(torch.tensor(found), torch.tensor(truth)) == pytest.approx(0.5)
    c = compare_sets(found, truth)
    assert (c.size, c.truth_size) == (4, 6) and c.to_dict()["iou"] == pytest.approx(3 / 7)
    assert c.missed == pytest.approx(3 / 6) and not c.contained and c.safe_share == pytest.approx(4 / 8)
    assert compare_sets(found & truth, truth).contained
    assert safe_set_recovered(truth, truth) == 1.0 and false_safe(truth, truth) == 0.0
    # The one empty-set rule: a share over an empty set is that of perfect agreement.
    empty = np.zeros_like(truth)
    assert false_safe(empty, truth) == 0.0 and safe_set_recovered(found, empty) == 1.0
    assert iou(empty, empty) == 1.0 and iou(found, empty) == 0.0
    assert compare_sets(empty, empty).to_dict() == {"recovered": 1.0, "false_safe": 0.0, "iou": 1.0, "missed": 0.0,
                                                    "contained": True, "safe_share": 0.0, "size": 0,
                                                    "truth_size": 0}
    with pytest.raises(ValueError, match="shape"):
        iou(found, truth[:1])
    with pytest.raises(ValueError, match="level"):
        iou(found.astype(float), truth)


def test_metrics_of_the_grid_against_the_analytic_safe_set(mean_value):
    value, grid = mean_value
    truth = PLANT.analytic_safe(grid.points().double()).reshape(grid.shape).numpy()
    c = compare_sets(value.value_grid > 0, truth)
    assert c.recovered > 0.85 and c.false_safe < 0.02


# ------------------------------------------------------------------ figures
def test_plot_safe_sets_and_rollouts_save_figures(mean_value, robust_value, tmp_path):
    (mean, grid), (robust, _) = mean_value, robust_value
    truth = PLANT.analytic_safe(grid.points().double()).reshape(grid.shape)
    fig = plot_safe_sets(grid, {"mean": mean.value_grid, "robust": robust.value_grid}, truth=truth,
                         domain=PLANT.domain)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["ground truth safe set", "mean", "robust"]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x1", "x2")
    # The drawn boundary of each set is its zero level: every contour vertex has V ~ 0 there.
    from matplotlib.contour import ContourSet
    drawn = [c for c in ax.collections if isinstance(c, ContourSet)]
    def on_level(value, c) -> bool:
        vertices = [p.vertices for p in c.get_paths() if len(p.vertices)]
        if not vertices:
            return False
        return np.median(np.abs(value.value_np(np.concatenate(vertices)))) < 0.01 * np.ptp(value.value_grid)

    for value in (mean, robust):
        assert sum(on_level(value, c) for c in drawn) >= 1
    fig.savefig(tmp_path / "sets.png")
    assert (tmp_path / "sets.png").stat().st_size > 1000

    f = SafetyFilter(mean, threshold=0.05)
    x0 = torch.tensor([[0.0, 1.2], [-0.5, 0.5], [0.5, 1.5]])  # the last start is outside: it fails
    r = rollout(PLANT, f, x0, 0.02, 1.5, nominal=[1.0])
    fig = plot_rollouts(r, grid=grid, values={"mean": mean.value_grid}, truth=truth, domain=PLANT.domain)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert {"failure", "filter intervened", "ground truth safe set", "mean"} <= set(labels)
    fig.savefig(tmp_path / "rollouts.png")
    assert (tmp_path / "rollouts.png").stat().st_size > 1000


def test_plot_safe_sets_slices_higher_dimensions():
    grid = Grid((-1.0, -1.0, 0.0), (1.0, 1.0, 2 * math.pi), (9, 9, 8), (False, False, True))
    X, Y, Z = np.meshgrid(*grid.axes_np(), indexing="ij")
    values = 0.5 - X**2 - Y**2 + 0.1 * np.cos(Z)
    fig = plot_safe_sets(grid, {"v": values}, truth=values - 0.05, dims=(1, 0), slice_at={2: math.pi},
                         names=("px", "py", "theta"))
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("py", "px") and "theta = 3.14" in ax.get_title()
    with pytest.raises(ValueError, match="slice_at"):
        plot_safe_sets(grid, {"v": values}, dims=(0, 1), slice_at={1: 0.0})
    with pytest.raises(ValueError, match="shape"):
        plot_safe_sets(grid, {"v": values[:, :, :2]})


def test_trajectory_lines_break_where_a_periodic_coordinate_wraps():
    xy = np.array([[3.0, 0.0], [3.1, 0.1], [-3.1, 0.2], [-3.0, 0.3]])
    out = _break_wraps(xy, (2 * math.pi, None))
    assert out.shape == (5, 2) and np.isnan(out[2]).all()
    assert _break_wraps(xy, (None, None)).shape == (4, 2)
