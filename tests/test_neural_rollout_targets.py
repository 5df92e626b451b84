"""Rollout targets: each point of a saddle rollout is labelled with the outcome of the same strategies from there."""
from __future__ import annotations

import pytest
import torch

from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.neural.networks import NetworkConfig, ValueNetwork, parts_with_gradient
from robustreach.neural.rollout_targets import later_minimum, saddle_rollout_targets
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.systems import DoubleIntegrator, InvertedPendulum
from robustreach.systems.edges import head_parts
from robustreach.systems.product import ProductSystem
from robustreach.value.product import product_model


def _problem():
    copies = [InvertedPendulum(), DoubleIntegrator(max_accel=0.6, bound=0.8)]
    models = [synthetic_robust_model(copies[0]), synthetic_robust_model(copies[1], d1=0.1, d2=0.2, grow_dim=1)]
    return ProductSystem(copies), product_model(models)


def _network(system, heads: int, floor: float | None) -> ValueNetwork:
    torch.manual_seed(0)
    net = ValueNetwork(NetworkConfig("siren", (32, 32), heads=heads), system.domain, 0.7, floor=floor)
    with torch.no_grad():  # a correction far from zero, so the strategies depend on the network
        for p in net.parameters():
            p.add_(0.3 * torch.randn(p.shape))
    return net


def test_later_minimum_is_the_minimum_over_each_rows_remainder():
    v = torch.randn(7, 13, generator=torch.Generator().manual_seed(0))
    brute = torch.stack([v[:, k:].amin(1) for k in range(v.shape[1])], 1)
    assert torch.equal(later_minimum(v), brute)


@pytest.mark.parametrize("floor", [None, 0.3])
def test_each_target_is_the_outcome_of_a_fresh_rollout_from_its_point(floor, one_thread):
    system, model = _problem()
    parts = head_parts(system.failure, system.domain)
    k = parts(system.domain.sample(1)).shape[-1]
    net = _network(system, k, floor)
    x0 = system.domain.sample(64, torch.Generator().manual_seed(1))
    tau0, steps = 0.6, 12
    dt = tau0 / steps
    t = saddle_rollout_targets(net, model, system.controls, system.failure, x0, tau0, dt, parts, part_labels=True)
    assert t.size == 64 * steps and t.starts == 64 and torch.equal(t.x[:64], x0)
    drawn = t.draw(100, torch.Generator().manual_seed(2))
    assert (drawn.tau[:50] == tau0).all()  # half of a draw is start states, at the time-to-go that is scored
    assert torch.allclose(t.tau, (tau0 - dt * torch.arange(steps)).repeat_interleave(64))
    target = t.target.view(steps, 64)
    l = system.failure(t.x).view(steps, 64)
    if floor is not None:
        l = l.clamp(min=-floor)
        assert (target >= -floor).all()
    assert (target <= l + 1e-6).all()  # the outcome counts the point itself
    assert (target[:-1] <= target[1:] + 1e-6).all()  # and everything after it: it only rises along a rollout
    assert (target < l - 1e-3).any()  # the check above can fail: outcomes are not just l
    assert torch.allclose(t.l, parts_with_gradient(parts, t.x)[0])
    # Each part's own outcome: at most that part here, rising along a rollout, and J is their minimum.
    part = t.part_target.view(steps, 64, k)
    l_parts = t.l.view(steps, 64, k) if floor is None else t.l.view(steps, 64, k).clamp(min=-floor)
    assert (part <= l_parts + 1e-6).all() and (part[:-1] <= part[1:] + 1e-6).all()
    assert torch.allclose(part.amin(-1), target, atol=1e-6)
    assert (part.amin(-1) < part.amax(-1) - 1e-2).any()  # the parts' outcomes are not all the same number
    # Strategies are feedback on (x, tau): rolling out again from the k-th point reproduces its labels.
    for j in (3, 8):
        rows = slice(64 * j, 64 * (j + 1))
        fresh = saddle_rollout_targets(net, model, system.controls, system.failure, t.x[rows], tau0 - j * dt, dt, parts,
                                       part_labels=True)
        assert fresh.size == 64 * (steps - j)
        assert torch.allclose(fresh.target[:64], t.target[rows], atol=1e-4)
        assert torch.allclose(fresh.part_target[:64], t.part_target[rows], atol=1e-4)


def test_a_fit_with_rollout_targets_trains_on_them(tmp_path, one_thread):
    system, model = _problem()
    base = dict(steps=40, batch_points=256, pool_size=4_000, hidden=(24, 24), validation_interval=40,
                table_resolution=21, sampling="boundary", residual_candidates=2048, residual_refresh_every=10,
                heads="parts", value_floor=0.3)
    kw = {"trainer_kwargs": {"default_root_dir": str(tmp_path)}}
    plain = fit_value(model, system, 0.7, ValueTrainingConfig(**base), **kw)
    rollouts = dict(rollout_weight=1.0, rollout_every=10, rollout_starts=64, rollout_batch=128)
    supervised = fit_value(model, system, 0.7, ValueTrainingConfig(**base, **rollouts), **kw)
    heads = fit_value(model, system, 0.7, ValueTrainingConfig(**base, **rollouts, rollout_head_weight=1.0), **kw)
    x = system.domain.sample(2_000, torch.Generator().manual_seed(3))
    # Same seed, same points: the values differ only through the rollout term, and then through the heads' term.
    assert not torch.allclose(plain.value(x), supervised.value(x), atol=1e-4)
    assert not torch.allclose(supervised.value(x), heads.value(x), atol=1e-4)


def test_rollout_settings_are_checked():
    with pytest.raises(ValueError, match="rollout_weight"):
        ValueTrainingConfig(rollout_weight=-1.0)
    with pytest.raises(ValueError, match="positive"):
        ValueTrainingConfig(rollout_weight=1.0, rollout_starts=0)
    with pytest.raises(ValueError, match="rollout_pessimism"):
        ValueTrainingConfig(rollout_pessimism=0.3)


@pytest.mark.parametrize("pessimism", [0.5, 0.8])
def test_the_rollout_loss_weighs_values_above_their_targets_by_the_pessimism(pessimism):
    from robustreach.neural.module import ValueModule
    from robustreach.neural.rollout_targets import RolloutTargets

    system, model = _problem()
    config = ValueTrainingConfig(hidden=(16, 16), rollout_weight=1.0, rollout_batch=4000, rollout_pessimism=pessimism)
    module = ValueModule(model, system.failure, 0.7, config)
    x = system.domain.sample(500, torch.Generator().manual_seed(4))
    tau, l = torch.full((500,), 0.5), system.failure(x).detach()
    with torch.no_grad():
        v = module.net.value(x, tau, l, clamp=False)
    offset = torch.where(torch.arange(500) % 2 == 0, 0.1, -0.3)  # half the targets below V by 0.1, half above by 0.3
    module._rollouts = RolloutTargets(x, tau, l, v - offset, starts=500)
    drawn = module._rollout_generator.get_state()
    with pytest.warns(UserWarning, match="trainer"):  # self.log outside a fit: Lightning warns and goes on
        loss = float(module.rollout_loss().detach())
    module._rollout_generator.set_state(drawn)
    pick = module._rollouts.draw(config.rollout_batch, module._rollout_generator)
    over = (pick.target < module.net.value(pick.x, pick.tau, pick.l, clamp=False).detach()).float()
    expected = (over * 2 * pessimism * 0.1 + (1 - over) * 2 * (1 - pessimism) * 0.3).mean()
    assert loss == pytest.approx(float(expected), rel=1e-4)


def test_the_head_loss_fits_each_head_to_its_part_where_it_may_attain_the_minimum():
    from robustreach.neural.module import ValueModule

    system, model = _problem()
    config = ValueTrainingConfig(hidden=(16, 16), heads="parts", rollout_weight=1.0, rollout_head_weight=1.0)
    module = ValueModule(model, system.failure, 0.7, config)
    x = system.domain.sample(300, torch.Generator().manual_seed(5))
    tau, l = torch.full((300,), 0.5), head_parts(system.failure, system.domain)(x).detach()
    with torch.no_grad():
        heads = module.net.head_values(x, tau, l)
        target, k = heads.amin(-1), heads.shape[1]
        cap = target + config.rollout_band
        value_only = float(module.rollout_error(x, tau, l, target))
        # Heads on their parts' outcomes add nothing.
        assert float(module.rollout_error(x, tau, l, target, heads)) == pytest.approx(value_only, abs=1e-7)
        # A part whose outcome lies far above J + band: its head costs only what it dips below J + band.
        far = heads.clone()
        far[:, 0] = target + 10.0
        dip = (cap - heads[:, 0]).clamp(min=0.0)
        cost = float(module.rollout_error(x, tau, l, target, far)) - value_only
        assert cost == pytest.approx(float(dip.mean()) / k, rel=1e-3, abs=1e-7) and (dip > 0).any()
        # Outcomes below J + band are fitted both ways: a head 0.05 above its part's outcome costs 0.05 there.
        shifted = heads.clone()
        shifted[:, 1] = heads[:, 1] - 0.05
        below = (shifted[:, 1] < cap).float().mean()
        cost = float(module.rollout_error(x, tau, l, target, shifted)) - value_only
        assert cost == pytest.approx(0.05 * float(below) / k, rel=1e-3) and float(below) > 0


def test_head_labels_need_heads_and_rollouts():
    with pytest.raises(ValueError, match="rollout_head_weight"):
        ValueTrainingConfig(rollout_weight=1.0, rollout_head_weight=1.0)  # one head
    with pytest.raises(ValueError, match="rollout_head_weight"):
        ValueTrainingConfig(heads="parts", rollout_head_weight=1.0)  # no rollouts
    with pytest.raises(ValueError, match="rollout_head_weight"):
        ValueTrainingConfig(heads="parts", rollout_weight=1.0, rollout_head_weight=-1.0)


def test_targets_without_marked_starts_are_drawn_from_anywhere():
    from robustreach.neural.rollout_targets import RolloutTargets

    t = RolloutTargets(torch.arange(10.0).unsqueeze(1), torch.zeros(10), torch.zeros(10), torch.zeros(10))
    drawn = t.draw(500, torch.Generator().manual_seed(0))
    assert drawn.size == 500 and set(drawn.x[:, 0].tolist()) == set(range(10))


def test_a_compiled_rollout_step_labels_as_the_eager_one(one_thread):
    from robustreach.neural.rollout_targets import saddle_step

    system, model = _problem()
    parts = head_parts(system.failure, system.domain)
    net = _network(system, parts(system.domain.sample(1)).shape[-1], 0.3)
    x0 = system.domain.sample(64, torch.Generator().manual_seed(4))
    eager = saddle_rollout_targets(net, model, system.controls, system.failure, x0, 0.5, 0.05, parts)
    step = torch.compile(saddle_step(net, model, system.controls, system.failure, parts))
    for tau0 in (0.5, 0.3):  # another time-to-go reuses the compiled step (dt is a tensor argument)
        compiled = saddle_rollout_targets(net, model, system.controls, system.failure, x0, tau0, 0.05, parts, step)
        if tau0 == 0.5:
            assert torch.allclose(compiled.x, eager.x, atol=1e-4) and torch.allclose(compiled.target, eager.target, atol=1e-4)
        assert compiled.size == 64 * round(tau0 / 0.05)


@pytest.mark.parametrize("steps,every,start", [(16000, 50, 0.0), (500, 100, 0.0), (1000, 100, 0.5), (1000, 100, 0.55),
                                               (99, 100, 0.0), (1000, 7, 0.33)])
def test_the_refresh_count_is_the_number_of_steps_that_refresh(steps, every, start):
    from robustreach.neural.module import rollout_refreshes

    cfg = ValueTrainingConfig(steps=steps, rollout_weight=1.0, rollout_every=every, rollout_from=start)
    # the module refreshes after step s (1-based) when s % every == 0 and s >= rollout_from * steps
    assert rollout_refreshes(cfg) == sum(1 for s in range(1, steps + 1) if s % every == 0 and s >= start * steps)
    assert rollout_refreshes(ValueTrainingConfig(steps=steps, rollout_every=every)) == 0
