"""Uncertainty bounds: conformal coverage, the partial-game transform, the coverage report."""
import torch

from robustreach.data import RolloutConfig, collect_rollouts
from robustreach.hamiltonian import robust_hamiltonian
from robustreach.systems import InvertedPendulum
from robustreach.uncertainty import (conformal_bounds, conformal_quantile, coverage_report, ensemble_bounds,
                                     mean_dynamics, partial_game, system_model)


class PerturbedPendulum:
    """A stand-in ensemble: the true pendulum plus a state-dependent error and spread."""

    def __init__(self, s: InvertedPendulum):
        self.s = s

    def nominal(self, x):
        f1, f2 = self.s.f1(x), self.s.f2(x)
        return f1 + 0.3 * torch.sin(3 * x) * x[:, 1:2].abs() ** 0.5, f2 * (1 + 0.1 * torch.cos(x[:, :1, None]))

    def std(self, x):
        f2 = self.s.f2(x)
        return 0.05 + 0.02 * x.abs(), (0.1 + 0.4 * (x[:, :1, None] > 0)) * f2.abs()


def test_conformal_bounds_cover_95_percent_of_fresh_samples():
    s = InvertedPendulum()
    ens = PerturbedPendulum(s)
    g = torch.Generator().manual_seed(0)
    fresh = s.domain.sample(20_000, g)
    f1bar, f2bar = ens.nominal(fresh)
    cover1, cover2 = [], []
    for _ in range(30):
        model = conformal_bounds(ens, s, s.domain.sample(500, g), coverage=0.95)
        f = model.fields(fresh)
        cover1.append(((f1bar - s.f1(fresh)).abs() <= f.D1).float().mean(0))
        cover2.append(((f2bar - s.f2(fresh)).abs() <= f.D2).float().mean(0).flatten())
        assert torch.all(f.D1 == f.D1[0])  # state-independent
    c1, c2 = torch.stack(cover1).mean(0), torch.stack(cover2).mean(0)
    # Expected coverage is ceil(501 * 0.95) / 501 = 0.9501; 3 standard errors of the 30-run mean is ~0.006.
    assert torch.all(c1[1:] >= 0.944) and torch.all(c2[1:] >= 0.944), (c1, c2)
    assert torch.all(c1[1:] <= 0.965), "bounds much wider than 95% are not the conformal quantile"


def test_conformal_quantile_finite_sample_rank_and_too_few_samples():
    scores = torch.arange(1.0, 20.0).unsqueeze(1)  # n = 19: rank ceil(20 * 0.9) = 18
    assert float(conformal_quantile(scores, 0.9)) == 18.0
    assert torch.isinf(conformal_quantile(scores[:5], 0.95)).all()


def test_partial_game_folds_d2_into_d1_and_is_more_conservative():
    s = InvertedPendulum()
    ours = ensemble_bounds(PerturbedPendulum(s), s.controls, s.domain, 3.0, 3.0)
    partial = partial_game(ours)
    x = s.domain.sample(1000, torch.Generator().manual_seed(1))
    fo, fp = ours.fields(x), partial.fields(x)
    torch.testing.assert_close(fp.D1, fo.D1 + 0.25 * fo.D2[..., 0])
    assert torch.all(fp.D2 == 0)
    p = torch.randn(1000, 2)
    lo, hi = s.controls.tensors()
    H_ours = robust_hamiltonian(p, fo.f1, fo.f2, fo.D1, fo.D2, lo, hi).H
    H_partial = robust_hamiltonian(p, fp.f1, fp.f2, fp.D1, fp.D2, lo, hi).H
    H_mean = mean_dynamics(PerturbedPendulum(s), s.controls, s.domain).fields(x).game(p, s.controls).H
    assert torch.all(H_partial <= H_ours + 1e-5) and torch.all(H_ours <= H_mean + 1e-5)
    assert (H_partial < H_ours - 1e-3).any()  # strictly more conservative somewhere


def test_coverage_report_of_true_model_is_complete_and_of_wrong_model_is_not():
    s = InvertedPendulum()
    data = collect_rollouts(s, RolloutConfig(num_samples=400))
    truth = coverage_report(system_model(s), data)
    assert truth.per_component == [1.0, 1.0] and truth.all_components == 1.0
    wrong = coverage_report(mean_dynamics(PerturbedPendulum(s), s.controls, s.domain), data)
    assert wrong.all_components < 0.5
    assert "coverage" in str(wrong)


def test_fields_with_input_dims_equal_the_full_evaluation_and_run_once_per_distinct_key():
    from robustreach.grid import Grid
    from robustreach.systems import make_system
    from robustreach.uncertainty.model import ModelFields, UncertainModel

    vehicle = make_system("payload_turtlebot")
    seen = []

    def fields_fn(x):  # depends on theta and omega only, like the vehicle's ensemble
        seen.append(x.shape[0])
        f1 = torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2]), x[:, 3], -x[:, 3] ** 2], -1)
        f2 = (1 + x[:, 3:4] ** 2).expand(-1, 4).unsqueeze(-1)
        return ModelFields(f1, f2, f1.abs(), f2 / 2)

    x = Grid.from_domain(vehicle.domain, [7, 5, 6, 5]).points()
    full = UncertainModel(fields_fn, vehicle.controls, vehicle.domain).fields(x)
    keyed = UncertainModel(fields_fn, vehicle.controls, vehicle.domain, input_dims=(2, 3))
    seen.clear()
    fast = keyed.fields(x)
    assert seen == [6 * 5]
    for k in ("f1", "f2", "D1", "D2"):
        assert torch.equal(getattr(fast, k), getattr(full, k))
    assert keyed.with_fields(fields_fn, "copy").input_dims == (2, 3)
    seen.clear()
    keyed.fields(vehicle.domain.sample(50, torch.Generator().manual_seed(0)))  # all distinct: no dedupe
    assert seen == [50]
    import dataclasses
    seen.clear()
    plain = dataclasses.replace(keyed, dedupe=False).fields(x)  # as a table's model: every row looked up
    assert seen == [x.shape[0]] and torch.equal(plain.f1, full.f1)


def test_a_tabulated_model_looks_up_every_row_and_matches_its_source_at_the_nodes():
    from robustreach.neural.fields import tabulated_model
    from robustreach.systems import make_system
    from robustreach.uncertainty.model import ModelFields, UncertainModel

    vehicle = make_system("payload_turtlebot")

    def fields_fn(x):
        f1 = torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2]), x[:, 3], -x[:, 3]], -1)
        return ModelFields(f1, torch.ones(x.shape[0], 4, 1), f1.abs(), torch.ones(x.shape[0], 4, 1))

    source = UncertainModel(fields_fn, vehicle.controls, vehicle.domain, input_dims=(2, 3))
    table = tabulated_model(source, resolution=41)
    assert source.dedupe and not table.dedupe and table.input_dims == (2, 3)
    x = vehicle.domain.sample(500, torch.Generator().manual_seed(1))
    assert torch.allclose(table.fields(x).f1, source.fields(x).f1, atol=0.02)


class DeclaredPendulum(InvertedPendulum):
    """A stand-in declared system: dynamics unknown, row 0 declared exact (``d theta / dt = thetadot``)."""

    known_dynamics = False

    def __post_init__(self):
        super().__post_init__()
        self.name = "declared_pendulum"

    def kinematic_rows(self):
        return {0: 1}


class StandInEnsemble(PerturbedPendulum):
    """PerturbedPendulum with the ensemble's size attributes, for build_uncertain_model."""

    state_dim, control_dim = 2, 1


def test_every_learned_kind_imposes_the_declared_kinematic_rows_exactly():
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model, learned_kinds

    plain, declared, ens = InvertedPendulum(), DeclaredPendulum(), StandInEnsemble(InvertedPendulum())
    cal = collect_rollouts(plain, RolloutConfig(num_samples=400, seed=3))
    path = "/dev/null"  # never read: the stand-in ensemble is passed in
    x = plain.domain.sample(500, torch.Generator().manual_seed(4))
    kinds = [k for k in learned_kinds() if k != "conformal"]
    assert {"ours", "mean", "partial", "calibrated"} <= set(kinds)
    for kind in kinds:
        if kind == "calibrated":
            from robustreach.uncertainty import calibrated_bounds
            a, b = calibrated_bounds(ens, plain, cal, 0.9), calibrated_bounds(ens, declared, cal, 0.9)
            assert b.info["calibration"]["rows"] == [1] and b.info["calibration"]["kappa"][0] is None
        else:
            cfg = BoundsConfig(kind=kind, ensemble=path)
            a, b = build_uncertain_model(plain, cfg, ens), build_uncertain_model(declared, cfg, ens)
        fa, fb = a.fields(x), b.fields(x)
        assert torch.equal(fb.f1[:, 0], x[:, 1]) and torch.all(fb.f2[:, 0] == 0)
        assert torch.all(fb.D1[:, 0] == 0) and torch.all(fb.D2[:, 0] == 0)
        for k in ("f1", "f2", "D1", "D2"):  # the learned row is the kind's own
            assert torch.equal(getattr(fb, k)[:, 1], getattr(fa, k)[:, 1]), (kind, k)
        assert b.info["kinematic_rows"] == {"0": 1}
    # The coverage report does not count a declared-exact row in the joint share.
    rep = coverage_report(build_uncertain_model(declared, BoundsConfig(kind="ours", ensemble=path), ens), cal)
    assert rep.exact_rows == (0,) and rep.all_components == rep.per_component[1]


def test_truth_and_conformal_refuse_a_system_without_known_dynamics():
    import pytest
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    declared, ens = DeclaredPendulum(), StandInEnsemble(InvertedPendulum())
    with pytest.raises(ValueError, match="truth.*declared_pendulum.*unknown dynamics"):
        build_uncertain_model(declared, BoundsConfig(kind="truth"))
    with pytest.raises(ValueError, match="declared_pendulum.*calibrated"):
        build_uncertain_model(declared, BoundsConfig(kind="conformal", ensemble="/dev/null"), ens)


def test_registry_builds_the_paper_kinds_unchanged_and_a_new_kind_is_one_registration():
    import pytest
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model, known_kinds, register_bounds
    from robustreach.uncertainty import registry

    s, ens = InvertedPendulum(), StandInEnsemble(InvertedPendulum())
    x = s.domain.sample(300, torch.Generator().manual_seed(5))
    direct = {"ours": ensemble_bounds(ens, s.controls, s.domain, 2.0, 4.0),
              "mean": mean_dynamics(ens, s.controls, s.domain),
              "conformal": conformal_bounds(ens, s, s.domain.sample(700, torch.Generator().manual_seed(9)), 0.9),
              "partial": partial_game(ensemble_bounds(ens, s.controls, s.domain, 2.0, 4.0)), "truth": system_model(s)}
    for kind, ref in direct.items():
        cfg = BoundsConfig(kind=kind, ensemble="/dev/null", alpha=2.0, gamma=4.0, coverage=0.9,
                           calibration_samples=700, seed=9)
        got, want = build_uncertain_model(s, cfg, ens).fields(x), ref.fields(x)
        assert all(torch.equal(getattr(got, k), getattr(want, k)) for k in ("f1", "f2", "D1", "D2")), kind
    with pytest.raises(ValueError, match="unknown bounds kind 'nope'.*ours, mean, conformal, partial"):
        BoundsConfig(kind="nope")

    @register_bounds("halved_test", help="ours at half the width")
    def build_halved(system, cfg, ensemble):
        return ensemble_bounds(ensemble, system.controls, system.domain, cfg.alpha / 2, cfg.gamma / 2)

    try:
        assert "halved_test" in known_kinds()
        got = build_uncertain_model(s, BoundsConfig(kind="halved_test", ensemble="/dev/null", alpha=4.0, gamma=8.0), ens)
        assert torch.equal(got.fields(x).D1, direct["ours"].fields(x).D1)
    finally:
        registry._KINDS.pop("halved_test")


def test_coverage_table_labels_states_and_its_intervals_are_clopper_pearson():
    from scipy.stats import binom

    from robustreach.uncertainty import coverage_table, format_coverage_table
    from robustreach.uncertainty.coverage import clopper_pearson

    s, ens = InvertedPendulum(), PerturbedPendulum(InvertedPendulum())
    ours = ensemble_bounds(ens, s.controls, s.domain, 3.0, 3.0)
    sets = {"in": collect_rollouts(s, RolloutConfig(num_samples=300, seed=1)),
            "off": collect_rollouts(s, RolloutConfig(num_samples=200, seed=2, start_box_lo=[-0.3, -1.0],
                                                     start_box_hi=[0.3, 1.0], max_steps=300))}
    table = coverage_table({"ours": ours, "truth": system_model(s)}, sets)
    assert set(table) == {"in", "off"} and table["off"]["samples"] == 200
    rep = table["in"]["models"]["ours"]
    assert list(rep["per_component"]) == list(s.domain.names)
    direct = coverage_report(ours, sets["in"])
    assert rep["joint"]["coverage"] == direct.all_components
    theta = rep["per_component"][s.domain.names[0]]
    k, n = theta["covered"], 300
    assert theta["coverage"] == k / n
    lo, hi = theta["interval"]
    # Clopper-Pearson: each end is where the binomial tail beyond k has probability 2.5%.
    if k > 0:
        assert abs(binom.sf(k - 1, n, lo) - 0.025) < 1e-6
    if k < n:
        assert abs(binom.cdf(k, n, hi) - 0.025) < 1e-6
    assert clopper_pearson(n, n) == (clopper_pearson(n, n)[0], 1.0) and clopper_pearson(0, n)[0] == 0.0
    text = format_coverage_table(table)
    assert s.domain.names[1] in text and "x0" not in text and "Clopper-Pearson" in text


def test_coverage_command_reports_two_held_out_sets_for_several_kinds(tmp_path, capsys):
    import json

    from robustreach.cli import main

    s = InvertedPendulum()
    for name, seed in (("cal", 11), ("in", 12), ("off", 13)):
        collect_rollouts(s, RolloutConfig(num_samples=300, seed=seed)).save(tmp_path / f"{name}.npz")
    out = tmp_path / "coverage.json"
    main(["coverage", "--kinds", "ours,calibrated", "--model.ensemble", "checkpoints/pendulum/ensemble.ckpt",
          "--model.calibration_data", str(tmp_path / "cal.npz"), "--model.level", "0.95",
          "--data", str(tmp_path / "in.npz"), "--data-off", str(tmp_path / "off.npz"), "--out", str(out)])
    text = capsys.readouterr().out
    assert "calibrated (nominal 0.95)" in text and "thetadot" in text and "joint" in text
    table = json.loads(out.read_text())["coverage"]
    assert set(table) == {str(tmp_path / "in.npz"), str(tmp_path / "off.npz")}
    assert set(table[str(tmp_path / "in.npz")]["models"]) == {"ours", "calibrated"}
