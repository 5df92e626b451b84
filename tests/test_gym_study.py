"""The gymnasium sample-and-hold study on a tiny budget, on the real MuJoCo cart-pole: metrics.json's layout,
and the properties that hold by construction (recomputed from the saved checkpoints)."""
import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from robustreach.checkpoints import load_value  # noqa: E402
from robustreach.ensemble.config import EnsembleConfig  # noqa: E402
from robustreach.experiments.gym_config import GymStudyConfig  # noqa: E402
from robustreach.experiments.gym_study import run_gym_study  # noqa: E402
from robustreach.gym.config import GymCollectConfig  # noqa: E402


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("gym")
    base = GymStudyConfig()
    cfg = replace(base, collection=GymCollectConfig(samples=600, run_steps=10), calibration_samples=300,
                  ensemble=EnsembleConfig(hidden=[32, 32], lr=1e-3, max_epochs=5), grid_shape=[9, 9, 9, 9],
                  holds=5, controls_per_axis=3, continuous_horizon=0.2, certify_samples=16, episodes=4, steps=20,
                  value=replace(base.value, steps=20, batch_points=256, pool_size=2000, validation_interval=10,
                                table_resolution=9, compile=False))
    metrics = run_gym_study(cfg, out, log=lambda *_: None)
    return json.loads((out / "metrics.json").read_text()), metrics, out


def test_metrics_json_has_the_issue_layout(study):
    on_disk, _, out = study
    for policy in ("random", "push"):
        row = on_disk["policies"][policy]
        assert set(row["failure_rate"]) == {"unfiltered", "mean_filter", "ours_grid_filter", "ours_neural_filter",
                                            "ours_continuous_filter", "calibrated_grid_filter"}
        for name, rate in row["failure_rate"].items():
            # A filter whose set is empty has no start inside it, and no rate; every other rate is a share.
            starts = on_disk["starts"].get(name, on_disk["starts"].get(on_disk["unfiltered_starts_from"] or "", 0))
            assert (rate is None) == (starts == 0), name
            assert rate is None or 0.0 <= rate <= 1.0
        assert row["intervention_rate"]["unfiltered"] is None
    assert set(on_disk["safe_share"]) >= {"ours_grid", "mean_grid", "ours_neural", "ours_continuous"}
    for name in ("robust_grid.npz", "mean_grid.npz", "calibrated_grid.npz", "continuous_grid.npz",
                 "robust_neural.ckpt", "sets.png"):
        assert (out / name).exists(), name
    # The filtered-vs-unfiltered episode needs a start inside our set.
    assert (out / "episode.png").exists() == (on_disk["starts"]["ours_grid_filter"] > 0)


def test_saved_discrete_values_recompute_the_reported_shares_and_keep_their_hold(study):
    on_disk, _, out = study
    ours, mean = load_value(out / "robust_grid.npz"), load_value(out / "mean_grid.npz")
    assert ours.dt == pytest.approx(on_disk["dt"]) and ours.steps == 5
    # Bounds only shrink the set: ours is inside mean dynamics' (same ensemble, same solver).
    assert not ((ours.value_grid > 0) & ~(mean.value_grid > 0)).any()
    nodes = ours.grid.points().numpy()
    assert on_disk["safe_share"]["ours_grid"] == pytest.approx(float((ours.value_np(nodes) > 0).mean()))
