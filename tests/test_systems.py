"""Systems: closed-form dynamics, domains, failure functions."""
import math

import pytest
import torch

from robustreach.systems import ControlBox, Dubins3D, InvertedPendulum, PayloadTurtleBot, StateDomain, make_system


def test_pendulum_control_affine_form_matches_closed_form_derivative():
    s = InvertedPendulum()
    g = torch.Generator().manual_seed(0)
    x, u = s.domain.sample(500, g), s.controls.sample(500, g)
    theta, thetadot = x[:, 0], x[:, 1]
    accel = (-0.1 * thetadot + 0.5 * 0.5 * 9.8 * 1.0 * torch.sin(theta) - u[:, 0]) / (0.5 * 1.0 / 3)
    torch.testing.assert_close(s.dynamics(x, u), torch.stack([thetadot, accel], 1))


def test_pendulum_failure_is_negative_exactly_beyond_the_angle_limit():
    s = InvertedPendulum()
    theta = torch.linspace(-math.pi, math.pi, 1001)
    l = s.failure(torch.stack([theta, torch.zeros_like(theta)], 1))
    assert torch.equal(l < 0, theta.abs() > 0.6 * math.pi)


def test_periodic_wrap_and_contains():
    d = StateDomain((-math.pi, -1.0), (math.pi, 1.0), (True, False))
    x = torch.tensor([[3 * math.pi / 2, 0.5], [0.0, 2.0]])
    w = d.wrap(x)
    assert abs(float(w[0, 0]) + math.pi / 2) < 1e-6 and float(w[1, 1]) == 2.0
    assert d.contains(x).tolist() == [True, False]


def test_control_box_must_contain_zero_and_bounds_must_match():
    with pytest.raises(ValueError, match="contain 0"):
        ControlBox((0.1,), (1.0,))
    with pytest.raises(ValueError, match="length"):
        ControlBox((-1.0, -1.0), (1.0,))


def test_turtlebot_reduces_to_dubins_without_payload_effects():
    real = PayloadTurtleBot(speed=0.25, lag=1e-3, gain=1.0, yaw_bias=0.0, noise_std=0.0)
    nominal = Dubins3D(speed=0.25)
    x4 = torch.tensor([[0.1, -0.2, 0.7, 0.0]])
    u = torch.tensor([[0.5]])
    for _ in range(50):  # with a near-instant lag, omega tracks u and the heading turns at u
        x4 = real.step(x4, u, 1e-4)
    assert abs(float(x4[0, 3]) - 0.5) < 1e-2
    d3 = nominal.dynamics(x4[:, :3], u)
    d4 = real.dynamics(x4, u)
    torch.testing.assert_close(d4[:, :3], d3, atol=2e-2, rtol=0)


def test_arena_failure_and_registry():
    s = make_system("payload_turtlebot")
    x = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.1, 0.0, 0.0, 0.0]])
    assert s.failure(x).tolist()[0] > 0 > s.failure(x).tolist()[1]
    with pytest.raises(ValueError, match="unknown system"):
        make_system("segway")


def test_registry_builds_every_system_without_arguments_and_refuses_clashes():
    from robustreach.systems import SYSTEMS, FailureSetSystem, register_system

    for name, cls in SYSTEMS.items():
        s = make_system(name)
        assert isinstance(s, cls) and s.describe()["name"] == name and "import" not in s.describe()
        assert isinstance(s, FailureSetSystem)  # l and grad l from the failure primitives, no twins
    register_system("inverted_pendulum", InvertedPendulum)  # the same class again: a no-op
    with pytest.raises(ValueError, match="already registered"):
        register_system("inverted_pendulum", Dubins3D)
    with pytest.raises(TypeError, match="ControlAffineSystem subclass"):
        register_system("thing", dict)
    assert make_system("inverted_pendulum", max_torque=0.3).controls.hi == (0.3,)


def test_failure_set_torch_and_numpy_are_one_function():
    """The torch failure (float64) and the numpy value come from the same primitive code: equal bit for bit."""
    import numpy as np

    for s in (InvertedPendulum(), PayloadTurtleBot(), Dubins3D()):
        x = np.random.default_rng(0).uniform(-4, 4, size=(1000, s.state_dim))
        l_np, _ = s.failure_np(x)
        l_t = s.failure(torch.tensor(x, dtype=torch.float64)).numpy()
        np.testing.assert_array_equal(l_np, l_t)
