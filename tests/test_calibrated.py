"""Calibrated bounds: finite-sample coverage, held-out calibration, kappa's scale, the calibration record."""
import json
import math

import numpy as np
import pytest
import torch

from robustreach.data import RolloutConfig, TransitionDataset, collect_rollouts
from robustreach.systems import InvertedPendulum
from robustreach.uncertainty import (CalibrationOverlapError, CalibrationRecord, calibrated_bounds, check_disjoint,
                                     coverage_report, held_out_data, spread_floor)
from robustreach.uncertainty.calibrated import min_calibration_samples


class SpreadEnsemble:
    """A stand-in ensemble: fixed nominal fields and state-dependent spreads scaled by ``c``."""

    def __init__(self, c: float = 1.0):
        self.c = c

    def nominal(self, x):
        f1 = torch.stack([x[:, 1], -torch.sin(x[:, 0])], -1)
        f2 = torch.stack([0.1 * torch.ones_like(x[:, 0]), 1 + 0.5 * torch.cos(x[:, 0])], -1)[..., None]
        return f1, f2

    def std(self, x):
        s1 = 0.05 + 0.1 * x.abs()
        s2 = (0.2 + 0.3 * (x[:, :1] > 0)).expand(-1, 2)[..., None].clone()
        return self.c * s1, self.c * s2


def synthetic_data(ens, system, floor, count, gen):
    """Samples whose error is ``(sigma1 + sigma2 |u| + floor) z``, ``z`` Laplace: every score is ``|z|``."""
    x, u = system.domain.sample(count, gen), system.controls.sample(count, gen)
    (f1, f2), (s1, s2) = ens.nominal(x), ens.std(x)
    scale = s1 + torch.einsum("bnm,bm->bn", s2, u.abs()) + floor
    z = -torch.log(torch.rand(count, 2, generator=gen)) * torch.sign(torch.rand(count, 2, generator=gen) - 0.5)
    xdot = f1 + torch.einsum("bnm,bm->bn", f2, u) + scale * z
    return TransitionDataset(x.numpy(), u.numpy(), xdot.numpy())


def test_calibrated_bounds_cover_at_the_exact_finite_sample_rate_over_repeated_draws():
    # n = 20, 1 - eps = 0.9: with the (n+1) correction the rank is ceil(21 * 0.9) = 19 and the expected
    # coverage of continuous scores is exactly 19/21 = 0.905; without it, rank ceil(20 * 0.9) = 18: 18/21 = 0.857.
    s, ens = InvertedPendulum(), SpreadEnsemble()
    floor = torch.tensor([0.02, 0.1])
    gen = torch.Generator().manual_seed(0)
    n, level, draws = 20, 0.9, 400
    covered = []
    for _ in range(draws):
        cal = synthetic_data(ens, s, floor, n, gen)
        model = calibrated_bounds(ens, s, cal, level, floor=floor)
        # On its own calibration samples exactly the rank-th smallest scores are inside (the rank-th on
        # the boundary, which the report's rounding tolerance counts).
        assert coverage_report(model, cal).covered == (19, 19)
        covered.append(coverage_report(model, synthetic_data(ens, s, floor, 400, gen)).per_component)
    c = torch.tensor(covered)  # (draws, 2)
    mean, se = c.mean(0), c.std(0) / math.sqrt(draws)
    expected, uncorrected = 19 / 21, 18 / 21
    assert torch.all((mean - expected).abs() <= 4 * se), (mean, se)
    assert torch.all((uncorrected - expected) < -4 * se * 2), "the test could not tell the correction from none"
    assert torch.all(mean >= level - 4 * se)  # the marginal guarantee itself


def test_joint_calibration_covers_all_components_at_once_at_the_level():
    # Each component at 1 - eps/2 = 0.95: rank ceil(41 * 0.95) = 39 of 40, coverage 39/41 each; the two
    # independent components together (39/41)^2 = 0.905 >= 0.9.
    s, ens = InvertedPendulum(), SpreadEnsemble()
    floor = torch.tensor([0.02, 0.1])
    gen = torch.Generator().manual_seed(1)
    joint = []
    for _ in range(300):
        model = calibrated_bounds(ens, s, synthetic_data(ens, s, floor, 40, gen), 0.9, joint=True, floor=floor)
        assert model.info["calibration"]["component_level"] == pytest.approx(0.95)
        joint.append(coverage_report(model, synthetic_data(ens, s, floor, 400, gen)).all_components)
    j = torch.tensor(joint)
    se = float(j.std() / math.sqrt(len(j)))
    assert abs(float(j.mean()) - (39 / 41) ** 2) <= 4 * se
    assert float(j.mean()) >= 0.9 - 4 * se


def test_kappa_scales_inversely_with_the_spreads_and_the_bounds_do_not_move():
    s = InvertedPendulum()
    floor = torch.tensor([0.02, 0.1])
    cal = synthetic_data(SpreadEnsemble(), s, floor, 500, torch.Generator().manual_seed(2))
    c = 3.7
    base = calibrated_bounds(SpreadEnsemble(), s, cal, 0.95, floor=floor)
    scaled = calibrated_bounds(SpreadEnsemble(c), s, cal, 0.95, floor=c * floor)
    k0, k1 = (torch.tensor(m.info["calibration"]["kappa"]) for m in (base, scaled))
    torch.testing.assert_close(k1, k0 / c, rtol=1e-5, atol=0)
    x = s.domain.sample(1000, torch.Generator().manual_seed(3))
    f0, f1 = base.fields(x), scaled.fields(x)
    torch.testing.assert_close(f1.D1, f0.D1, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(f1.D2, f0.D2, rtol=1e-5, atol=1e-7)
    # The default floor rule (a share of the median spread) scales with the spreads too.
    torch.testing.assert_close(spread_floor(SpreadEnsemble(c), s), c * spread_floor(SpreadEnsemble(), s), rtol=1e-5, atol=0)


def test_too_few_calibration_samples_are_refused():
    s, ens = InvertedPendulum(), SpreadEnsemble()
    cal = synthetic_data(ens, s, torch.tensor([0.02, 0.1]), 98, torch.Generator().manual_seed(4))
    assert min_calibration_samples(0.99) == 99 and math.ceil(100 * 0.99) <= 99 < math.ceil(99 * 0.99) + 1
    with pytest.raises(ValueError, match="at least 99"):
        calibrated_bounds(ens, s, cal, 0.99)


class Memoriser:
    """An ensemble that is exact at its training states and wrong away from them (an overfit net)."""

    def __init__(self, system, train_states):
        self.s, self.train = system, torch.as_tensor(train_states)

    def nominal(self, x):
        bump = 1 - torch.exp(-torch.cdist(x, self.train).min(1).values / 0.02)  # 0 on training states
        err = 0.5 * (1.2 + torch.sin(3 * x[:, 0]) * torch.cos(x[:, 1]))
        return self.s.f1(x) + (bump * err)[:, None], self.s.f2(x)

    def std(self, x):
        return 0.1 * torch.ones_like(x), torch.zeros(x.shape[0], 2, 1)


def test_calibration_split_is_held_out_from_training_and_a_leak_is_caught(tmp_path):
    from robustreach.data import TransitionDataModule

    s = InvertedPendulum()
    path = TransitionDataset.save(collect_rollouts(s, RolloutConfig(num_samples=500, seed=5)), tmp_path / "data.npz")
    ckpt = tmp_path / "ensemble.ckpt"  # what an ensemble checkpoint records of its data module
    torch.save({"datamodule_hyper_parameters": {"data": str(path), "fractions": (0.5, 0.1, 0.4), "seed": 3}}, ckpt)
    held = held_out_data(None, str(ckpt))
    dm = TransitionDataModule(path, fractions=(0.5, 0.1, 0.4), seed=3)
    assert np.array_equal(held.calibration.states, dm.calibration_set.states)
    train_rows = {tuple(r) for r in np.concatenate([dm.train_set.states, dm.train_set.controls], 1)}
    assert not any(tuple(r) in train_rows for r in np.concatenate([held.calibration.states, held.calibration.controls], 1))

    ens = Memoriser(s, dm.train_set.states)
    fresh = collect_rollouts(s, RolloutConfig(num_samples=3000, seed=6))
    model = calibrated_bounds(ens, s, held.calibration, 0.9, training=held.training,
                              training_description=held.training_description)
    assert "disjoint" in model.info["calibration"]["overlap_check"]
    assert coverage_report(model, fresh).per_component[1] >= 0.85  # nominal 0.9 (n = 200: sd of coverage ~0.02)

    # Calibrating on the training split is refused; forced through, the coverage collapses.
    with pytest.raises(CalibrationOverlapError, match="also occur in the training"):
        calibrated_bounds(ens, s, dm.train_set, 0.9, training=held.training)
    leaked = calibrated_bounds(ens, s, dm.train_set, 0.9)
    assert coverage_report(leaked, fresh).per_component[1] < 0.5
    assert check_disjoint(fresh, dm.train_set).startswith("disjoint")


def test_a_real_ensemble_checkpoint_locates_its_calibration_split(tmp_path):
    from robustreach.ensemble import fit_ensemble
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    s = InvertedPendulum()
    path = TransitionDataset.save(collect_rollouts(s, RolloutConfig(num_samples=400, seed=7)), tmp_path / "d.npz")
    _, trainer = fit_ensemble(path, {"hidden": [16], "num_members": 3},
                              dict(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                                   enable_model_summary=False, accelerator="cpu", devices=1),
                              {"fractions": [0.5, 0.2, 0.3], "seed": 1})
    trainer.save_checkpoint(tmp_path / "e.ckpt", weights_only=True)
    cfg = BoundsConfig(kind="calibrated", ensemble=str(tmp_path / "e.ckpt"), level=0.9)
    rec = build_uncertain_model(s, cfg).info["calibration"]
    assert rec["samples"] == 120 and rec["description"].startswith("calibration split of")
    assert rec["overlap_check"].startswith("disjoint from the training split")
    with pytest.raises(CalibrationOverlapError):  # the whole file holds the training split
        build_uncertain_model(s, BoundsConfig(kind="calibrated", ensemble=cfg.ensemble, calibration_data=str(path)))


def test_calibration_record_round_trips_through_model_info_and_a_grid_checkpoint(tmp_path):
    from robustreach.checkpoints import load_value
    from robustreach.grid import Grid, GridValue

    s, ens = InvertedPendulum(), SpreadEnsemble()
    cal = synthetic_data(ens, s, torch.tensor([0.02, 0.1]), 300, torch.Generator().manual_seed(8))
    model = calibrated_bounds(ens, s, cal, 0.95, description="synthetic Laplace errors")
    record = CalibrationRecord.from_dict(model.info["calibration"])
    assert record.level == 0.95 and record.samples == 300 and record.description == "synthetic Laplace errors"
    assert record.names == list(s.domain.names) and all(k > 0 for k in record.kappa)
    assert "0.95" in record.guarantee and "marginally" in record.guarantee
    assert CalibrationRecord.from_dict(json.loads(json.dumps(record.to_dict()))) == record

    grid = Grid.from_domain(s.domain, [11, 9])
    fields = model.fields(grid.points())
    value = GridValue(np.zeros(grid.shape, np.float32), grid, fields, s.describe(), s.controls, s.domain,
                      {"model": {"kind": model.name, "info": model.info}})
    loaded = load_value(value.save(tmp_path / "v.npz"))
    assert CalibrationRecord.from_dict(loaded.config["model"]["info"]["calibration"]) == record
    np.testing.assert_allclose(loaded.fields_grid["D1"].reshape(-1, 2), fields.D1.numpy(), rtol=1e-6)


def constant_error_data(ens, system, scale, count, gen):
    """Samples whose error is ``scale z`` whatever the spread: the best bound is a constant box."""
    x, u = system.domain.sample(count, gen), system.controls.sample(count, gen)
    f1, f2 = ens.nominal(x)
    z = -torch.log1p(-torch.rand(count, 2, generator=gen)) * torch.sign(torch.rand(count, 2, generator=gen) - 0.5)
    return TransitionDataset(x.numpy(), u.numpy(), (f1 + torch.einsum("bnm,bm->bn", f2, u) + scale * z).numpy())


def test_width_floor_follows_how_the_error_scales_with_the_spread():
    from robustreach.uncertainty.calibrated import FLOOR_FRACTIONS, width_floor

    from robustreach.uncertainty.bounds import conformal_quantile
    from robustreach.uncertainty.calibrated import calibration_scores, spread_scale

    s, ens = InvertedPendulum(), SpreadEnsemble()
    gen = torch.Generator().manual_seed(9)
    proportional = synthetic_data(ens, s, torch.zeros(2), 2000, gen)  # error = spread x z
    floor, chosen_prop = width_floor(ens, s, proportional, 0.9)
    # Recompute: the chosen floor is the candidate with the narrowest mean half-width on the rule's states.
    g = torch.Generator().manual_seed(0)
    x, u = s.domain.sample(4096, g), s.controls.sample(4096, g)
    spread = spread_scale(ens, x, u)
    med = spread.median(0).values
    widths = torch.stack([conformal_quantile(calibration_scores(ens, proportional, f * med), 0.9) * (spread + f * med).mean(0)
                          for f in FLOOR_FRACTIONS])
    assert chosen_prop.tolist() == pytest.approx([FLOOR_FRACTIONS[i] for i in widths.argmin(0)])
    torch.testing.assert_close(floor, torch.tensor([FLOOR_FRACTIONS[i] for i in widths.argmin(0)]) * med)
    # An error that ignores the spread is best bounded by a (near-)constant box: a large floor;
    # one that follows the spread takes a smaller floor (marginal coverage still favours some floor).
    _, chosen_const = width_floor(ens, s, constant_error_data(ens, s, 0.3, 2000, gen), 0.9)
    assert torch.all(chosen_const >= 3.0), chosen_const  # beyond 3 x the median spread the box is ~constant
    assert torch.all(chosen_prop < chosen_const), (chosen_prop, chosen_const)


def test_width_rule_takes_kappa_on_the_samples_it_did_not_tune_on():
    from robustreach.uncertainty.bounds import conformal_quantile
    from robustreach.uncertainty.calibrated import calibration_scores

    s, ens = InvertedPendulum(), SpreadEnsemble()
    cal = constant_error_data(ens, s, 0.3, 400, torch.Generator().manual_seed(10))
    model = calibrated_bounds(ens, s, cal, 0.9, floor_rule="width", floor_seed=4)
    rec = model.info["calibration"]
    assert rec["floor_rule"] == "width" and rec["tune_samples"] == 200 and rec["samples"] == 200
    assert "n = 200" in rec["guarantee"]
    rest = cal.subset(torch.randperm(400, generator=torch.Generator().manual_seed(4)).numpy()[200:])
    floor = torch.tensor(rec["floor"])
    torch.testing.assert_close(torch.tensor(rec["kappa"]),
                               conformal_quantile(calibration_scores(ens, rest, floor), 0.9), rtol=1e-6, atol=0)
    fixed = calibrated_bounds(ens, s, cal, 0.9)
    assert fixed.info["calibration"]["floor_rule"] == "fixed" and fixed.info["calibration"]["floor_fraction"] == [0.1, 0.1]
    # The constant error makes the chosen floor large, and the bound narrower on average than the fixed 0.1.
    x = s.domain.sample(2000, torch.Generator().manual_seed(11))
    assert float(model.fields(x).D1.mean()) < float(fixed.fields(x).D1.mean())


def test_width_rule_covers_at_the_finite_sample_rate_of_the_rest():
    # 40 samples, 20 to tune and 20 for kappa: rank ceil(21 * 0.9) = 19, coverage 19/21 on fresh samples.
    s, ens = InvertedPendulum(), SpreadEnsemble()
    gen = torch.Generator().manual_seed(12)
    covered = []
    for i in range(300):
        model = calibrated_bounds(ens, s, constant_error_data(ens, s, 0.3, 40, gen), 0.9, floor_rule="width", floor_seed=i)
        covered.append(coverage_report(model, constant_error_data(ens, s, 0.3, 400, gen)).per_component)
    c = torch.tensor(covered)
    mean, se = c.mean(0), c.std(0) / math.sqrt(len(c))
    assert torch.all((mean - 19 / 21).abs() <= 4 * se), (mean, se)


def test_floor_rule_is_checked():
    from robustreach.errors import ConfigError
    from robustreach.uncertainty import BoundsConfig

    s, ens = InvertedPendulum(), SpreadEnsemble()
    cal = synthetic_data(ens, s, torch.tensor([0.02, 0.1]), 150, torch.Generator().manual_seed(13))
    with pytest.raises(ValueError, match="in both the tuning part and the rest"):
        calibrated_bounds(ens, s, cal, 0.99, floor_rule="width")  # 75 + 75 < 99 each
    with pytest.raises(ValueError, match="floor rule"):
        calibrated_bounds(ens, s, cal, 0.9, floor_rule="median")
    with pytest.raises(ConfigError, match="floor_rule"):
        BoundsConfig(kind="calibrated", floor_rule="median")
