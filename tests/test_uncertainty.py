"""Uncertainty bounds: conformal coverage, the partial-game transform, the coverage report."""
import numpy as np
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
        f1, f2 = self.s.f1(x), self.s.f2(x)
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
