"""Stress policies and the stress check of a gym study's filters, on the real MuJoCo cart-pole and the shipped grid."""
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from robustreach.errors import ConfigError  # noqa: E402
from robustreach.experiments.gym_config import GymStudyConfig  # noqa: E402
from robustreach.experiments.gym_episodes import SQUARE_STEPS, BatchPolicy  # noqa: E402
from robustreach.experiments.gym_stress import stress_filters  # noqa: E402
from robustreach.filter.loading import load_filter  # noqa: E402
from robustreach.systems import make_system  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "inverted_pendulum_v5" / "robust_grid.npz"


@pytest.fixture(scope="module")
def shipped():
    system = make_system(declaration=GymStudyConfig().declaration())
    return system, load_filter(SHIPPED, system=system, outside="safe")


def test_square_switches_bounds_every_half_period_each_episode_at_its_own_phase_and_extremes_hold_a_bound(shipped):
    _, filt = shipped
    value = filt.value_function
    lo, hi = float(value.controls.lo[0]), float(value.controls.hi[0])
    square = BatchPolicy("square", value, [[0, 0], [0, 1]])
    x = np.zeros((2, 4))
    seen = np.stack([square(np.array([0, 1]), x)[:, 0] for _ in range(2 * SQUARE_STEPS)])
    expect = np.array([[hi if (k + e) // SQUARE_STEPS % 2 == 0 else lo for e in (0, 1)] for k in range(2 * SQUARE_STEPS)])
    np.testing.assert_array_equal(seen, expect)
    assert (seen[:, 0] == hi).sum() == SQUARE_STEPS  # half the period at each bound
    # an episode's clock runs only when it is asked: episode 1 alone moves on, episode 0 stays
    square(np.array([1]), x[:1])
    assert square.calls.tolist() == [2 * SQUARE_STEPS, 2 * SQUARE_STEPS + 1]
    for spec, bound in (("upper", hi), ("lower", lo)):
        assert np.all(BatchPolicy(spec, value, [[0, 0]] * 3)(np.arange(3), np.zeros((3, 4))) == bound)
    with pytest.raises(ConfigError, match="policies"):
        BatchPolicy("sideways", value, [[0, 0]])


def test_the_shipped_grid_filter_keeps_the_cart_pole_up_where_the_bound_policy_alone_drops_it(shipped):
    system, filt = shipped
    fail = lambda x: system.failure_np(np.asarray(x, np.float64))[0]  # noqa: E731
    out = stress_filters("InvertedPendulum-v5", {}, 4, {"ours": filt}, fail, ["upper"], episodes=3, steps=40, seed=1)
    row = out["ours"]["upper"]
    assert out["ours"]["starts"] == 3
    assert row["unfiltered"] == 3          # a held bound topples the pole within 1.6 s from every start
    assert row["filtered"] == 0            # the certified filter does not let it
    assert row["uncertified_rate"] == 0.0  # and never runs out of certified holds on these steps
    assert 0.0 < row["intervention_rate"] <= 1.0
    assert row["outside_box_rate"] is not None and 0.0 <= row["outside_box_rate"] <= 1.0
    with pytest.raises(ValueError, match="positive"):
        stress_filters("InvertedPendulum-v5", {}, 4, {"ours": filt}, fail, ["upper"], episodes=0, steps=40)
