"""Sample and hold from the command line: ``solve-grid --grid.hold`` solves the discrete-time recursion, and
every loader that hands a checkpoint to a plant (``load_filter``, ``evaluate``, the gym wrapper) gives a
discrete-time value the filter its guarantee is stated for, with its own hold."""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from robustreach.checkpoints import load_value
from robustreach.cli import main
from robustreach.filter import DiscreteSafetyFilter, SafetyFilter, load_filter
from robustreach.grid import Grid
from robustreach.grid.discrete import DiscreteSettings, hold_count, solve_discrete
from robustreach.grid.discrete_value import DiscreteGridValue
from robustreach.import_path import resolve
from robustreach.systems import make_system
from robustreach.uncertainty.model import system_model

SHAPE, HORIZON, HOLD = (41, 41), 1.0, 0.1
PENDULUM_GRID = Path(__file__).resolve().parents[1] / "checkpoints" / "pendulum" / "robust_grid.npz"


@pytest.fixture(scope="module")
def held_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("hold") / "held.npz"
    main(["--threads", "1", "solve-grid", "--system.name=double_integrator", "--model.kind=truth",
          f"--grid.shape={list(SHAPE)}", f"--grid.horizon={HORIZON}", f"--grid.hold={HOLD}", "--grid.progress=false",
          f"--out={out}"])
    return out


def test_cli_hold_solve_is_the_library_recursion_and_lies_in_the_continuous_safe_set(held_checkpoint):
    value = load_value(held_checkpoint)
    assert isinstance(value, DiscreteGridValue)
    assert value.dt == pytest.approx(HOLD) and value.steps == 10 and value.horizon == pytest.approx(HORIZON)
    system = make_system("double_integrator")
    grid = Grid.from_domain(system.domain, SHAPE)
    direct = solve_discrete(system_model(system), system.failure, grid, DiscreteSettings(dt=HOLD), 10)
    np.testing.assert_array_equal(value.value_grid, direct.value.numpy())
    # Holding the control only restricts the controller: the held safe set lies inside the continuous-time one
    # over the same horizon. Braking at a = 1 for s = min(|x2|, T) reaches x1 + x2 s - sign(x2) s^2 / 2, the
    # farthest point within T; safe iff |that| <= 1 (up to a cell of the grid).
    x = grid.points(torch.device("cpu"), torch.float64).numpy()
    safe = direct.value.reshape(-1).numpy() > 0
    s = np.minimum(np.abs(x[:, 1]), HORIZON)
    stop = x[:, 0] + x[:, 1] * s - np.sign(x[:, 1]) * s ** 2 / 2
    cell = max(grid.spacing)
    assert safe.any() and (np.abs(stop[safe]) <= 1 + 2 * cell).all()
    solve = value.config["solve"]
    assert solve["dt"] == pytest.approx(HOLD) and solve["steps"] == 10 and 0 <= solve["late_change"] <= 1
    assert solve["late_from"] == pytest.approx(0.8) and solve["max_increase"] <= 1e-6
    # The set's invariance under its own filter, on the checkpoint's 2,000 seeded states uniform in the set.
    from robustreach.filter.invariance import one_step_violations
    from robustreach.filter.neural_hold_level import starts_in_set

    again = one_step_violations(DiscreteSafetyFilter(value, outside="safe"), starts_in_set(value, 2000, 0)[0])
    assert solve["one_step_violations"] == pytest.approx(again) and 0 <= again <= 1


def test_hold_count_needs_a_whole_number_of_holds():
    assert hold_count(1.0, 0.1) == 10 and hold_count(None, 0.05) is None and hold_count(3.0, 0.04) == 75
    with pytest.raises(ValueError, match="not a whole number of holds"):
        hold_count(1.0, 0.3)
    for horizon, hold in ((1.0, 0.0), (1.0, float("inf")), (float("inf"), 0.1), (float("nan"), 0.1)):
        with pytest.raises(ValueError, match="finite positive"):
            hold_count(horizon, hold)


def test_load_filter_gives_a_discrete_value_its_sample_and_hold_filter(held_checkpoint):
    f = load_filter(held_checkpoint, threshold=0.01, mode="switch", outside="safe")
    assert isinstance(f, DiscreteSafetyFilter) and f.dt == pytest.approx(HOLD) and f.threshold == 0.01
    with pytest.raises(ValueError, match="discrete-time value"):
        load_filter(held_checkpoint, mode="smooth")
    with pytest.warns(UserWarning, match="discrete-time value"):
        SafetyFilter.from_checkpoint(held_checkpoint)
    continuous = load_filter(PENDULUM_GRID)
    assert type(continuous) is SafetyFilter
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SafetyFilter.from_checkpoint(PENDULUM_GRID)  # no warning for continuous time


def test_evaluate_steps_a_discrete_checkpoint_at_its_own_hold(held_checkpoint, tmp_path, capsys):
    out = tmp_path / "m.json"
    main(["evaluate", f"--checkpoint={held_checkpoint}", "--policy=push", "--episodes=8", "--steps=10",
          f"--out={out}"])
    m = json.loads(out.read_text())
    assert m["settings"]["dt"] == pytest.approx(HOLD)  # the hold, not the 0.01 s default
    # Within the value's horizon (10 holds) every certified chain stays safe on the exact plant it was solved for.
    assert m["filtered"]["failures"] == 0 and m["unfiltered"]["failures"] > 0
    with pytest.raises(SystemExit) as info:
        main(["evaluate", f"--checkpoint={held_checkpoint}", "--dt=0.05", "--episodes=1", "--steps=2",
              f"--out={tmp_path / 'bad.json'}"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "holds of 0.1 s" in err and "0.05" in err


def test_a_user_module_in_the_current_folder_resolves(tmp_path, monkeypatch):
    """Console scripts leave the current folder off sys.path; state maps and policies are found there anyway."""
    (tmp_path / "my_state_map_mod.py").write_text("def state(obs, env):\n    return obs\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    assert callable(resolve("my_state_map_mod:state", "state map", ValueError))
    with pytest.raises(ValueError, match="does not import"):
        resolve("no_such_module_here:state", "state map", ValueError)


def test_a_plant_holds_its_control_by_rk4_not_one_euler_step():
    """Zero-order hold of the double integrator is exact under RK4: x1 + x2 dt + u dt^2 / 2, x2 + u dt."""
    system = make_system("double_integrator")
    x, u = torch.tensor([[0.427, 0.918]], dtype=torch.float64), torch.tensor([[-1.0]], dtype=torch.float64)
    held = system.hold(x, u, 0.1)
    np.testing.assert_allclose(held.numpy(), [[0.427 + 0.0918 - 0.005, 0.818]], rtol=0, atol=1e-12)
    assert abs(float(system.step(x, u, 0.1)[0, 0]) - float(held[0, 0])) > 4e-3  # one Euler step misses u dt^2 / 2
    pendulum = make_system("inverted_pendulum")
    xs = torch.tensor([[0.3, -1.0], [-0.5, 2.0]], dtype=torch.float64)
    us = torch.tensor([[1.0], [-2.0]], dtype=torch.float64)
    fine = pendulum.hold(xs, us, 0.1, max_step=1e-4)
    assert torch.allclose(pendulum.hold(xs, us, 0.1), fine, atol=1e-8)  # 10 RK4 sub-steps: converged


def test_the_gym_wrapper_checks_the_hold_of_a_held_filter_only(held_checkpoint):
    gymnasium = pytest.importorskip("gymnasium")
    from robustreach.gym import SafetyFilterWrapper

    # The checkpoint holds each control for 0.1 s; Pendulum-v1 holds its actions for 0.05 s (checked first).
    with pytest.raises(ValueError, match="holds of 0.1 s"):
        SafetyFilterWrapper(gymnasium.make("Pendulum-v1"), held_checkpoint, state="observation")

    class NoDt(gymnasium.Env):  # a Box-action env without a dt attribute, resting at the origin
        observation_space = gymnasium.spaces.Box(-5.0, 5.0, (2,))
        action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,))

        def reset(self, seed=None, options=None):
            return np.zeros(2, np.float32), {}

        def step(self, action):
            return np.zeros(2, np.float32), 0.0, False, False, {}

    class WithDt(NoDt):
        dt = HOLD

    held = SafetyFilterWrapper(WithDt(), held_checkpoint, state="observation")  # its own hold: accepted
    held.reset()
    info = held.step(np.array([1.0], np.float32))[4]
    assert isinstance(held.safety_filter, DiscreteSafetyFilter) and info["safety"]["certified"]
    with pytest.raises(Exception, match="dt"):
        SafetyFilterWrapper(NoDt(), held_checkpoint, state="observation")
    plain = SafetyFilterWrapper(NoDt(), PENDULUM_GRID, state="observation")  # continuous time: no dt needed
    plain.reset()
    assert set(plain.step(np.array([1.0], np.float32))[4]["safety"]) == {"value", "intervened", "outside"}


def test_the_settling_figure_is_the_share_of_the_late_set_that_the_last_holds_removed():
    system = make_system("double_integrator")
    grid = Grid.from_domain(system.domain, SHAPE)
    sol = solve_discrete(system_model(system), system.failure, grid, DiscreteSettings(dt=HOLD), 10, save_every=1)
    before, after = sol.values[8] > 0, sol.values[10] > 0  # snapshots at 0.8 s (hold 8) and 1 s
    assert sol.late_from == pytest.approx(0.8) and bool((after <= before).all())
    expected = float((before & ~after).sum()) / float(before.sum())
    assert expected > 0 and sol.late_change == pytest.approx(expected)
    # A convergence run that settles within the tolerance is not a fixed point: it still covers K holds only.
    settled = solve_discrete(system_model(system), system.failure, grid, DiscreteSettings(dt=HOLD), None)
    assert settled.settled and not settled.converged and settled.late_change is None
    assert settled.horizon == pytest.approx(settled.steps * HOLD) and settled.changes[-1] <= 1e-5
    assert solve_discrete(system_model(system), system.failure, grid, DiscreteSettings(dt=HOLD), 4).late_change is None


def test_fit_value_with_a_hold_is_levelled_for_its_hold_and_loads_with_the_held_filter(tmp_path):
    out = tmp_path / "held.ckpt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a 200-step fit may well not certify; the record is what is checked
        main(["--threads", "1", "fit-value", "--system.name=double_integrator", "--model.kind=truth", "--horizon=0.4",
              "--value.hold=0.1", "--value.steps=200", "--value.batch_points=256", "--value.hidden=[16, 16]",
              "--value.network=mlp", "--certify=50", "--logger.kind=none", "--trainer.progress_bar=false",
              f"--trainer.default_root_dir={tmp_path}", f"--out={out}"])
    f = load_filter(out)
    held = f.value_function.info["sample_and_hold"]
    assert isinstance(f, DiscreteSafetyFilter) and f.dt == pytest.approx(0.1)
    assert "4 holds of 0.1 s" in held["certificate"] and isinstance(held["certified"], bool)
    assert held["certificate"].endswith("the time-to-go left")  # over its own horizon: the finite-horizon policy
    assert f"level {f.level:.4g}" in held["certificate"]  # the stored level is the certificate's


def test_fit_value_certify_stores_its_certificate_whose_level_is_the_checkpoints(tmp_path, monkeypatch):
    """The continuous-time ``--certify N`` tunes on N states plus N/2 proposed near the set's known states and N/2
    near its hardest ones, and the checkpoint records the certificate whose level it carries."""
    from robustreach.neural import certify as real_certify  # the function (the package exports it by that name)

    cert = sys.modules["robustreach.neural.certify"]
    seen = []

    def spy(value, *args, config=None, **kwargs):
        seen.append(config)
        return real_certify(value, *args, config=config, **kwargs)

    monkeypatch.setattr(cert, "certify", spy)
    out = tmp_path / "v.ckpt"
    main(["--threads", "1", "fit-value", "--system.name=double_integrator", "--model.kind=truth", "--horizon=0.4",
          "--value.steps=100", "--value.batch_points=256", "--value.hidden=[16, 16]", "--value.network=mlp",
          "--certify=60", "--logger.kind=none", "--trainer.progress_bar=false",
          f"--trainer.default_root_dir={tmp_path}", f"--out={out}"])
    (config,) = seen
    assert (config.samples, config.tune_samples, config.tune_proposals, config.tune_falsify) == (60, 60, 30, 30)
    value = load_value(out)
    record = value.info["certificate"]
    assert record["delta"] == pytest.approx(value.level) and record["samples"] <= 60 and record["tune_rounds"] >= 1
