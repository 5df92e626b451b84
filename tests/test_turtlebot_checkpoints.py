"""The shipped TurtleBot checkpoints: our certified neural filter keeps the simulated payload vehicle in the
arena, the Dubins3D filter does not (the paper's second claim, on the shipped files).

The checkpoints come from the full study run (``robustreach reproduce turtlebot --out results/turtlebot``,
then ``python scripts/make_turtlebot_checkpoints.py --from-run results/turtlebot``); the same tests over
200 starts each are part of that run's ``metrics.json``.
"""
import os
from pathlib import Path

import torch

from robustreach import SafetyFilter
from robustreach.evaluate.rollouts import rollout
from robustreach.simulation import worst_case_rollout
from robustreach.experiments.turtlebot import LiftedValue, sample_arena_states
from robustreach.systems import PayloadTurtleBot
from robustreach.checkpoints import load_value

CHECKPOINTS = Path(os.environ.get("ROBUSTREACH_TURTLEBOT_CHECKPOINTS",
                                  Path(__file__).resolve().parents[1] / "checkpoints" / "turtlebot"))
VEHICLE = PayloadTurtleBot()


def starts_inside(f: SafetyFilter, count: int, seed: int = 0) -> torch.Tensor:
    """Random arena states (yaw rate within +-0.5 rad/s) that the filter's value calls safe."""
    x = sample_arena_states(VEHICLE, 50 * count, 0.5, torch.Generator().manual_seed(seed))
    inside = x[torch.as_tensor(f.value(x.numpy()) > f.value_function.level)]
    assert len(inside) >= count, "the safe set is too small to sample from"
    return inside[:count]


def filtered_nominal(f: SafetyFilter, x0: torch.Tensor):
    """The true vehicle (process noise included) driving straight (``u = 0``) through the filter for 20 s."""
    return rollout(VEHICLE, f, x0, dt=0.05, horizon=20.0, nominal=[0.0], generator=torch.Generator().manual_seed(1))


def test_shipped_neural_value_is_certified_on_the_learned_model():
    """Recompute the certificate's claim: from fresh states above the stored level, our controller against
    the worst uncertainty of the stored (learned) model keeps the vehicle in the arena for the horizon."""
    f = SafetyFilter.from_checkpoint(CHECKPOINTS / "robust_neural.ckpt", system="payload_turtlebot")
    value = f.value_function
    assert value.level == value.info["certification"]["delta"] > 0
    x0 = starts_inside(f, 150, seed=7)
    result = worst_case_rollout(value, x0, dt=0.02, horizon=value.horizon)
    assert int(result.failed.sum()) == 0


def test_our_filter_keeps_the_true_vehicle_in_the_arena():
    f = SafetyFilter.from_checkpoint(CHECKPOINTS / "robust_neural.ckpt", system="payload_turtlebot", threshold=0.03)
    result = filtered_nominal(f, starts_inside(f, 100))
    assert result.interventions.any(), "u = 0 drives into a wall: the filter must have taken over"
    assert int(result.failed.sum()) == 0


def test_dubins_filter_lets_the_true_vehicle_leave_from_inside_its_set():
    dubins = LiftedValue(load_value(CHECKPOINTS / "dubins_grid.npz"), VEHICLE.domain)
    f = SafetyFilter(dubins, threshold=0.03)
    result = filtered_nominal(f, starts_inside(f, 100))
    assert int(result.failed.sum()) > 0
