"""The neural solver's sample-and-hold (discrete-time) residual, ``ValueTrainingConfig.hold > 0``.

Properties: the held step is exact for a polynomial flow; the one-hold backup of a network equal to ``l``
is the closed-form one-step robust value of a single integrator against a disturbance stronger than its
control, and it is ``l`` at zero time-to-go; a tiny held fit of the double integrator matches the grid's
discrete-time solve (the reference) better than the continuous-time safe set; the backup iterated on a
grid (its fixed point) is the double integrator's exact discrete-time kernel and holds the rigorous box solve.
"""
from __future__ import annotations

import itertools

import numpy as np
import torch
from discrete_problems import depth, exact_kernel, keep_in, single_integrator

from robustreach.grid import Grid
from robustreach.grid.discrete import DiscreteSettings, solve_discrete
from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.neural.held_residual import held_backup, held_residual, held_step
from robustreach.neural.networks import NetworkConfig, ValueNetwork, failure_with_gradient
from robustreach.neural.sampling import PointBatch
from robustreach.systems import DoubleIntegrator
from robustreach.systems.base import ControlBox, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel, system_model


def test_held_step_is_exact_for_the_double_integrator():
    model = system_model(DoubleIntegrator())
    x = torch.tensor([[0.3, -0.7], [-1.0, 0.4]], dtype=torch.float64)
    u = torch.tensor([[1.0], [-0.5]], dtype=torch.float64)
    h = torch.tensor([0.2, 0.05], dtype=torch.float64)
    z = held_step(model, x, u, h, substeps=1)
    exact = torch.stack([x[:, 0] + x[:, 1] * h + u[:, 0] * h * h / 2, x[:, 1] + u[:, 0] * h], -1)
    assert torch.allclose(z, exact, atol=1e-12)


def test_backup_of_the_failure_function_is_the_exact_one_hold_value():
    # With V(., tau) = l for every tau (the network's correction zeroed), one hold of 0.1 s: the best
    # candidate u = -sign(x) moves the state 0.1 back, the disturbance 0.15 out, so the exact one-step
    # value is min(l(x), l(x) - 0.05) = 0.95 - |x| wherever |x| >= 0.1; at tau = 0 the backup is l itself.
    model = single_integrator()
    net = ValueNetwork(NetworkConfig("mlp", (8,)), model.domain, horizon=1.0).double()
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    x = torch.stack([torch.linspace(-0.9, 0.9, 91, dtype=torch.float64), torch.zeros(91, dtype=torch.float64)], -1)
    l = keep_in(x)
    candidates = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    one = held_backup(net, model, keep_in, x, torch.full((91,), 0.5, dtype=torch.float64), l, 0.1, candidates, 2)
    moving = x[:, 0].abs() >= 0.1 - 1e-12
    assert torch.allclose(one[moving], 0.95 - x[moving, 0].abs(), atol=1e-9)
    assert (one <= l + 1e-12).all()
    zero = held_backup(net, model, keep_in, x, torch.zeros(91, dtype=torch.float64), l, 0.1, candidates, 2)
    assert torch.allclose(zero, l, atol=1e-12)
    # The residual's backup reads the target network when one is given, not the trained one.
    trained = ValueNetwork(NetworkConfig("mlp", (8,)), model.domain, horizon=1.0).double()
    tau = torch.full((91,), 0.5, dtype=torch.float64)
    batch = PointBatch(x, tau, l, failure_with_gradient(keep_in, x)[1], None)
    r, v = held_residual(trained, batch, model, keep_in, 0.1, candidates, 2, target_net=net)
    assert torch.allclose(v - r, one, atol=1e-9)


def test_backup_with_two_controls_equals_the_brute_force_max_min_over_disturbance_corners():
    # x' = (I + d2) u + d1 with both uncertainties, a linear l: the gradient-sign disturbance is then the
    # exact minimum, so the backup must equal the max over candidates of the min over every corner.
    domain = StateDomain((-1.0, -1.0), (1.0, 1.0), (False, False))
    D1 = torch.tensor([0.3, 0.1], dtype=torch.float64)
    D2 = torch.tensor([[0.2, 0.1], [0.05, 0.3]], dtype=torch.float64)

    def fields(x):
        b = x.shape[0]
        return ModelFields(torch.zeros_like(x), torch.eye(2, dtype=x.dtype).expand(b, 2, 2), D1.expand(b, 2),
                           D2.expand(b, 2, 2))

    model = UncertainModel(fields, ControlBox((-1.0, -0.5), (1.0, 0.5)), domain, "two")

    def linear(x):
        return 0.5 - 0.7 * x[:, 0] + 0.4 * x[:, 1]

    net = ValueNetwork(NetworkConfig("mlp", (8,)), domain, horizon=1.0).double()
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    x = torch.tensor([[0.2, -0.3], [-0.6, 0.5], [0.0, 0.0]], dtype=torch.float64)
    candidates = torch.tensor([[a, b] for a in (-1.0, 0.0, 1.0) for b in (-0.5, 0.5)], dtype=torch.float64)
    h = 0.1
    got = held_backup(net, model, linear, x, torch.full((3,), 0.5, dtype=torch.float64), linear(x), h, candidates, 1)
    corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=6)), dtype=torch.float64)
    best = torch.full((3,), -float("inf"), dtype=torch.float64)
    for u in candidates:
        worst = torch.full((3,), float("inf"), dtype=torch.float64)
        for c in corners:
            rate = c[:2] * D1 + (torch.eye(2, dtype=torch.float64) + c[2:].reshape(2, 2) * D2) @ u
            worst = torch.minimum(worst, linear(x + h * rate))
        best = torch.maximum(best, worst)
    assert torch.allclose(got, torch.minimum(linear(x), best), atol=1e-12)


def test_backup_uses_the_floored_failure_function_of_a_floored_network():
    model = single_integrator()
    net = ValueNetwork(NetworkConfig("mlp", (8,)), model.domain, horizon=1.0, floor=0.3).double()
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    x = torch.tensor([[0.95, 0.0], [1.4, 0.0]], dtype=torch.float64)  # l = 0.05 and -0.4 (below the floor)
    l = keep_in(x)
    one = held_backup(net, model, keep_in, x, torch.zeros(2, dtype=torch.float64), l, 0.1,
                      torch.tensor([[0.0]], dtype=torch.float64), 1)
    assert torch.allclose(one, torch.tensor([0.05, -0.3], dtype=torch.float64))


def test_tiny_held_fit_of_the_double_integrator_matches_the_discrete_time_grid_solve(tmp_path):
    # Holds of 0.4 s: braking starts up to a hold late, so the discrete-time set (the grid recursion, the
    # reference) is smaller than the continuous-time one; the held fit must find the former.
    dt, holds = 0.4, 5
    system = DoubleIntegrator()
    model = system_model(system)
    grid = Grid.from_domain(system.domain, (81, 81))
    sol = solve_discrete(model, lambda x: torch.minimum(1.0 - x[:, 0].abs(), 2.0 - x[:, 1].abs()), grid,
                         DiscreteSettings(dt=dt, substeps=4, controls_per_axis=9, dtype="float64"), steps=holds,
                         device="cpu")
    reference = sol.value.reshape(-1).numpy() > 0
    points = grid.points()
    continuous = system.analytic_safe(points).numpy()
    cfg = ValueTrainingConfig(network="mlp", hidden=(64, 64), steps=600, batch_points=1024, pool_size=8000, lr=3e-3,
                              curriculum_fraction=0.5, hold=dt, hold_controls=3, validation_interval=600, seed=0)
    value = fit_value(model, system, dt * holds, cfg)
    assert value.info["sample_and_hold"]["dt"] == dt and value.info["sample_and_hold"]["holds"] == holds
    safe = value.value(points).numpy() > 0

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    assert iou(safe, reference) >= 0.93
    assert iou(safe, reference) > iou(safe, continuous) + 0.02
    # Loaded by path, a held fit gets the one-hold look-ahead filter at its own hold.
    from robustreach.filter import DiscreteSafetyFilter, load_filter

    f = load_filter(value.save(tmp_path / "held.ckpt"), outside="safe")
    assert isinstance(f, DiscreteSafetyFilter) and f.dt == dt
    # The averaged target copy runs too (a short fit: it lags, so only a looser agreement is asked).
    averaged = fit_value(model, system, dt * holds, ValueTrainingConfig(**{**cfg.to_dict(), "hold_target_decay": 0.99}))
    assert iou(averaged.value(points).numpy() > 0, reference) >= 0.85


def test_the_averaged_target_starts_from_the_weights_the_fit_starts_with():
    from robustreach.neural.fit import build_module

    model = single_integrator()
    cfg = ValueTrainingConfig(network="mlp", hidden=(8,), hold=0.1, hold_controls=3, hold_target_decay=0.9,
                              edges="extrapolate")
    module = build_module(model, keep_in, 1.0, cfg)
    assert module._target[0] is None  # made at fit start, after a resumed fit's weights are restored
    with torch.no_grad():
        next(module.net.parameters()).add_(1.0)
    module.on_fit_start()
    for a, b in zip(module._target[0].parameters(), module.net.parameters()):
        assert torch.equal(a, b) and not a.requires_grad


def test_the_held_backups_fixed_point_is_the_exact_discrete_time_kernel_of_the_double_integrator():
    # The held step is exact here, so the backup iterated on the nodes is the exact k-hold safe set up to
    # the look-ups' interpolation; the rigorous box solve lies inside it.
    from robustreach.grid.discrete_boxes import candidate_controls
    from robustreach.neural.held_fixed_point import held_fixed_point

    dt, holds = 0.2, 12
    system = DoubleIntegrator()
    model = system_model(system)
    grid = Grid.from_domain(system.domain, (61, 61))

    def failure(x):
        return torch.minimum(1.0 - x[:, 0].abs(), 2.0 - x[:, 1].abs())

    v = held_fixed_point(model, failure, grid, dt, holds, candidate_controls(model.controls, 9), substeps=2)
    A, B = np.array([[1.0, dt], [0.0, 1.0]]), np.array([dt * dt / 2, dt])
    d = depth(exact_kernel(A, B, 1.0, (1.0, 2.0), holds), grid.points(dtype=torch.float64).numpy(),
              np.asarray(grid.spacing))
    safe = v.reshape(-1).numpy() > 0
    assert safe[d > 1.0].all() and not safe[d < -1.0].any()
    boxes = solve_discrete(model, failure, grid, DiscreteSettings(dt=dt, substeps=8, controls_per_axis=9), steps=holds,
                           device="cpu").value.reshape(-1).numpy() > 0
    assert not (boxes & ~safe).any()


def test_the_held_loss_weighs_values_above_their_backup_by_the_pessimism():
    import pytest

    from robustreach.neural.fit import build_module

    model = single_integrator()
    x = model.domain.sample(400, torch.Generator().manual_seed(6))
    batch = PointBatch(x, torch.full((400,), 0.5), keep_in(x), failure_with_gradient(keep_in, x)[1], None)
    losses = {}
    for p in (0.5, 0.9):
        cfg = ValueTrainingConfig(network="mlp", hidden=(8,), hold=0.1, hold_controls=3, hold_pessimism=p,
                                  edges="extrapolate", seed=1)
        module = build_module(model, keep_in, 1.0, cfg)
        lo, hi = model.controls.tensors("cpu")
        r, _ = held_residual(module.net, batch, model, keep_in, 0.1, module._held, cfg.hold_substeps)
        r = r.detach()
        assert (r > 0).any() and (r < 0).any()  # both signs occur, so the weights are exercised
        expected = torch.where(r > 0, 2 * p, 2 * (1 - p)) * r.abs()
        losses[p] = float(module.residual_loss(batch, lo, hi))
        assert losses[p] == pytest.approx(float(expected.mean()), rel=1e-5)
    with pytest.raises(ValueError, match="hold_pessimism"):
        ValueTrainingConfig(hold=0.1, hold_pessimism=0.4)
