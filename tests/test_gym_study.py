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
from robustreach.experiments.gym_study import FILTERS, run_gym_study  # noqa: E402
from robustreach.filter.discrete import DiscreteSafetyFilter  # noqa: E402
from robustreach.gym.config import GymCollectConfig  # noqa: E402


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("gym")
    base = GymStudyConfig()
    cfg = replace(base, collection=GymCollectConfig(samples=1500, hold=2, run_steps=10, labels="central"),
                  calibration_samples=300, ensemble=EnsembleConfig(hidden=[32, 32], lr=3e-3, max_epochs=8),
                  grid_shape=[11, 11, 11, 11], holds=3, controls_per_axis=3, continuous_horizon=0.1,
                  certify_samples=16, episodes=6, steps=15,
                  value=replace(base.value, steps=20, batch_points=256, pool_size=2000, validation_interval=10,
                                table_resolution=9, compile=False))
    metrics = run_gym_study(cfg, out, log=lambda *_: None)
    return json.loads((out / "metrics.json").read_text()), metrics, out


def test_metrics_json_has_the_issue_layout(study):
    on_disk, _, out = study
    assert on_disk["data"]["labels"] == "central difference over 2 dt"
    for policy in ("random", "push"):
        row = on_disk["policies"][policy]
        assert set(row["failure_rate"]) == {"unfiltered", *FILTERS}
        rates = [r for r in row["failure_rate"].values() if r is not None]
        assert rates and all(0.0 <= r <= 1.0 for r in rates)
        assert row["intervention_rate"]["unfiltered"] is None
        for name, rate in row["failure_rate"].items():  # a rate is failures over the episodes that ran
            if rate is not None:
                runs = on_disk["starts"][on_disk["unfiltered_starts_from"] if name == "unfiltered" else name]
                assert rate * runs == pytest.approx(row["failures"][name])
    assert set(on_disk["safe_share"]) >= {"ours_grid", "mean_grid", "ours_neural", "ours_continuous"}
    for name in ("robust_grid.npz", "mean_grid.npz", "calibrated_grid.npz", "continuous_grid.npz",
                 "robust_neural.ckpt", "sets.png"):
        assert (out / name).exists(), name


def test_saved_discrete_values_recompute_the_reported_shares_starts_and_hold(study):
    on_disk, _, out = study
    ours, mean = load_value(out / "robust_grid.npz"), load_value(out / "mean_grid.npz")
    assert ours.dt == pytest.approx(on_disk["dt"]) and ours.steps == 3
    # Bounds only shrink the set: ours is inside mean dynamics' (same ensemble, same solver).
    assert not ((ours.value_grid > 0) & ~(mean.value_grid > 0)).any()
    nodes = ours.grid.points().numpy()
    assert on_disk["safe_share"]["ours_grid"] == pytest.approx(float((ours.value_np(nodes) > 0).mean()))
    # Every closed-loop start of our filter lies inside the saved set, as the filter loaded from the file sees it.
    starts = np.asarray(on_disk["start_states"]["ours_grid_filter"])
    assert len(starts) == on_disk["starts"]["ours_grid_filter"]
    if len(starts):
        filt = DiscreteSafetyFilter.from_checkpoint(out / "robust_grid.npz")
        assert (np.asarray(filt.value(starts)) > filt.level).all()


def test_the_neural_checkpoint_carries_the_certified_level(study):
    on_disk, _, out = study
    neural = load_value(out / "robust_neural.ckpt")
    assert neural.level == pytest.approx(on_disk["neural"]["level"])
    assert on_disk["neural"]["certificate"].startswith(f"sample-and-hold level {neural.level:.4g}")
