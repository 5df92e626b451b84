"""Held rollout targets: a sample-and-hold fit's points labelled with what the held backup's strategies achieve."""
from __future__ import annotations

import pytest
import torch

from discrete_problems import keep_in, single_integrator

from robustreach.grid.discrete_boxes import candidate_controls
from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.neural.held_residual import held_backup
from robustreach.neural.held_rollout_targets import bootstrapped_held_targets, held_rollout_targets, hold_schedule
from robustreach.neural.networks import NetworkConfig, ValueNetwork
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.systems import DoubleIntegrator


def _zero_net(domain, floor=None) -> ValueNetwork:
    net = ValueNetwork(NetworkConfig("mlp", (8,)), domain, horizon=1.0, floor=floor)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    return net


def test_the_hold_schedule_is_the_backups_full_holds_then_a_shortened_last_one():
    assert hold_schedule(0.35, 0.1) == pytest.approx([0.35, 0.25, 0.15, 0.05])
    assert hold_schedule(0.3, 0.1) == pytest.approx([0.3, 0.2, 0.1])  # no empty hold from rounding
    assert hold_schedule(0.0, 0.1) == []
    with pytest.raises(ValueError):
        hold_schedule(0.3, 0.0)


def test_against_a_stronger_disturbance_the_held_strategies_lose_the_closed_form_margin_each_hold():
    # V = l at every time-to-go: the best candidate u = -sign(x) moves 0.1 back per 0.1 s hold, the gradient-sign
    # adversary 0.15 out, so each full hold adds 0.05 to |x| and the shortened last one (0.05 s) adds 0.025.
    # The outcome from every point is l at the end: 1 - |x_0| - 0.175 over the holds 0.35, 0.25, 0.15, 0.05.
    model = single_integrator()
    net = _zero_net(model.domain)
    signs = torch.tensor([1.0, -1.0]).repeat(5)[:9]  # both sides of the centre
    x0 = torch.stack([signs * torch.linspace(0.2, 0.6, 9), torch.zeros(9)], -1)
    t = held_rollout_targets(net, model, keep_in, x0, 0.35, 0.1, torch.tensor([[-1.0], [0.0], [1.0]]), 2)
    assert t.size == 4 * 9 and t.starts == 9 and torch.equal(t.x[:9], x0)
    assert torch.allclose(t.tau, torch.tensor([0.35, 0.25, 0.15, 0.05]).repeat_interleave(9))
    drift = torch.tensor([0.0, 0.05, 0.1, 0.15]).repeat_interleave(9)
    assert torch.allclose(t.x[:, 0].abs(), x0[:, 0].abs().repeat(4) + drift, atol=1e-5)
    assert torch.allclose(t.target, (1.0 - x0[:, 0].abs() - 0.175).repeat(4), atol=1e-5)
    assert torch.allclose(t.l, keep_in(t.x))


def _perturbed_problem(floor=None):
    system = DoubleIntegrator()
    model = synthetic_robust_model(system, d1=0.4, d2=0.2)

    def failure(x):
        return torch.minimum(1.0 - x[:, 0].abs(), 2.0 - x[:, 1].abs())

    torch.manual_seed(0)
    net = ValueNetwork(NetworkConfig("siren", (32, 32)), system.domain, 1.0, floor=floor)
    with torch.no_grad():  # a correction far from zero, so the strategies depend on the network
        for p in net.parameters():
            p.add_(0.3 * torch.randn(p.shape))
    return system, model, failure, net


@pytest.mark.parametrize("floor", [None, 0.3])
def test_each_held_target_is_the_outcome_of_a_fresh_held_rollout_from_its_point(floor, one_thread):
    system, model, failure, net = _perturbed_problem(floor)
    x0 = system.domain.sample(64, torch.Generator().manual_seed(1))
    cand = candidate_controls(model.controls, 5).float()
    t = held_rollout_targets(net, model, failure, x0, 0.9, 0.2, cand, 2)
    holds = 5  # 0.9, 0.7, 0.5, 0.3, 0.1
    assert t.size == 64 * holds
    target, l = t.target.view(holds, 64), failure(t.x).view(holds, 64)
    if floor is not None:
        l = l.clamp(min=-floor)
        assert (target >= -floor).all()
    assert (target <= l + 1e-6).all()  # the outcome counts the point itself
    assert (target[:-1] <= target[1:] + 1e-6).all()  # and everything after it
    assert (target < l - 1e-3).any()  # the checks above can fail: outcomes are not just l
    # The strategies are feedback on (x, tau): rolling out again from the k-th point reproduces its label.
    for k in (1, 3):
        rows = slice(64 * k, 64 * (k + 1))
        fresh = held_rollout_targets(net, model, failure, t.x[rows], 0.9 - 0.2 * k, 0.2, cand, 2)
        assert fresh.size == 64 * (holds - k)
        assert torch.allclose(fresh.target[:64], t.target[rows], atol=1e-5)


@pytest.mark.parametrize("floor", [None, 0.3])
def test_a_one_hold_bootstrapped_target_is_the_held_backup_itself(floor, one_thread):
    system, model, failure, net = _perturbed_problem(floor)
    x0 = system.domain.sample(64, torch.Generator().manual_seed(1))
    cand = candidate_controls(model.controls, 5).float()
    t = bootstrapped_held_targets(net, model, failure, x0, 0.9, 0.2, cand, 2, 1, torch.Generator().manual_seed(2))
    assert t.size == 64 and t.starts == 0 and torch.equal(t.x, x0)
    assert (t.tau > 0).all() and (t.tau <= 0.9).all() and t.tau.std() > 0.1  # every time-to-go, not one
    backup = held_backup(net, model, failure, x0, t.tau, failure(x0), 0.2, cand, 2)
    if floor is not None:  # targets are floored like the network; the backup's values are not
        backup = backup.clamp(min=-floor)
    assert torch.allclose(t.target, backup, atol=1e-5)


def test_bootstrapped_targets_over_the_whole_time_to_go_are_the_full_rollouts_outcomes(one_thread):
    # With more holds than the time-to-go has, the path ends at tau = 0, where V = l: the label is the
    # whole-horizon outcome; points at tau = 0 are not labelled.
    system, model, failure, net = _perturbed_problem()
    x0 = system.domain.sample(16, torch.Generator().manual_seed(4))
    cand = candidate_controls(model.controls, 5).float()
    t = bootstrapped_held_targets(net, model, failure, x0, 0.9, 0.2, cand, 2, 8, torch.Generator().manual_seed(5))
    assert (t.tau > 0).all()
    k = 0  # points come row by row: each start, then the rest of its own path
    for i in range(16):
        assert torch.equal(t.x[k], x0[i])
        full = held_rollout_targets(net, model, failure, t.x[k:k + 1], float(t.tau[k]), 0.2, cand, 2)
        assert full.size == len(hold_schedule(float(t.tau[k]), 0.2))
        assert torch.allclose(t.target[k:k + full.size], full.target, atol=1e-5)
        k += full.size
    assert k == t.size


def test_bootstrapped_targets_take_a_count_of_holds():
    with pytest.raises(ValueError, match="rollout_holds"):
        ValueTrainingConfig(hold=0.1, rollout_holds=-1)


def test_a_held_fit_with_rollout_targets_trains_on_them(tmp_path, one_thread):
    system = DoubleIntegrator()
    model = synthetic_robust_model(system, d1=0.2, d2=0.1)
    base = dict(network="mlp", hidden=(32, 32), steps=60, batch_points=256, pool_size=4000, lr=3e-3, hold=0.4,
                hold_controls=3, validation_interval=60, table_resolution=21, seed=0)
    kw = {"trainer_kwargs": {"default_root_dir": str(tmp_path)}}
    plain = fit_value(model, system, 2.0, ValueTrainingConfig(**base), **kw)
    supervised = fit_value(model, system, 2.0, ValueTrainingConfig(**base, rollout_weight=1.0, rollout_every=20,
                                                                    rollout_starts=64, rollout_batch=128), **kw)
    x = system.domain.sample(2000, torch.Generator().manual_seed(3))
    assert not torch.allclose(plain.value(x), supervised.value(x), atol=1e-4)
