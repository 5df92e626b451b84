"""The gymnasium sample-and-hold study on a tiny budget, on the real MuJoCo cart-pole: metrics.json's layout,
and the properties that hold by construction (recomputed from the saved checkpoints)."""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from robustreach.checkpoints import load_value  # noqa: E402
from robustreach.errors import ConfigError  # noqa: E402
from robustreach.ensemble.config import EnsembleConfig  # noqa: E402
from robustreach.experiments.gym_config import GymStudyConfig  # noqa: E402
from robustreach.experiments.gym_episodes import BatchPolicy, run_episodes  # noqa: E402
from robustreach.experiments.gym_study import FILTERS, run_gym_study  # noqa: E402
from robustreach.filter.discrete import DiscreteSafetyFilter  # noqa: E402
from robustreach.grid.discrete_value import DiscreteGridValue  # noqa: E402
from robustreach.gym.config import GymCollectConfig  # noqa: E402
from robustreach.neural.config import ValueTrainingConfig  # noqa: E402
from robustreach.systems import make_system  # noqa: E402


def tiny_gym_config(**kw) -> GymStudyConfig:
    """The cart-pole study on a budget of seconds (``kw``: further GymStudyConfig settings)."""
    base = GymStudyConfig(**kw)
    return replace(base, collection=GymCollectConfig(samples=1500, hold=2, run_steps=10, labels="central"),
                   calibration_samples=300, ensemble=EnsembleConfig(hidden=[32, 32], lr=3e-3, max_epochs=8),
                   grid_shape=[11, 11, 11, 11], holds=3, controls_per_axis=3, continuous_horizon=0.1,
                   certify_samples=16, episodes=6, steps=15,
                   value=replace(base.value, steps=20, batch_points=256, pool_size=2000, validation_interval=10,
                                 table_resolution=9, compile=False))


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("gym")
    metrics = run_gym_study(tiny_gym_config(), out, log=lambda *_: None)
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
        # Model error and a spent guarantee are told apart on the sample-and-hold filters' own boxes only.
        for key in ("uncertified_rate", "outside_box_rate"):
            assert row[key]["unfiltered"] is None and row[key]["ours_continuous_filter"] is None
            if on_disk["starts"]["ours_grid_filter"]:
                assert 0.0 <= row[key]["ours_grid_filter"] <= 1.0
    assert set(on_disk["safe_share"]) >= {"ours_grid", "mean_grid", "ours_neural", "ours_continuous"}
    # The calibrated set's checkpoint keeps its calibration record (issue 17), the one metrics.json reports.
    record = load_value(out / "calibrated_grid.npz").config["calibration"]
    assert record == on_disk["calibration"] and record["level"] == 0.99 and len(record["kappa"]) == 4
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
        # ... and each has a held control that keeps the model's worst-case next box inside (certified).
        assert (np.asarray(filt.decide(starts, filt.safe_control(starts)).certified)).all()


def test_the_neural_checkpoint_carries_the_certified_level(study):
    on_disk, _, out = study
    neural = load_value(out / "robust_neural.ckpt")
    assert neural.level == pytest.approx(on_disk["neural"]["level"])
    assert on_disk["neural"]["certificate"].startswith(f"sample-and-hold level {neural.level:.4g}")


def test_reuse_loads_the_earlier_run_and_refuses_other_settings(study):
    on_disk, _, out = study
    cfg = GymStudyConfig(**{**_config_of(on_disk), "neural": False, "reuse": True})
    assert cfg.calibration_floor_rule == "width"  # the study's default
    again = run_gym_study(cfg, out, log=lambda *_: None)
    assert again["reused"] == ["calibrated_grid.npz", "continuous_grid.npz", "ensemble.ckpt", "mean_grid.npz",
                               "robust_grid.npz"]
    # The loaded sets are the saved ones: the same shares and the same closed-loop starts.
    for name in ("ours_grid", "mean_grid", "calibrated_grid", "ours_continuous"):
        assert again["safe_share"][name] == pytest.approx(on_disk["safe_share"][name])
    assert again["start_states"]["ours_grid_filter"] == on_disk["start_states"]["ours_grid_filter"]
    with pytest.raises(ConfigError, match="holds"):
        run_gym_study(replace(cfg, holds=cfg.holds + 1), out, log=lambda *_: None)
    with pytest.raises(ConfigError, match="calibration_floor_rule"):  # the calibrated set depends on it
        run_gym_study(replace(cfg, calibration_floor_rule="fixed"), out, log=lambda *_: None)
    record = json.loads((out / "study_config.json").read_text())
    del record["calibration_floor_rule"]  # a run recorded before the setting existed ran with the fixed floor
    (out / "study_config.json").write_text(json.dumps(record))
    with pytest.raises(ConfigError, match="calibration_floor_rule"):
        run_gym_study(cfg, out, log=lambda *_: None)


def _config_of(metrics: dict) -> dict:
    """The study's config from metrics.json, nested settings rebuilt as their dataclasses."""
    cfg = dict(metrics["config"])
    cfg["collection"] = GymCollectConfig(**cfg["collection"])
    cfg["ensemble"] = EnsembleConfig(**cfg["ensemble"])
    cfg["value"] = ValueTrainingConfig(**cfg["value"])
    return cfg


def test_closed_loop_checks_count_the_env_steps_outside_the_model_boxes(study):
    """With velocities the model says never change (no uncertainty) every real step leaves its box; with
    huge uncertainty none does."""
    _, _, out = study
    ours = load_value(out / "robust_grid.npz")
    system = make_system(declaration=GymStudyConfig().declaration())
    fail = lambda x: system.failure_np(np.asarray(x, np.float64))[0]  # noqa: E731
    starts = np.array([[0.0, 0.02, 0.3, -0.5], [0.1, -0.03, -0.2, 0.4], [-0.2, 0.0, 0.5, 0.2]])
    counted = {}
    for name, scale in (("frozen", 0.0), ("wide", 1e3)):
        fields = {k: a.copy() for k, a in ours.fields_grid_flat().items()}
        fields["D1"][:, 2:], fields["D2"][:, 2:] = scale, scale
        if name == "frozen":
            fields["f1"][:, 2:], fields["f2"][:, 2:] = 0.0, 0.0
        value = DiscreteGridValue(ours.value_grid, ours.grid, fields, ours.system, ours.controls, ours.domain,
                                  dt=ours.dt, candidates=ours.candidates, substeps=ours.substeps,
                                  edge_value=ours.edge_value)
        checks: dict = {}
        eps = run_episodes(GymStudyConfig().env, {}, 4, BatchPolicy("random", value, [[0, i] for i in range(3)]),
                           fail, 6, starts, [0, 1, 2], DiscreteSafetyFilter(value, outside="safe"), checks=checks)
        assert checks["steps"] == sum(e.steps for e in eps) > 0
        assert 0 <= checks["uncertified"] <= checks["steps"]
        counted[name] = checks["outside_box"] / checks["steps"]
    assert counted == {"frozen": 1.0, "wide": 0.0}


SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "inverted_pendulum_v5"


def test_the_shipped_checkpoints_are_the_full_run_that_their_metrics_describe():
    metrics = json.loads((SHIPPED / "study_metrics.json").read_text())
    assert metrics["config"]["episodes"] >= 200 and metrics["env"] == "InvertedPendulum-v5"
    system = make_system(declaration=GymStudyConfig().declaration())
    ours = DiscreteSafetyFilter.from_checkpoint(SHIPPED / "robust_grid.npz", system=system)
    mean = load_value(SHIPPED / "mean_grid.npz")
    assert ours.dt == pytest.approx(metrics["dt"]) and ours.value_function.steps == metrics["config"]["holds"]
    assert list(ours.value_function.grid.shape) == metrics["config"]["grid_shape"]
    inside = ours.value_function.value_grid > 0
    assert float(inside.mean()) == pytest.approx(metrics["safe_share"]["ours_grid"])
    assert not (inside & ~(mean.value_grid > 0)).any()  # bounds only shrink the set
    starts = np.asarray(metrics["start_states"]["ours_grid_filter"])
    assert len(starts) == metrics["starts"]["ours_grid_filter"] and (np.asarray(ours.value(starts)) > 0).all()
    for row in metrics["policies"].values():  # every rate is failures over the episodes that ran
        assert row["failure_rate"]["ours_grid_filter"] * len(starts) == pytest.approx(row["failures"]["ours_grid_filter"])


def test_a_declaration_file_is_a_study_system_and_misfits_stop_before_any_data(tmp_path, monkeypatch):
    """``--study.system cartpole.yaml`` reads the file; a grid of the wrong dimension, or an env whose state
    cannot be set (the study starts episodes through set_state), is refused before collection starts."""
    import yaml

    from robustreach.experiments.gym_config import DECLARATIONS

    path = tmp_path / "cart.yaml"
    path.write_text(yaml.safe_dump(DECLARATIONS["InvertedPendulum-v5"]))
    cfg = GymStudyConfig(system=str(path))
    import robustreach.experiments.gym_study as study_module

    def no_collection(*args, **kwargs):
        raise AssertionError("data was collected before the checks")

    monkeypatch.setattr(study_module, "collect_transitions", no_collection)
    from_file = make_system(declaration=cfg.declaration()).describe()
    assert from_file == make_system(declaration=DECLARATIONS["InvertedPendulum-v5"]).describe() | {"name": from_file["name"]}
    with pytest.raises(ValueError, match="has 2 dimensions; the system .* has 4 states"):
        run_gym_study(replace(cfg, grid_shape=[11, 11]), tmp_path / "out")
    pendulum = {"states": [{"name": "theta", "lo": -3.14159, "hi": 3.14159, "periodic": True},
                           {"name": "thetadot", "lo": -8.0, "hi": 8.0, "derivative_of": "theta"}],
                "controls": {"lo": [-2.0], "hi": [2.0]}, "keep_in": [{"state": "theta", "abs_le": 1.0}]}
    with pytest.raises(ValueError, match="set_state"):
        run_gym_study(GymStudyConfig(env="Pendulum-v1", system=pendulum, grid_shape=[11, 11],
                                     collection=GymCollectConfig(state="observation")), tmp_path / "out2")
    assert not (tmp_path / "out" / "study_config.json").exists()
