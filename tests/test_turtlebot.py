"""The TurtleBot study's pieces on tiny problems: data, the translation-free model, Dubins lift, exit rates."""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from robustreach.evaluate.rollouts import rollout
from robustreach.experiments.turtlebot import (LiftedValue, TurtleBotDataConfig, TurtleBotEvalConfig,
                                               TurtleBotStudyConfig, closed_loop, collect_trajectories,
                                               exit_summary, pick_spread, sample_arena_states, solve_on_grid,
                                               train_ensemble)
from robustreach.grid import Grid
from robustreach.systems import Dubins3D, PayloadTurtleBot
from robustreach.uncertainty import system_model

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def dubins_value(one_thread_module):
    """A small Dubins3D safe set (the filter and lift tests share it)."""
    dubins = Dubins3D()
    cfg = TurtleBotStudyConfig(horizon=3.0, accuracy="medium")
    grid = Grid.from_domain(dubins.domain, [41, 41, 32])
    return solve_on_grid(system_model(dubins), dubins.failure, grid, dubins.describe(), cfg)


def test_runs_are_whole_and_held_and_labels_are_derivatives():
    vehicle = PayloadTurtleBot(noise_std=0.0)
    cfg = TurtleBotDataConfig(trajectories=6, duration=1.0, dt=0.05, hold_steps=4, state_noise_std=0.0)
    data = collect_trajectories(vehicle, cfg)
    assert data.meta["trajectories"] == 6
    assert len(data) == 6 * 20  # 21 poses a run give 20 differences; start_box keeps every run inside
    u = data.controls[:20, 0]
    assert np.all(u.reshape(5, 4) == u.reshape(5, 4)[:, :1])  # one set point per block of hold_steps
    assert len(np.unique(u)) == 5
    # Without noise the labels are exact differences of the simulator's Euler steps, assigned to the
    # midpoint state, so each is off by half a step of the change of what drives it (heading for the
    # positions, yaw rate for heading and yaw rate): a known O(dt) effect of the Euler simulator.
    true = vehicle.dynamics(torch.as_tensor(data.states), torch.as_tensor(data.controls)).numpy()
    err = np.abs(data.derivatives - true)
    half_step = 0.5 * cfg.dt * np.abs(true[:, 3])  # half a step's change of the yaw rate
    assert err[:, :2].max() < 0.01  # of a speed of 0.27 m/s
    assert np.all(err[:, 2] <= 1.3 * half_step + 1e-3)
    assert np.all(err[:, 3] <= 1.3 * half_step / vehicle.lag + 1e-3)
    assert np.abs(data.states[:, :2]).max() <= cfg.start_box + vehicle.speed * cfg.duration


def test_learned_model_ignores_position():
    vehicle = PayloadTurtleBot()
    data = collect_trajectories(vehicle, TurtleBotDataConfig(trajectories=8, duration=1.0))
    cfg = TurtleBotStudyConfig()
    cfg = replace(cfg, ensemble=replace(cfg.ensemble, hidden=[16, 16], max_epochs=1), batch_size=64)
    ensemble, _ = train_ensemble(data, cfg)
    x = sample_arena_states(vehicle, 32, 0.5, torch.Generator().manual_seed(0))
    moved = x.clone()
    moved[:, :2] = -moved[:, :2] + 0.3  # other positions, same heading and yaw rate
    with torch.no_grad():
        for a, b in zip(ensemble.moments(x), ensemble.moments(moved)):
            assert torch.equal(a, b)
        changed = x.clone()
        changed[:, 3] += 0.2
        assert not torch.equal(ensemble.moments(changed)[0], ensemble.moments(x)[0])


def test_dubins_value_at_a_theta_slice(dubins_value):
    v = dubins_value.value
    r = 0.25 / 1.0  # turning radius of the nominal model
    # Facing a wall closer than the turning radius fails; facing away from it (or the centre) is safe.
    facing = torch.tensor([[1.0 - 0.5 * r, 0.0, 0.0], [0.0, 1.0 - 0.5 * r, math.pi / 2]])
    away = torch.tensor([[1.0 - 0.5 * r, 0.0, math.pi], [0.0, 0.0, 0.7]])
    assert (v.value(facing) < 0).all()
    assert (v.value(away) > 0).all()
    assert dubins_value.check["set_change"] < 0.02  # 3 s suffice for this small arena to converge


def test_lifted_value_acts_on_the_leading_components(dubins_value):
    vehicle = PayloadTurtleBot()
    lifted = LiftedValue(dubins_value.value, vehicle.domain)
    x = sample_arena_states(vehicle, 64, 1.0, torch.Generator().manual_seed(1))
    other = x.clone()
    other[:, 3] = -other[:, 3]
    assert torch.allclose(lifted.value(x), dubins_value.value.value(x[:, :3]))
    assert torch.equal(lifted.value(x), lifted.value(other))  # the Dubins value knows no yaw rate
    grad = lifted.gradient(x)
    assert torch.all(grad[:, 3] == 0)
    assert torch.allclose(lifted.safe_control(x), dubins_value.value.safe_control(x[:, :3]))
    q = lifted.query_np(x.numpy())
    assert q.f2.shape == (64, 4, 1) and np.all(q.f2[:, 3] == 0)


def test_exit_rate_counts_rollouts_that_leave_the_arena():
    vehicle = PayloadTurtleBot(noise_std=0.0)
    starts = torch.tensor([[0.95, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [-0.9, 0.0, math.pi, 0.0]])
    result = rollout(vehicle, lambda x: torch.zeros(x.shape[0], 1), starts, dt=0.05, horizon=1.0)
    s = exit_summary(result)
    assert s["starts"] == 3 and s["exits"] == 2
    assert s["exit_rate"] == pytest.approx(2 / 3)
    # 0.05 m at 0.27 m/s, 0.1 m at 0.27 m/s: the mean of the two first steps past the wall
    assert 0.2 < s["mean_time_to_exit_s"] < 0.45


def test_filtered_nominal_turns_before_the_wall(dubins_value):
    vehicle = PayloadTurtleBot(noise_std=0.0)
    lifted = LiftedValue(dubins_value.value, vehicle.domain)
    ev = TurtleBotEvalConfig(duration=4.0, filter_threshold=0.05)
    start = torch.tensor([[0.2, 0.0, 0.0, 0.0]])  # heading straight at the wall 0.8 m away
    result = closed_loop(vehicle, lifted, start, ev, filtered=True, seed=0)
    iv = result.interventions[0]
    assert not iv[0] and iv.any()  # nominal at first, the safety control near the wall
    unfiltered = rollout(vehicle, lambda x: torch.zeros(x.shape[0], 1), start, dt=ev.dt, horizon=ev.duration)
    assert bool(unfiltered.failed[0])


def test_pick_spread_keeps_distance_and_order():
    pts = np.array([[0.0, 0.0], [0.1, 0.0], [1.0, 0.0], [0.0, 1.0]])
    score = np.array([1.0, 0.9, 0.5, 0.8])
    assert pick_spread(pts, score, 3, 0.3).tolist() == [0, 3, 2]


def test_arena_samples_stay_inside():
    vehicle = PayloadTurtleBot()
    x = sample_arena_states(vehicle, 1000, 0.4, torch.Generator().manual_seed(2))
    assert (vehicle.failure(x) >= 0).all()
    assert x[:, 3].abs().max() <= 0.4


def test_quick_config_is_smaller_and_yaml_matches_the_dataclass():
    from jsonargparse import ArgumentParser

    full = TurtleBotStudyConfig()
    quick = full.quick()
    assert quick.value.steps < full.value.steps and quick.ensemble.hidden[0] < full.ensemble.hidden[0]
    assert np.prod(quick.grid_shape) < np.prod(full.grid_shape)
    parser = ArgumentParser()
    parser.add_dataclass_arguments(TurtleBotStudyConfig, "study")
    parser.add_argument("--out", type=str)
    cfg = parser.instantiate_classes(parser.parse_path(str(ROOT / "configs/turtlebot/reproduce.yaml")))
    study = cfg.study
    assert study.ensemble.input_dims == [2, 3] and study.ensemble.hidden == [512, 512, 512]
    assert study == full  # the shipped YAML is the default config, spelled out
