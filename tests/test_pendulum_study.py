"""The pendulum reproduction on a tiny budget: metrics.json's structure and the orderings that hold by construction."""
import json
from dataclasses import replace

import pytest

from robustreach.ensemble.config import EnsembleConfig
from robustreach.experiments.pendulum import METHODS, PendulumStudyConfig, run_pendulum_study


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("pendulum")
    base = PendulumStudyConfig()
    cfg = replace(base, grid_shape=[61, 61], accuracy="high", train_samples=200, neural=True,
                  ensemble=EnsembleConfig(hidden=[64, 64], max_epochs=40),
                  value=replace(base.value, steps=60, batch_points=512, pool_size=5000, table_resolution=31,
                                validation_interval=30, compile=False),
                  ablation_sizes=[100, 200], ablation_seeds=1, conformal_samples=500)
    result = run_pendulum_study(cfg, out, log=lambda *_: None)
    on_disk = json.loads((out / "metrics.json").read_text())
    assert (out / "safe_sets.png").stat().st_size > 10_000 and (out / "ablation.png").stat().st_size > 10_000
    return on_disk, result


def test_metrics_json_has_every_method_and_the_ablation(metrics):
    on_disk, result = metrics
    assert set(on_disk["methods"]) == {*METHODS, "ours_neural"}
    for m in on_disk["methods"].values():
        assert 0 <= m["recovered"] <= 1 and 0 <= m["false_safe"] <= 1
        assert m["contained"] == (m["false_safe"] == 0)
    assert [(r["M"], r["seed"]) for r in on_disk["ablation"]] == [(100, 0), (200, 0)]
    assert on_disk["ablation"][1]["ours"]["recovered"] == on_disk["methods"]["ours"]["recovered"]


def test_orderings_that_hold_by_construction(metrics):
    on_disk, _ = metrics
    for row in [on_disk["methods"], *on_disk["ablation"]]:
        assert row["partial"]["recovered"] <= row["ours"]["recovered"] + 1e-12
        assert row["mean"]["recovered"] >= row["ours"]["recovered"] - 1e-12
