"""The pendulum reproduction on a tiny budget: metrics.json's structure and the orderings that hold by construction."""
import json
from pathlib import Path
from dataclasses import replace

import pytest

from robustreach.checkpoints import load_value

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
                  ablation_sizes=[100, 200], ablation_seeds=1, conformal_samples=500,
                  calibration_samples=500)
    result = run_pendulum_study(cfg, out, log=lambda *_: None)
    on_disk = json.loads((out / "metrics.json").read_text())
    on_disk["out"] = str(out)
    assert (out / "safe_sets.png").stat().st_size > 10_000 and (out / "ablation.png").stat().st_size > 10_000
    return on_disk, result


def test_metrics_json_has_every_method_and_the_ablation(metrics):
    on_disk, result = metrics
    assert set(on_disk["methods"]) == {*METHODS, "ours_neural"}
    for m in on_disk["methods"].values():
        assert 0 <= m["recovered"] <= 1 and 0 <= m["false_safe"] <= 1
    assert [(r["M"], r["seed"]) for r in on_disk["ablation"]] == [(100, 0), (200, 0)]
    assert on_disk["ablation"][1]["ours"]["recovered"] == on_disk["methods"]["ours"]["recovered"]


def test_reported_set_metrics_recompute_from_the_saved_grid_values(metrics, tmp_path_factory):
    on_disk, _ = metrics
    out = Path(on_disk["out"])
    truth = load_value(out / "truth_grid.npz").value_grid > 0
    for kind in METHODS:
        safe = load_value(out / f"{kind}_grid.npz").value_grid > 0
        m = on_disk["methods"][kind]
        assert m["recovered"] == pytest.approx((safe & truth).sum() / truth.sum())
        assert m["false_safe"] == pytest.approx((safe & ~truth).sum() / max(1, safe.sum()))
        assert m["contained"] == bool(not (safe & ~truth).any())
    # The calibrated grid checkpoint keeps its calibration record (level, kappa, n) and its numbers.
    record = load_value(out / "calibrated_grid.npz").config["calibration"]
    assert record == on_disk["methods"]["calibrated"]["calibration"]
    assert record["level"] == 0.99 and record["samples"] == 500 and len(record["kappa"]) == 2
    # B1 (no uncertainty) claims states the truth rejects at this tiny M; ours must not claim more than B1.
    ours = load_value(out / "ours_grid.npz").value_grid > 0
    mean = load_value(out / "mean_grid.npz").value_grid > 0
    assert not (ours & ~mean).any()


def test_orderings_that_hold_by_construction(metrics):
    on_disk, _ = metrics
    for row in [on_disk["methods"], *on_disk["ablation"]]:
        assert row["partial"]["recovered"] <= row["ours"]["recovered"] + 1e-12
        assert row["mean"]["recovered"] >= row["ours"]["recovered"] - 1e-12


def test_ablation_rows_report_coverage_with_intervals_and_the_multipliers(metrics):
    from robustreach.experiments.pendulum import COVERED
    from robustreach.uncertainty.coverage import clopper_pearson

    on_disk, _ = metrics
    for row in on_disk["ablation"]:
        for kind in COVERED:
            cov = row[kind]["coverage"]
            assert cov["samples"] == 5000
            for c in [*cov["per_component"].values(), cov["joint"]]:
                assert c["coverage"] == pytest.approx(c["covered"] / cov["samples"])
                assert c["interval"] == pytest.approx(list(clopper_pearson(c["covered"], cov["samples"])))
                assert c["interval"][0] <= c["coverage"] <= c["interval"][1]
            joint = cov["joint"]["covered"]
            assert joint <= min(c["covered"] for c in cov["per_component"].values())
        record = row["calibrated"]["calibration"]
        assert record["samples"] == 500 and all(k > 0 for k in record["kappa"]) and all(f > 0 for f in record["floor"])
    # The reused main-run row (M = 200, seed 0) carries the main run's calibration and coverage.
    main = on_disk["ablation"][1]
    assert main["calibrated"]["calibration"]["kappa"] == on_disk["methods"]["calibrated"]["calibration"]["kappa"]
    assert main["ours"]["coverage"]["per_component"] == \
        next(iter(on_disk["coverage"].values()))["models"]["ours"]["per_component"]
