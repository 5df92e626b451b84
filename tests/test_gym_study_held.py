"""The cart-pole study's held neural row (``neural_hold``): the discrete-time recursion fitted by the neural
solver, its level certified with the policy reading the value at the time-to-go left."""
import json

import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from test_gym_study import tiny_gym_config  # noqa: E402

from robustreach.checkpoints import load_value  # noqa: E402
from robustreach.errors import ConfigError  # noqa: E402
from robustreach.experiments.gym_config import HELD_NEURAL_HOLDS, GymStudyConfig  # noqa: E402
from robustreach.experiments.gym_study import run_gym_study  # noqa: E402
from robustreach.neural.config import ValueTrainingConfig  # noqa: E402


def test_the_held_row_takes_the_held_recipe_unless_the_user_set_one():
    held = GymStudyConfig(neural_hold=True)
    assert held.value.rollout_holds > 0 and held.value.hold_controls == 5 and held.certify_samples == 200
    assert GymStudyConfig().value.rollout_holds == 0 and GymStudyConfig().certify_samples == 2000
    mine = ValueTrainingConfig(steps=7)
    assert GymStudyConfig(neural_hold=True, value=mine, certify_samples=9).value is mine
    assert GymStudyConfig(neural_hold=True).quick().certify_samples == 100
    # The double pendulum's own profile (no grid) is not replaced by the cart-pole's held recipe.
    dp = GymStudyConfig(env="InvertedDoublePendulum-v5", neural_hold=True)
    assert dp.value.batch_points == 512 and dp.value.rollout_holds == 0


def test_the_held_fit_keeps_its_certifiable_horizon_under_longer_grids_unless_the_user_sets_one():
    held = GymStudyConfig(neural_hold=True)
    assert held.holds == 150 and held.fit_holds == HELD_NEURAL_HOLDS == 75  # 150 holds: not certifiable (session 31)
    assert held.quick().fit_holds == 75 and GymStudyConfig(neural_hold=True, holds=20).fit_holds == 20
    assert GymStudyConfig(neural_hold=True, neural_holds=150).fit_holds == 150  # the user's choice is kept
    assert GymStudyConfig().fit_holds == 150  # the continuous-time row has no held horizon to cap
    assert GymStudyConfig(env="InvertedDoublePendulum-v5", neural_hold=True).fit_holds == 20  # no grid: its own
    with pytest.raises(ConfigError, match="neural_holds"):
        GymStudyConfig(neural_holds=-1)


def test_the_held_neural_row_is_a_held_fit_with_a_time_varying_certificate(tmp_path):
    metrics = run_gym_study(tiny_gym_config(neural_hold=True), tmp_path, log=lambda *_: None)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    record = on_disk["neural"]
    assert record["time_varying"] is True and record["holds"] == record["fit_holds"] == 3
    assert record["certificate"].endswith("the policy reading the value at the time-to-go left")
    neural = load_value(tmp_path / "robust_neural.ckpt")
    assert neural.info["sample_and_hold"]["dt"] == pytest.approx(on_disk["dt"])
    assert neural.level == pytest.approx(record["level"])
    assert neural.info["training"]["rollout_holds"] > 0
    for policy in ("random", "push"):
        assert on_disk["policies"][policy]["failure_rate"]["ours_neural_filter"] is not None or \
            on_disk["starts"]["ours_neural_filter"] == 0
    assert metrics["safe_share"]["ours_neural"] == pytest.approx(on_disk["safe_share"]["ours_neural"])
    # Every sample-and-hold set's invariance under its filter is measured; the held fit's record has its own.
    assert {"ours_grid_filter", "ours_neural_filter"} <= set(on_disk["one_step_violations"]) <= set(on_disk["starts"])
    shares = [*on_disk["one_step_violations"].values(), record["one_step_violations"]]
    assert all(v is None or 0.0 <= v <= 1.0 for v in shares)
    assert (record["one_step_violations"] is None) == (record["invariance_states"] == 0)


def test_the_held_certificates_invariance_is_read_from_either_record_layout_not_measured_again():
    from robustreach.experiments.gym_neural import certified_invariance

    held_row = {"neural": {"one_step_violations": 0.2, "invariance_states": 2000, "level": 0.1}}
    assert certified_invariance(held_row) == {"ours_neural_filter": 0.2}
    no_grid = {"neural": {"ours_neural": {"one_step_violations": 0.1, "invariance_states": 50},
                          "mean_neural": {"one_step_violations": None, "invariance_states": 0}}}
    assert certified_invariance(no_grid) == {"ours_neural_filter": 0.1}  # not measured: the study measures it
    assert certified_invariance({"neural": {"certificate": "continuous time", "level": 0.2}}) == {}
    assert certified_invariance({}) == {}
