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
