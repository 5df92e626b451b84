"""Declared systems (no code): failure primitives, equivalence with registered systems, checkpoint round
trips that rebuild the system with no user code, and one-line errors for bad declarations."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robustreach.errors import UserError
from robustreach.grid import Grid, GridValue, solve_brt
from robustreach.grid.settings import SolverSettings
from robustreach.neural.networks import NetworkConfig, ValueNetwork
from robustreach.neural.value import NeuralValue
from robustreach.systems import (ControlAffineSystem, DeclaredSystem, DoubleIntegrator, InvertedPendulum,
                                 PayloadTurtleBot, UnknownDynamicsError, make_system, rebuild_system,
                                 system_from_config)
from robustreach.uncertainty.model import system_model

try:
    from robustreach.checkpoints import load_value
except ImportError:  # before the checkpoints module landed
    from robustreach.value import load_value

from robustreach.filter import SafetyFilter

CARTPOLE = {
    "name": "cartpole",
    "states": [{"name": "x", "lo": -1.0, "hi": 1.0}, {"name": "theta", "lo": -0.3, "hi": 0.3},
               {"name": "xdot", "lo": -6.0, "hi": 6.0, "derivative_of": "x"},
               {"name": "thetadot", "lo": -8.0, "hi": 8.0, "derivative_of": "theta"}],
    "controls": {"names": ["force"], "lo": [-3.0], "hi": [3.0]},
    "keep_in": [{"state": "theta", "abs_le": 0.2}, {"state": "x", "abs_le": 0.9}],
}
PENDULUM = {  # the registered InvertedPendulum's domain and failure, declared
    "name": "declared_pendulum",
    "states": [{"name": "theta", "lo": -math.pi, "hi": math.pi, "periodic": True},
               {"name": "thetadot", "lo": -10.0, "hi": 10.0, "derivative_of": "theta"}],
    "controls": {"names": ["torque"], "lo": [-0.25], "hi": [0.25]},
    "keep_in": [{"state": "theta", "abs_le": 0.6 * math.pi}],
}
ARENA = {  # PayloadTurtleBot's arena
    "states": [{"name": "px", "lo": -1.3, "hi": 1.3}, {"name": "py", "lo": -1.3, "hi": 1.3},
               {"name": "theta", "lo": -math.pi, "hi": math.pi, "periodic": True},
               {"name": "omega", "lo": -1.2, "hi": 1.2}],
    "controls": {"lo": [-1.0], "hi": [1.0]},
    "keep_in": [{"state": "px", "abs_le": 1.0}, {"state": "py", "abs_le": 1.0}],
}
DOUBLE_INTEGRATOR = {
    "name": "declared_di",
    "states": [{"name": "x1", "lo": -2.0, "hi": 2.0}, {"name": "x2", "lo": -2.0, "hi": 2.0, "derivative_of": "x1"}],
    "controls": {"names": ["a"], "lo": [-1.0], "hi": [1.0]},
    "keep_in": [{"state": "x1", "le": 1.0, "ge": -1.0}],
}


def _states(system: ControlAffineSystem, count: int, seed: int, spill: float = 0.3) -> np.ndarray:
    lo, hi = np.array(system.domain.lo), np.array(system.domain.hi)
    pad = spill * (hi - lo)
    return np.random.default_rng(seed).uniform(lo - pad, hi + pad, size=(count, system.state_dim))


# ---- the declaration ---------------------------------------------------------------------------------
def test_declared_cartpole_has_its_domain_kinematics_and_no_dynamics():
    s = system_from_config(CARTPOLE)
    assert isinstance(s, DeclaredSystem) and s.name == "cartpole"
    assert s.domain.names == ("x", "theta", "xdot", "thetadot") and s.domain.lo == (-1.0, -0.3, -6.0, -8.0)
    assert s.controls.lo == (-3.0,) and s.control_names == ("force",)
    assert s.kinematic_rows() == {0: 2, 1: 3}  # d x / dt = xdot, d theta / dt = thetadot
    assert s.known_dynamics is False and InvertedPendulum().known_dynamics is True
    assert InvertedPendulum().kinematic_rows() == {}
    with pytest.raises(UnknownDynamicsError, match="declared: its dynamics are unknown"):
        s.f1(torch.zeros(1, 4))
    with pytest.raises(UnknownDynamicsError):
        system_model(s).fields(torch.zeros(1, 4))  # the truth model needs f1, f2
    x = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.5, 0.25, 0.0, 0.0], [-0.95, 0.1, 0.0, 0.0]])
    torch.testing.assert_close(s.failure(x), torch.tensor([0.2, -0.05, -0.05]))


def test_truth_bounds_are_refused_for_a_declared_system():
    from robustreach.uncertainty.build import BoundsConfig, build_uncertain_model

    with pytest.raises(ValueError) as info:  # the CLI prints robustreach's own ValueErrors as one line, exit 2
        build_uncertain_model(system_from_config(CARTPOLE), BoundsConfig(kind="truth", ensemble=None))
    assert "\n" not in str(info.value) and "truth" in str(info.value)


@pytest.mark.parametrize("declaration, registered", [(PENDULUM, InvertedPendulum()), (ARENA, PayloadTurtleBot()),
                                                     (DOUBLE_INTEGRATOR, DoubleIntegrator())],
                         ids=["pendulum", "turtlebot", "double_integrator"])
def test_declared_failure_equals_the_registered_systems(declaration, registered):
    declared = system_from_config(declaration)
    assert declared.domain.periodic == registered.domain.periodic
    x = _states(registered, 3000, seed=0)  # off the domain too: periodic dimensions wrap
    l, g = declared.failure_np(x)
    l_ref, g_ref = registered.failure_np(x)
    np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12)
    xt = torch.tensor(x, dtype=torch.float32)
    torch.testing.assert_close(declared.failure(xt), registered.failure(xt), rtol=0, atol=1e-6)


def test_primitives_value_and_gradient_equal_autograd_including_kinks():
    """Every primitive (abs_le, le, ge, keep-in ball, keep-out ball, periodic) against float64 autograd of
    the torch failure; the kinks (|0|, the ball's centre, ties of the minimum) follow autograd's rules."""
    s = system_from_config({
        "states": [{"name": "a", "lo": -2.0, "hi": 2.0}, {"name": "b", "lo": -math.pi, "hi": math.pi, "periodic": True},
                   {"name": "c", "lo": -3.0, "hi": 3.0}],
        "controls": {"lo": [-1.0], "hi": [1.0]},
        "keep_in": [{"state": "a", "abs_le": 1.5}, {"state": "b", "le": 2.0, "ge": -2.5},
                    {"states": ["a", "c"], "center": [0.0, 0.0], "radius": 2.5}],
        "keep_out": [{"states": ["a", "b"], "center": [0.5, 0.0], "radius": 0.3}, {"states": "c", "center": 1.0, "radius": 0.2}],
    })
    x = _states(s, 4000, seed=1)
    kinks = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.5, 0.0, 0.0],  # |0|; the disc's centre; a tie...
                      [0.0, 0.0, 1.0], [1.5, 2.0 - 2 * math.pi, 0.0], [-1.5, 2.0, 1.2]])
    x = np.concatenate([x, kinks])
    l, g = s.failure_np(x)
    l_ref, g_ref = ControlAffineSystem.failure_np(s, x)  # the base class: float64 autograd of failure()
    np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12)
    # The values themselves, recomputed by hand.
    a, b, c = x[:, 0], (x[:, 1] + math.pi) % (2 * math.pi) - math.pi, x[:, 2]
    by_hand = np.min([1.5 - np.abs(a), 2.0 - b, b + 2.5, 2.5 - np.hypot(a, c),
                      np.hypot(a - 0.5, b) - 0.3, np.abs(c - 1.0) - 0.2], axis=0)
    np.testing.assert_allclose(l, by_hand, rtol=0, atol=1e-12)


def test_chain_tip_height_equals_mujocos_tip_and_its_gradient_equals_autograd():
    """The chain primitive is the double pendulum's tip height ``0.6 cos(t1) + 0.6 cos(t1 + t2)`` minus 1 m
    (MuJoCo's termination), hinge 2 periodic; its closed-form gradient equals float64 autograd."""
    s = system_from_config({
        "states": [{"name": "x", "lo": -1.0, "hi": 1.0}, {"name": "t1", "lo": -1.0, "hi": 1.0},
                   {"name": "t2", "lo": -math.pi, "hi": math.pi, "periodic": True}],
        "controls": {"lo": [-1.0], "hi": [1.0]},
        "keep_in": [{"state": "x", "abs_le": 0.9}, {"chain": ["t1", "t2"], "lengths": [0.6, 0.6], "height_ge": 1.0}],
    })
    x = _states(s, 4000, seed=3)
    l, g = s.failure_np(x)
    l_ref, g_ref = ControlAffineSystem.failure_np(s, x)
    np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12)
    tip = 0.6 * np.cos(x[:, 1]) + 0.6 * np.cos(x[:, 1] + x[:, 2]) - 1.0  # cos is periodic: no wrap needed
    np.testing.assert_allclose(l, np.minimum(0.9 - np.abs(x[:, 0]), tip), rtol=0, atol=1e-12)
    upright = s.failure_np(np.array([[0.0, 0.0, 0.0], [0.0, 0.6, -0.6], [0.0, 0.9, -0.9]]))[0]
    np.testing.assert_allclose(upright, [0.2, 0.6 * math.cos(0.6) - 0.4, 0.6 * math.cos(0.9) - 0.4], atol=1e-12)
    assert s.describe()["params"]["declaration"]["keep_in"][1] == {"chain": ["t1", "t2"], "lengths": [0.6, 0.6],
                                                                   "height_ge": 1.0}
    assert rebuild_system(s.describe()).describe() == s.describe()


def test_describe_carries_the_declaration_and_rebuilds_it():
    s = system_from_config(CARTPOLE)
    desc = s.describe()
    assert desc["name"] == "cartpole" and desc["params"]["declaration"]["keep_in"][0] == {"state": "theta", "abs_le": 0.2}
    for rebuilt in (rebuild_system(desc), make_system(desc["name"], **desc["params"])):
        assert isinstance(rebuilt, DeclaredSystem) and rebuilt.describe() == desc
        x = _states(s, 500, seed=2)
        np.testing.assert_array_equal(rebuilt.failure_np(x)[0], s.failure_np(x)[0])


def test_declaration_from_a_yaml_file(tmp_path):
    import yaml

    path = tmp_path / "my_cart.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in CARTPOLE.items() if k != "name"}))
    s = make_system(str(path))
    assert s.name == "my_cart" and s.kinematic_rows() == {0: 2, 1: 3}
    (tmp_path / "wrapped.yaml").write_text(yaml.safe_dump({"system": CARTPOLE}))
    assert make_system(str(tmp_path / "wrapped.yaml")).describe() == system_from_config(CARTPOLE).describe()


# ---- checkpoints ---------------------------------------------------------------------------------------
def _declared_di_value() -> tuple[DeclaredSystem, GridValue]:
    """A grid value solved for the declared double integrator (with the registered one's true model:
    the declaration has no dynamics, the checkpoint only has to carry the declaration)."""
    declared, truth = system_from_config(DOUBLE_INTEGRATOR), DoubleIntegrator()
    grid = Grid.from_domain(declared.domain, [41, 41])
    sol = solve_brt(system_model(truth), declared.failure, grid, SolverSettings(compile=False), 0.5, progress=False)
    return declared, GridValue.from_solution(sol, grid, declared.describe(), declared.controls, declared.domain)


def test_declared_system_round_trips_through_a_grid_checkpoint(tmp_path):
    declared, value = _declared_di_value()
    path = value.save(tmp_path / "declared_grid.npz")
    loaded = load_value(path)
    rebuilt = rebuild_system(loaded.system)
    assert isinstance(rebuilt, DeclaredSystem) and rebuilt.describe() == declared.describe()
    f = SafetyFilter.from_checkpoint(path, system=rebuilt)
    x = _states(declared, 200, seed=3, spill=0.0)
    np.testing.assert_allclose(f.value(x), value.value_np(x), rtol=0, atol=1e-12)
    # The safe set is that of the double integrator's stopping distance (coarsely: a 41^2 grid, 0.5 s).
    inside = np.abs(x[:, 0]) < 1.0
    assert (f.value(x)[~inside] < 0).all()


def test_declared_system_round_trips_through_a_neural_checkpoint(tmp_path):
    declared = system_from_config(DOUBLE_INTEGRATOR)
    torch.manual_seed(0)
    net = ValueNetwork(NetworkConfig(kind="siren", hidden=(32, 32)), declared.domain, horizon=0.5, scale=1.0)
    value = NeuralValue.from_model(net, system_model(DoubleIntegrator()), declared, table_resolution=9)
    assert value.failure_spec["kind"] == "system"  # stored as the declaration, not tabulated
    path = value.save(tmp_path / "declared_neural.ckpt")
    f = SafetyFilter.from_checkpoint(path, system="declared_di")
    rebuilt = rebuild_system(f.value_function.system)
    assert rebuilt.describe() == declared.describe()
    x = _states(declared, 100, seed=4, spill=0.0)
    np.testing.assert_allclose(f.value(x), value.query_np(x).value, rtol=0, atol=1e-9)
    # min(V, l): the rebuilt failure bounds the loaded value from above.
    assert (f.value(x) <= declared.failure_np(x)[0] + 1e-6).all()  # float32 network


# ---- bad declarations ------------------------------------------------------------------------------------
def _with(**changes):
    d = {k: (list(v) if isinstance(v, list) else v) for k, v in CARTPOLE.items()}
    d.update(changes)
    return d


BAD = {
    "unknown state in keep_in": (_with(keep_in=[{"state": "phi", "abs_le": 0.2}]), "unknown state 'phi'"),
    "unknown state in keep_out": (_with(keep_out=[{"states": ["x", "psi"], "center": [0, 0], "radius": 1}]),
                                  "unknown state 'psi'"),
    "unknown derivative_of": (_with(states=CARTPOLE["states"][:3] + [{"name": "w", "lo": -1, "hi": 1, "derivative_of": "q"}]),
                              "derivative_of names unknown state 'q'"),
    "lo >= hi": (_with(states=[{"name": "x", "lo": 1.0, "hi": 1.0}] + CARTPOLE["states"][1:]), "lo must be below hi"),
    "control lo >= hi": (_with(controls={"lo": [3.0], "hi": [-3.0]}), "lo must be below hi"),
    "control box without 0": (_with(controls={"lo": [1.0], "hi": [3.0]}), "must contain 0"),
    "duplicate state": (_with(states=CARTPOLE["states"] + [{"name": "x", "lo": 0, "hi": 1}]), "declared twice"),
    "no failure set": (_with(keep_in=[]), "no failure set"),
    "bound without a kind": (_with(keep_in=[{"state": "x"}]), "needs one of abs_le, le, ge"),
    "misspelt key": (_with(keep_in=[{"state": "x", "abs_lt": 1}]), "unknown keys \\['abs_lt'\\]"),
    "ball centre length": (_with(keep_out=[{"states": ["x", "theta"], "center": [0], "radius": 1}]), "one entry per state"),
    "zero radius": (_with(keep_out=[{"states": ["x"], "center": [0], "radius": 0}]), "radius must be positive"),
    "text bound": (_with(keep_in=[{"state": "x", "le": "one"}]), "must be a finite number"),
    "chain without lengths": (_with(keep_in=[{"chain": ["theta"], "height_ge": 0.5}]), "needs lengths"),
    "chain lengths per angle": (_with(keep_in=[{"chain": ["theta"], "lengths": [0.6, 0.6], "height_ge": 0.5}]),
                                "one per hinge angle"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_declarations_give_one_line_errors(name):
    declaration, message = BAD[name]
    with pytest.raises(UserError, match=message) as info:
        system_from_config(declaration)
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)


def test_bad_system_names_and_import_paths_give_one_line_errors(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "not_a_robot.py").write_text("class Thing:\n    pass\nvalue = 3\n")
    (tmp_path / "broken_robot.py").write_text("import numpy_that_does_not_exist\n")
    cases = {"no_such_pkg.robots:Robot": "cannot import module 'no_such_pkg.robots'",
             "broken_robot:Robot": "cannot import module 'broken_robot'",
             "not_a_robot:Missing": "has no attribute 'Missing'",
             "not_a_robot:Thing": "not a ControlAffineSystem subclass",
             "not_a_robot:value": "not a ControlAffineSystem subclass",
             "segway": "unknown system 'segway'",
             str(tmp_path / "absent.yaml"): "does not exist"}
    for name, message in cases.items():
        with pytest.raises(UserError, match=message) as info:
            make_system(name)
        assert "\n" not in str(info.value)
    with pytest.raises(UserError, match="does not accept params"):
        make_system("inverted_pendulum", wheels=3)
    with pytest.raises(UserError, match="no states"):
        system_from_config({"controls": {"lo": [-1], "hi": [1]}, "keep_in": []})
