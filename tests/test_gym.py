"""gymnasium in and out on real environments: the collector's labels against MuJoCo's own derivatives,
the SafetyFilterWrapper, closed-loop evaluation (recomputed by replaying the episodes), bad inputs."""
from __future__ import annotations

import json

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
import yaml

from robustreach.cli import main
from robustreach.data import TransitionDataset
from robustreach.evaluate.closed_loop import SystemPlant, compare_filtered, inside_starts
from robustreach.filter import SafetyFilter
from robustreach.grid import Grid, GridValue, solve_brt
from robustreach.grid.settings import PRESETS, SolverSettings
from robustreach.gym import EnvState, GymCollectConfig, GymError, SafetyFilterWrapper, collect_transitions
from robustreach.gym.env import make_env
from robustreach.systems import rebuild_system, system_from_config
from robustreach.uncertainty.model import ModelFields, UncertainModel

ENV = "InvertedPendulum-v5"
CARTPOLE = {  # x kept off the slider's limits (+-1 m), where contact forces would make the plant non-smooth
    "name": "gym_cartpole",
    "states": [{"name": "x", "lo": -0.5, "hi": 0.5}, {"name": "theta", "lo": -0.3, "hi": 0.3},
               {"name": "xdot", "lo": -2.0, "hi": 2.0, "derivative_of": "x"},
               {"name": "thetadot", "lo": -3.0, "hi": 3.0, "derivative_of": "theta"}],
    "controls": {"names": ["force"], "lo": [-3.0], "hi": [3.0]},
    "keep_in": [{"state": "theta", "abs_le": 0.2}, {"state": "x", "abs_le": 0.45}],
}


def mujoco_derivative(env, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``[qvel, qacc]`` at state ``x`` with control ``u``: MuJoCo's own derivative (no stepping)."""
    model = env.unwrapped.model
    data = mujoco.MjData(model)
    out = np.empty_like(x)
    for k, (xk, uk) in enumerate(zip(x, u)):
        data.qpos[:], data.qvel[:], data.ctrl[:] = xk[:model.nq], xk[model.nq:], uk
        mujoco.mj_forward(model, data)
        out[k] = np.concatenate([data.qvel, data.qacc])
    return out


def mujoco_fields(env):
    """The cart-pole's exact control-affine split from MuJoCo (qacc is affine in ctrl), as model fields."""
    def fields(x: torch.Tensor) -> ModelFields:
        xs = x.double().numpy()
        zero, one = np.zeros((len(xs), 1)), np.ones((len(xs), 1))
        d0 = mujoco_derivative(env, xs, zero)
        f2 = (mujoco_derivative(env, xs, one) - d0)[..., None]
        f1t, f2t = torch.tensor(d0, dtype=x.dtype), torch.tensor(f2, dtype=x.dtype)
        return ModelFields(f1t, f2t, torch.zeros_like(f1t), torch.zeros_like(f2t))
    return fields


@pytest.fixture(scope="module")
def cartpole_value(tmp_path_factory):
    """A grid value for the declared cart-pole, solved on MuJoCo's exact fields (coarse and short: the
    tests below check the mechanics, not the safe set)."""
    system = system_from_config(CARTPOLE)
    env = gymnasium.make(ENV)
    model = UncertainModel(mujoco_fields(env), system.controls, system.domain, "mujoco")
    grid = Grid.from_domain(system.domain, [9, 15, 9, 15])
    sol = solve_brt(model, system.failure, grid, SolverSettings(compile=False).replace(**PRESETS["low"]), 0.2,
                    progress=False)
    value = GridValue.from_solution(sol, grid, system.describe(), system.controls, system.domain)
    assert 0.05 < float((sol.value > 0).float().mean()) < 0.5
    return value.save(tmp_path_factory.mktemp("gym") / "cartpole_grid.npz")


# ---- collecting --------------------------------------------------------------------------------------
def _one_step_transitions(frame_skip: int, samples: int = 300) -> tuple[TransitionDataset, object]:
    env = gymnasium.make(ENV, frame_skip=frame_skip)
    cfg = GymCollectConfig(env=ENV, samples=samples, run_steps=1, reset="domain", seed=3)
    return collect_transitions(system_from_config(CARTPOLE), cfg, env), env


def test_collector_labels_match_mujoco_derivatives_to_first_order():
    """Forward differences over dt: error ~ dt/2 * xddot, so halving dt halves it; with run_steps=1 both
    collections see the same random (x, u) pairs."""
    coarse, env = _one_step_transitions(2)  # the env's own dt = 2 x 0.02 s
    fine, _ = _one_step_transitions(1)
    assert coarse.meta["collection"]["dt"] == pytest.approx(0.04) and fine.meta["collection"]["dt"] == pytest.approx(0.02)
    np.testing.assert_array_equal(coarse.states, fine.states)
    np.testing.assert_array_equal(coarse.controls, fine.controls)
    x, u = coarse.states.astype(np.float64), coarse.controls.astype(np.float64)
    true = mujoco_derivative(env, x, u)
    err_coarse, err_fine = np.abs(coarse.derivatives - true), np.abs(fine.derivatives - true)
    ratio = np.median(err_coarse, 0) / np.median(err_fine, 0)
    assert ((ratio > 1.6) & (ratio < 2.5)).all(), ratio  # first order in dt
    # The position rows' leading error is exactly dt/2 * qacc: what is left is second order, much smaller.
    second = np.abs(coarse.derivatives[:, :2] - (true[:, :2] + 0.02 * true[:, 2:]))
    assert np.median(second) < 0.1 * np.median(err_coarse[:, :2])
    scale = np.abs(true).max(0)
    assert (np.median(err_fine, 0) < 0.1 * scale).all()


def test_collector_covers_the_declared_domain_with_held_actions():
    system = system_from_config(CARTPOLE)
    data = collect_transitions(system, GymCollectConfig(env=ENV, samples=2000, hold=3, run_steps=9, seed=0))
    assert len(data) == 2000 and data.meta["collection"]["reset_used"] == "domain"
    lo, hi = np.array(system.domain.lo), np.array(system.domain.hi)
    assert ((data.states >= lo - 1e-6) & (data.states <= hi + 1e-6)).all()
    width = data.states.max(0) - data.states.min(0)
    assert (width > 0.9 * (hi - lo)).all()  # set_state resets reach the whole box, not the env's +-0.01
    assert (np.abs(data.controls) <= 3.0).all() and data.controls.std() > 1.2  # uniform on [-3, 3]: std 1.73
    held = (np.diff(data.controls[:, 0]) == 0).mean()
    assert held > 0.4  # actions repeat within runs


def test_non_mujoco_env_with_a_state_map(tmp_path, monkeypatch):
    """Pendulum-v1 (classic control): its observation is (cos, sin, thetadot); a map gives (theta, thetadot)."""
    (tmp_path / "pendulum_state.py").write_text("def state(obs, env):\n    return env.state\n"
                                                "def bad(obs, env):\n    return obs\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    system = system_from_config({"states": [{"name": "theta", "lo": -np.pi, "hi": np.pi, "periodic": True},
                                            {"name": "thetadot", "lo": -8.0, "hi": 8.0, "derivative_of": "theta"}],
                                 "controls": {"lo": [-2.0], "hi": [2.0]}, "keep_in": [{"state": "theta", "abs_le": 1.0}]})
    data = collect_transitions(system, GymCollectConfig(env="Pendulum-v1", samples=100, run_steps=50,
                                                        state="pendulum_state:state"))
    assert data.meta["collection"]["reset_used"] == "env" and data.meta["collection"]["dt"] == 0.05
    # Pendulum-v1 integrates thetadot first, then theta with the new thetadot: theta' - theta = dt * thetadot'.
    nxt = data.states[1:]
    same_run = np.abs(nxt[:, 0] - data.states[:-1, 0] - 0.05 * data.derivatives[:-1, 0]) < 1e-5
    assert same_run.mean() > 0.9
    assert np.allclose(data.derivatives[:-1, 0][same_run] * 0.05, 0.05 * nxt[same_run, 1], atol=1e-5)
    with pytest.raises(GymError, match="returned = 3 entries, the system has 2 states"):
        collect_transitions(system, GymCollectConfig(env="Pendulum-v1", samples=10, state="pendulum_state:bad"))
    with pytest.raises(GymError, match="observation has = 3 entries"):
        collect_transitions(system, GymCollectConfig(env="Pendulum-v1", samples=10, state="observation"))


def test_collect_through_the_cli(tmp_path):
    (tmp_path / "cartpole.yaml").write_text(yaml.safe_dump(CARTPOLE))
    out = tmp_path / "data.npz"
    main(["collect", f"--system.name={tmp_path / 'cartpole.yaml'}", f"--gym.env={ENV}", "--gym.samples=300",
          "--gym.hold=2", f"--out={out}"])
    data = TransitionDataset.load(out)
    assert len(data) == 300 and data.meta["collection"]["env"] == ENV and data.meta["system"]["name"] == "gym_cartpole"
    assert rebuild_system(data.meta["system"]).kinematic_rows() == {0: 2, 1: 3}
    # The same declaration inline in a config file's system: section.
    (tmp_path / "collect.yaml").write_text(yaml.safe_dump({"system": CARTPOLE, "gym": {"env": ENV, "samples": 50}}))
    main(["collect", "--config", str(tmp_path / "collect.yaml"), f"--out={tmp_path / 'inline.npz'}"])
    inline = TransitionDataset.load(tmp_path / "inline.npz")
    assert len(inline) == 50 and inline.meta["system"] == data.meta["system"]


BAD = {
    "unknown env id": (["--gym.env=NoSuchRobot-v9"], "NoSuchRobot"),
    "action space not a Box": (["--gym.env=CartPole-v1", "--gym.state=observation"], "needs a one-dimensional Box"),
    "state of the wrong length": (["--gym.env=InvertedDoublePendulum-v5"], "the system has 4 states"),
    "state map that does not import": ([f"--gym.env={ENV}", "--gym.state=no_such_module:state"], "does not import"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_gym_inputs_exit_2_with_one_line(case, tmp_path, capsys):
    args, message = BAD[case]
    (tmp_path / "cartpole.yaml").write_text(yaml.safe_dump(CARTPOLE))
    with pytest.raises(SystemExit) as info:
        main(["collect", f"--system.name={tmp_path / 'cartpole.yaml'}", *args, "--gym.samples=10",
              f"--out={tmp_path / 'd.npz'}"])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and message in err and len(err.splitlines()) == 1, err


def test_control_box_must_fit_the_action_space():
    wide = dict(CARTPOLE, controls={"lo": [-5.0], "hi": [5.0]})
    with pytest.raises(GymError, match="exceeds the env's action space"):
        collect_transitions(system_from_config(wide), GymCollectConfig(env=ENV, samples=10))
    with pytest.raises(GymError, match="unknown|not found|doesn't exist"):
        make_env("NoSuchRobot-v9")


# ---- the wrapper -------------------------------------------------------------------------------------
def test_wrapper_filters_actions_in_a_real_env(cartpole_value):
    env = SafetyFilterWrapper(gymnasium.make(ENV), cartpole_value)
    f = env.safety_filter
    assert f.outside == "safe"  # the wrapper's default: never the agent's action unchecked
    reference = SafetyFilter.from_checkpoint(cartpole_value, outside="safe")
    state = EnvState(env.env, "auto", 4)
    seen = set()
    for episode in range(6):
        env.reset(seed=episode)
        for _ in range(25):
            x = state.read(None)
            nominal = np.array([3.0 if episode % 2 else -3.0], np.float32)  # bang: push the pole over
            d = reference.decide(x, nominal.astype(np.float64))
            _, _, terminated, _, info = env.step(nominal)
            applied = env.unwrapped.data.ctrl.copy()
            assert set(info["safety"]) == {"value", "intervened", "outside"}
            assert info["safety"]["value"] == pytest.approx(float(d.value), abs=1e-12)
            assert info["safety"]["intervened"] == bool(d.intervened)
            expected = np.asarray(d.control) if d.intervened else nominal
            np.testing.assert_allclose(applied, expected, rtol=0, atol=1e-6)
            seen.add(bool(d.intervened))
            if terminated:
                break
    assert seen == {True, False}  # it both passed and replaced actions
    with pytest.raises(TypeError, match="already built"):
        SafetyFilterWrapper(gymnasium.make(ENV), reference, threshold=0.1)
    with pytest.raises(GymError, match="Box"):
        SafetyFilterWrapper(gymnasium.make("CartPole-v1"), reference)


# ---- closed-loop evaluation ----------------------------------------------------------------------------
def _replay_unfiltered(env_id: str, starts: np.ndarray, steps: int, failure) -> list[float | None]:
    """Zero-action episodes replayed by hand: the time of the first failing state, or None."""
    env = gymnasium.make(env_id)
    out = []
    for x0 in starts:
        env.reset(seed=0)
        env.unwrapped.set_state(x0[:2], x0[2:])
        t = None
        for k in range(steps):
            _, _, terminated, _, _ = env.step(np.zeros(1, np.float32))
            d = env.unwrapped.data
            x = np.concatenate([d.qpos, d.qvel])
            if terminated or failure(x[None])[0] < 0:
                t = (k + 1) * env.unwrapped.dt
                break
        out.append(t)
    return out


def test_evaluate_runs_on_a_real_env_and_its_metrics_replay(cartpole_value, tmp_path):
    out = tmp_path / "eval" / "metrics.json"
    main(["evaluate", f"--checkpoint={cartpole_value}", f"--gym.env={ENV}", "--policy=zero", "--episodes=6",
          "--steps=40", "--start=inside", "--seed=1", f"--out={out}"])
    metrics = json.loads(out.read_text())
    assert out.with_suffix(".png").stat().st_size > 10_000
    f = SafetyFilter.from_checkpoint(cartpole_value, outside="safe")
    system = rebuild_system(f.value_function.system)  # the declared cart-pole, from the checkpoint alone
    starts = inside_starts(f, 6, np.random.default_rng(1))
    times = _replay_unfiltered(ENV, starts, 40, lambda x: system.failure_np(x)[0])
    u = metrics["unfiltered"]
    assert u["failures"] == sum(t is not None for t in times)
    assert u["times_to_failure"] == pytest.approx([t for t in times if t is not None])
    assert u["intervention_rate"] == 0 and metrics["filtered"]["intervention_rate"] > 0
    # The filtered episodes, replayed through the wrapper: the same failures and interventions.
    env = SafetyFilterWrapper(gymnasium.make(ENV), cartpole_value)
    failures = interventions = 0
    for x0 in starts:
        env.reset(seed=0)
        env.unwrapped.set_state(x0[:2], x0[2:])
        for _ in range(40):
            _, _, terminated, _, info = env.step(np.zeros(1, np.float32))
            interventions += info["safety"]["intervened"]
            d = env.unwrapped.data
            if terminated or system.failure_np(np.concatenate([d.qpos, d.qvel])[None])[0][0] < 0:
                failures += 1
                break
    assert metrics["filtered"]["failures"] == failures
    assert metrics["filtered"]["intervention_rate"] * metrics["filtered"]["steps"] == pytest.approx(interventions)


def test_evaluate_a_builtin_plant_without_gym(tmp_path):
    """The shipped robust pendulum value, its own plant: no failure within the value's 0.7 s horizon."""
    from pathlib import Path

    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "pendulum" / "robust_grid.npz"
    f = SafetyFilter.from_checkpoint(ckpt, outside="safe")
    plant = SystemPlant(rebuild_system(f.value_function.system), dt=0.01)
    system = plant.system
    m = compare_filtered(plant, f, lambda x: system.failure_np(x)[0], "push", episodes=20, steps=70, seed=0)
    assert m["filtered"]["failures"] == 0 and m["unfiltered"]["failures"] > 0
    assert m["settings"]["value_horizon"] == pytest.approx(0.7)
    assert (np.asarray(f.value(np.array(m["filtered"]["starts"]))) > 0).all()
    assert m["filtered"]["starts"] == m["unfiltered"]["starts"]
    env_starts = compare_filtered(plant, f, lambda x: system.failure_np(x)[0], "random", 4, 5, start="env", seed=3)
    assert env_starts["filtered"]["starts"] == env_starts["unfiltered"]["starts"]  # seeded resets: the same starts
    out = tmp_path / "pendulum.json"
    main(["evaluate", f"--checkpoint={ckpt}", "--policy=random", "--episodes=3", "--steps=20", f"--out={out}"])
    assert json.loads(out.read_text())["plant"] == "inverted_pendulum (own dynamics)"


def test_evaluate_refuses_a_declared_system_without_an_env(cartpole_value, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["evaluate", f"--checkpoint={cartpole_value}", "--episodes=2", "--steps=5", f"--out={tmp_path / 'm.json'}"])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and "--gym.env" in err and len(err.splitlines()) == 1
    with pytest.raises(SystemExit):
        main(["evaluate", f"--checkpoint={cartpole_value}", f"--gym.env={ENV}", "--policy=no_such_module:policy",
              "--episodes=2", "--steps=5", f"--out={tmp_path / 'm.json'}"])
    assert "does not import" in capsys.readouterr().err


def test_the_core_never_imports_gymnasium(monkeypatch):
    import subprocess
    import sys

    code = ("import sys\nimport robustreach.commands.collect, robustreach.commands.evaluate, robustreach.filter, "
            "robustreach.systems, robustreach.evaluate.closed_loop, robustreach.gym\n"
            "from robustreach.gym import GymCollectConfig\nassert 'gymnasium' not in sys.modules, 'imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # as if the gym extra were not installed
    with pytest.raises(GymError, match=r"pip install 'robustreach\[gym\]'"):
        make_env(ENV)
