"""The TurtleBot study's calibrated row on a tiny run: every number it records is recomputed from the
files it wrote and from re-recorded runs (the recordings are deterministic in their seeds)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from robustreach.checkpoints import load_value
from robustreach.config import SystemConfig
from robustreach.ensemble import load_ensemble
from robustreach.evaluate.metrics import compare_sets
from robustreach.experiments.common import values_on
from robustreach.experiments.turtlebot import (
    TurtleBotDataConfig,
    TurtleBotEvalConfig,
    TurtleBotStudyConfig,
    collect_trajectories,
    exit_summary,
    run_turtlebot_study,
    sample_arena_states,
)
from robustreach.experiments.turtlebot_calibrated import (
    CALIBRATION_SEED,
    EXACT_POSES,
    IN_DISTRIBUTION,
    OFF_DISTRIBUTION,
    calibrated_model,
    record_held_out,
)
from robustreach.experiments.turtlebot_figures import vehicle_loop
from robustreach.grid import Grid
from robustreach.uncertainty.heldout import overlap_count

pytestmark = pytest.mark.usefixtures("one_thread_module")


def tiny_config() -> TurtleBotStudyConfig:
    """A tiny run whose calibrated set is not empty, so that its closed loop is exercised too: without
    pose noise and process noise (with them, the tiny and the quick runs' calibrated sets are empty)."""
    cfg = TurtleBotStudyConfig()
    return replace(cfg, system=SystemConfig(name="payload_turtlebot", params={"noise_std": 0.0}),
                   data=TurtleBotDataConfig(trajectories=16, duration=2.0, state_noise_std=0.0),
                   ensemble=replace(cfg.ensemble, hidden=[32, 32], max_epochs=8, lr=3e-3), batch_size=32,
                   horizon=2.0, neural=False, certify=False, grid_shape=[13, 13, 8, 5], dubins_grid_shape=[15, 15, 12],
                   accuracy="medium", calibration_trajectories=16,
                   evaluation=TurtleBotEvalConfig(starts=12, candidates=3000, duration=2.0, figure_starts=1))


@pytest.fixture(scope="module")
def study(tmp_path_factory, one_thread_module):
    out = tmp_path_factory.mktemp("turtlebot_calibrated")
    cfg = tiny_config()
    return cfg, out, run_turtlebot_study(cfg, out, log=lambda *_: None)


def moments(ensemble, data):
    with torch.no_grad():
        f1, f2, s1, s2 = (t.double().numpy() for t in ensemble.moments(torch.as_tensor(data.states)))
    u = data.controls
    err = data.derivatives - f1 - np.einsum("bnm,bm->bn", f2, u)
    return err, s1, np.einsum("bnm,bm->bn", s2, np.abs(u))


def test_calibration_is_held_out_and_kappa_is_the_conformal_quantile(study):
    cfg, out, metrics = study
    vehicle = cfg.system.build()
    record = metrics["calibration"]
    calibration = collect_trajectories(vehicle, replace(cfg.data, trajectories=cfg.calibration_trajectories,
                                                        seed=cfg.data.seed + CALIBRATION_SEED,
                                                        label_window=cfg.calibration_label_window))
    assert cfg.calibration_label_window == 2 and cfg.data.label_window == 1  # central labels for calibration only
    training = collect_trajectories(vehicle, replace(cfg.data, label_window=cfg.calibration_label_window))
    assert overlap_count(calibration, training) == 0 and "disjoint" in record["overlap_check"]
    # Calibrating on the training runs themselves is refused, although their labels (central, at the samples)
    # differ from the training labels (forward, at the midpoints): the check labels the training runs alike.
    reused = replace(record_held_out(vehicle, cfg), calibration=training)
    with pytest.raises(ValueError, match="calibration samples also occur in the study"):
        calibrated_model(load_ensemble(out / "ensemble.ckpt"), vehicle, reused, collect_trajectories(vehicle, cfg.data), cfg)
    # The width floor rule: the floor from a seeded tuning part, kappa from the rest alone.
    assert record["floor_rule"] == "width" and record["tune_samples"] == round(0.5 * len(calibration))
    order = torch.randperm(len(calibration), generator=torch.Generator().manual_seed(0)).numpy()
    calibration = calibration.subset(order[record["tune_samples"]:])
    assert record["level"] == 0.99 and record["samples"] == len(calibration) and record["rows"] == [0, 1, 2, 3]
    err, s1, s2u = moments(load_ensemble(out / "ensemble.ckpt"), calibration)
    floor = np.asarray(record["floor"])
    scores = np.abs(err) / (s1 + s2u + floor)
    n = len(calibration)
    rank = math.ceil((n + 1) * 0.99)  # the (n + 1)-corrected conformal rank
    expected = np.sort(scores, axis=0)[rank - 1]
    np.testing.assert_allclose(record["kappa"], expected, rtol=1e-4)
    # The calibration record rides in the saved value too.
    assert load_value(out / "calibrated_grid.npz").config["calibration"]["kappa"] == record["kappa"]


def test_coverage_record_matches_the_held_out_runs(study):
    cfg, out, metrics = study
    vehicle = cfg.system.build()
    record = metrics["calibration"]
    kappa, floor = np.asarray(record["kappa"]), np.asarray(record["floor"])
    runs = record_held_out(vehicle, cfg)
    ensemble = load_ensemble(out / "ensemble.ckpt")
    for where, data in ((IN_DISTRIBUTION, runs.heldout), (OFF_DISTRIBUTION, runs.off), (EXACT_POSES, runs.exact)):
        table = metrics["bounds_coverage"][where]
        assert table["samples"] == len(data)
        err, s1, s2u = moments(ensemble, data)
        width = {"calibrated": kappa * (s1 + floor) + kappa * s2u, "ours": cfg.alpha * s1 + cfg.gamma * s2u}
        for name, w in width.items():
            rep = table["models"][name]
            inside = np.abs(err) <= w
            for j, (comp, c) in enumerate(rep["per_component"].items()):
                # float32 fields vs float64 here: a sample exactly on the boundary may fall either side
                assert abs(c["covered"] - int(inside[:, j].sum())) <= 2, (where, name, comp)
                assert c["coverage"] == c["covered"] / len(data)
                assert c["interval"][0] <= c["coverage"] <= c["interval"][1]
            assert abs(rep["joint"]["covered"] - int(inside.all(1).sum())) <= 2
            assert rep["joint"]["covered"] <= min(c["covered"] for c in rep["per_component"].values())
    # On the calibration distribution every component's interval reaches the promised level.
    for c in metrics["bounds_coverage"][IN_DISTRIBUTION]["models"]["calibrated"]["per_component"].values():
        assert c["interval"][1] >= 0.99


def test_calibrated_set_and_closed_loop_are_recomputed_from_the_saved_values(study):
    cfg, out, metrics = study
    vehicle = cfg.system.build()
    values = {k: load_value(out / f"{k.removesuffix('_grid')}_grid.npz") for k in ("calibrated", "truth", "ours_grid")}
    grid = Grid.from_domain(vehicle.domain, cfg.grid_shape)
    # Grid sets are their solver's node values (V > 0), on the same nodes as the truth's.
    safe = {k: v.value_grid > 0 for k, v in values.items()}
    for k, mask in safe.items():
        assert metrics["coverage"][k] == pytest.approx(float(mask.mean()))
    interior = np.zeros(grid.shape, dtype=bool)
    interior[1:-1, 1:-1, :, 1:-1] = True  # off the non-periodic edge planes (heading is periodic)
    for name, mask in (("versus_truth", np.ones(grid.shape, dtype=bool)), ("versus_truth_interior", interior)):
        expected = compare_sets(safe["calibrated"][mask], safe["truth"][mask]).to_dict()
        for key in ("recovered", "false_safe", "contained", "safe_share"):
            assert metrics[name]["calibrated"][key] == pytest.approx(expected[key])
    ev = cfg.evaluation
    cand = sample_arena_states(vehicle, ev.candidates, ev.start_omega, torch.Generator().manual_seed(ev.seed))
    inside = np.flatnonzero(values_on({"c": values["calibrated"]}, cand)["c"] > 0)[: ev.starts]
    assert inside.size == ev.starts  # this tiny run's calibrated set is not empty
    for entry, filtered in (("calibrated_controller", False), ("calibrated_filter", True)):
        rec = metrics["closed_loop"][entry]
        assert rec["starts"] == inside.size
        again = exit_summary(vehicle_loop(vehicle, values["calibrated"], cand[inside], ev, filtered, ev.seed + 1))
        assert rec["exits"] == again["exits"] and rec["exit_rate"] == pytest.approx(again["exit_rate"])
