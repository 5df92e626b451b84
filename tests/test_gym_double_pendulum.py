"""The gymnasium study on MuJoCo's double pendulum (6-D, no grid): the env's profile, metrics.json's layout
(the cart-pole's), and checkpoints that carry the ensemble and the certified level, on a tiny budget."""
import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from robustreach.checkpoints import load_value  # noqa: E402
from robustreach.experiments.gym_config import GymStudyConfig  # noqa: E402
from robustreach.experiments.gym_study import run_gym_study  # noqa: E402
from robustreach.filter.discrete import DiscreteSafetyFilter  # noqa: E402
from robustreach.gym.config import GymCollectConfig  # noqa: E402
from robustreach.neural.ensemble_fields import EnsembleFields  # noqa: E402
from robustreach.systems import make_system  # noqa: E402

ENV = "InvertedDoublePendulum-v5"


def test_the_double_pendulums_profile_replaces_only_settings_left_at_their_defaults():
    cfg = GymStudyConfig(env=ENV)
    assert cfg.grid_shape == [] and cfg.holds == 20 and cfg.value.hold_controls == 5 and cfg.steps == 100
    assert cfg.ensemble.input_dims == [1, 2, 3, 4, 5]  # the nets do not see the slider's position
    kept = GymStudyConfig(env=ENV, holds=7, episodes=9)
    assert kept.holds == 7 and kept.episodes == 9 and kept.grid_shape == []
    assert replace(GymStudyConfig(), env=ENV).grid_shape == []  # what `reproduce gym --env` does
    assert GymStudyConfig().grid_shape == [31, 31, 31, 31]
    quick = cfg.quick()
    assert quick.grid_shape == [] and quick.value.batch_points == 512 and quick.episodes == 50


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("gym_dp")
    base = GymStudyConfig(env=ENV)
    cfg = replace(base, collection=GymCollectConfig(samples=1200, hold=2, run_steps=10, labels="central"),
                  calibration_samples=200, ensemble=replace(base.ensemble, hidden=[32, 32], max_epochs=6),
                  holds=2, certify_holds=4, certify_samples=64, episodes=4, steps=8,
                  value=replace(base.value, steps=20, batch_points=64, pool_size=2000, fields_from_table=False,
                                compile=False))
    metrics = run_gym_study(cfg, out, log=lambda *_: None)
    return json.loads((out / "metrics.json").read_text()), metrics, out


def test_metrics_json_has_the_cart_poles_layout_with_the_neural_rows(study):
    on_disk, _, out = study
    row = on_disk["policies"]["random"]
    assert set(row["failure_rate"]) == {"unfiltered", "ours_neural_filter", "mean_filter"}
    assert set(on_disk["safe_share"]) == {"ours_neural", "mean_neural"}
    assert set(on_disk["starts"]) == {"ours_neural_filter", "mean_filter"}
    for name in ("ours_neural", "mean_neural"):
        cert = on_disk["neural"][name]
        assert isinstance(cert["certified"], bool) and "4 holds" in cert["certificate"]
        # The certificate's starts are states of the fitted set (V > 0), so every one counts for level 0.
        assert cert["starts_above"][0] == cert["certify_starts"] <= 64 and cert["certify_proposals"] > 0
        assert 0.0 <= on_disk["safe_share"][name] <= 1.0
    for name, rate in row["failure_rate"].items():  # None only where the set had no start
        assert (rate is None) == (name != "unfiltered" and on_disk["starts"][name] == 0)
    assert (out / "sets.png").stat().st_size > 0


def test_the_checkpoints_carry_the_ensemble_the_certified_level_and_a_working_filter(study):
    on_disk, _, out = study
    system = make_system(declaration=GymStudyConfig(env=ENV).declaration())
    for file, name in (("robust_neural.ckpt", "ours_neural"), ("mean_neural.ckpt", "mean_neural")):
        value = load_value(out / file)
        assert isinstance(value.field_store, EnsembleFields)  # 6-D: the ensemble, not an 11-node table
        assert value.level == pytest.approx(on_disk["neural"][name]["level"])
        assert value.info["sample_and_hold"]["dt"] == pytest.approx(on_disk["dt"])
        filt = DiscreteSafetyFilter.from_checkpoint(out / file, system=system, dt=on_disk["dt"], outside="safe")
        x = system.domain.sample(16).numpy()
        u, acted = filt.filter(x, np.zeros((16, 1)))
        assert u.shape == (16, 1) and np.all(np.abs(u) <= 1.0) and acted.dtype == bool


def test_certification_starts_are_uniform_states_of_the_set_however_small():
    """A set of about 0.1% of the box still yields its count of starts, all inside, spread over the set."""
    from robustreach.filter.neural_hold_level import starts_in_set

    class Corner:  # V > 0 where every x_i < -edge: at edge 0.8 a corner of 0.1% of [-1, 1]^3, at 1 nowhere
        level = 0.0

        def __init__(self, edge: float) -> None:
            self.edge = edge

        def solved_box(self):
            return np.full(3, -1.0), np.full(3, 1.0)

        def value(self, x):
            return (-self.edge - x).amin(-1)

    x, drawn = starts_in_set(Corner(0.8), 500, seed=0, batch=10_000)
    assert x.shape == (500, 3) and bool((x < -0.8).all()) and drawn >= 300_000  # about 500 / 0.001
    assert float(x.min()) < -0.99 and float(x.max()) > -0.81  # spread over the whole corner, not one spot
    none, drawn = starts_in_set(Corner(1.0), 10, seed=0, batch=1_000, max_proposals=5_000)
    assert none.shape == (0, 3) and drawn == 5_000
