"""The numpy query path of ``NeuralValue`` (issue 5): it must compute the torch network's function.

References are independent of the code under test: float64 autograd through the torch modules (the
failure function and ``ValueNetwork.value``), not the hand-written derivatives either path uses.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from robustreach.filter import SafetyFilter
from robustreach.neural.networks import NetworkConfig, ValueNetwork
from robustreach.neural.numpy_forward import NumpyValueNetwork
from robustreach.neural.value import NUMPY_MAX_BATCH, NeuralValue
from robustreach.systems import SYSTEMS, ControlAffineSystem, make_system
from robustreach.uncertainty.model import system_model

CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "pendulum" / "robust_neural.ckpt"

CONFIGS = [
    NetworkConfig(kind="siren", hidden=(48, 40, 32)),
    NetworkConfig(kind="siren", hidden=(32,), first_omega=3.0, hidden_omega=5.0),
    NetworkConfig(kind="mlp", hidden=(40, 32), activation="tanh"),
    NetworkConfig(kind="mlp", hidden=(40, 32), activation="relu"),
    NetworkConfig(kind="mlp", hidden=(40, 32), activation="softplus"),
]
SYSTEM_NAMES = ["inverted_pendulum", "payload_turtlebot"]  # 2-D and 4-D, each with one periodic dim


def _states(system: ControlAffineSystem, count: int, seed: int, spill: float = 0.0) -> np.ndarray:
    """Uniform states in the domain, widened by ``spill`` of its width (periodic dims then need wrapping)."""
    g = np.random.default_rng(seed)
    lo, hi = np.array(system.domain.lo), np.array(system.domain.hi)
    pad = spill * (hi - lo)
    return g.uniform(lo - pad, hi + pad, size=(count, system.state_dim))


def _autograd_failure(system: ControlAffineSystem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return ControlAffineSystem.failure_np(system, x)  # the base class's float64 autograd, not the override


def _value(system: ControlAffineSystem, config: NetworkConfig, seed: int = 0, scale: float = 2.0) -> NeuralValue:
    torch.manual_seed(seed)
    net = ValueNetwork(config, system.domain, horizon=0.7, scale=scale)
    with torch.no_grad():  # centre the output so that both sides of min(V, l) occur at random states
        x = system.domain.sample(256, torch.Generator().manual_seed(seed))
        net.layers.linears[-1].bias -= net.correction(x, torch.full((256,), 0.7)).median()
    return NeuralValue.from_model(net, system_model(system), system, table_resolution=9)


def _reference(vf: NeuralValue, system: ControlAffineSystem, x: np.ndarray,
               tau: np.ndarray | None = None, clamp: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``V`` and ``grad_x V`` by float64 autograd through the torch modules (embedding constants in float64)."""
    net = copy.deepcopy(vf.net).double()
    lo, hi = system.domain.tensors(dtype=torch.float64)
    net.embed.lo, net.embed.width = lo, hi - lo  # the float32 buffers would round pi
    xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    t = torch.full((x.shape[0],), vf.horizon, dtype=torch.float64) if tau is None else torch.tensor(tau)
    with torch.enable_grad():
        v = net.value(xt, t, system.failure(xt), clamp=clamp)
        (g,) = torch.autograd.grad(v.sum(), xt)
    return v.detach().numpy(), g.numpy()


# ---- failure functions ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_failure_np_matches_the_torch_failure_for_every_registered_system(name):
    system = make_system(name)
    x = _states(system, 4000, seed=1, spill=0.4)  # off the domain too: periodic dims wrap
    l, g = system.failure_np(x)
    l_ref, g_ref = _autograd_failure(system, x)
    assert l.shape == (4000,) and g.shape == (4000, system.state_dim)
    np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12)
    with torch.no_grad():  # and the float32 torch function itself
        l32 = system.failure(torch.tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(l, l32, rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_failure_np_follows_autograd_at_kinks(name):
    """``|0|`` and ties of the arena's minimum: the closed form takes autograd's subgradient."""
    system = make_system(name)
    x = np.zeros((4, system.state_dim))
    x[1, :2] = 0.5  # arena: both margins 0.5, a tie
    x[2, :2] = (0.0, 0.7)
    x[3, :2] = (-0.5, -0.5)
    l, g = system.failure_np(x)
    l_ref, g_ref = _autograd_failure(system, x)
    np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12)


# ---- the network ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SYSTEM_NAMES)
@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.kind}-{c.activation if c.kind == 'mlp' else 'sine'}"
                                                          f"-{len(c.hidden)}")
def test_numpy_query_equals_float64_autograd(name, config):
    system = make_system(name)
    vf = _value(system, config)
    x = _states(system, 300, seed=2)
    q = vf.query_np_numpy(x)
    v_ref, g_ref = _reference(vf, system, x)
    l = system.failure_np(x)[0]
    clamped = np.isclose(q.value, l, rtol=0, atol=1e-12)
    assert 0 < clamped.sum() < len(x)  # both sides of min(V, l) are exercised
    scale = 1.0 + np.abs(g_ref).max()
    np.testing.assert_allclose(q.value, v_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(q.gradient, g_ref, rtol=0, atol=1e-11 * scale)
    # The float32 torch path computes the same function, to float32 rounding.
    qt = vf.query_np_torch(x)
    np.testing.assert_allclose(qt.value, v_ref, rtol=0, atol=1e-5)
    np.testing.assert_allclose(qt.gradient, g_ref, rtol=0, atol=1e-5 * scale)
    for a, b in zip(q[2:], qt[2:]):  # fields: the same table lookup
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", SYSTEM_NAMES)
@pytest.mark.parametrize("config", CONFIGS[::2], ids=lambda c: f"{c.kind}-{c.activation}")
def test_numpy_network_at_any_time_to_go_unclamped(name, config):
    system = make_system(name)
    vf = _value(system, config, seed=3)
    x = _states(system, 200, seed=4)
    tau = np.random.default_rng(5).uniform(0, vf.horizon, size=200)
    l, grad_l = system.failure_np(x)
    v, g = NumpyValueNetwork.from_network(vf.net).value_and_gradient(x, tau, l, grad_l, clamp=False)
    v_ref, g_ref = _reference(vf, system, x, tau, clamp=False)
    np.testing.assert_allclose(v, v_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-11 * (1.0 + np.abs(g_ref).max()))


def test_query_np_takes_the_numpy_path_for_small_batches_only(monkeypatch):
    system = make_system("inverted_pendulum")
    vf = _value(system, CONFIGS[0])
    calls = []
    monkeypatch.setattr(vf, "query_np_numpy", lambda x: calls.append("numpy") or NeuralValue.query_np_numpy(vf, x))
    monkeypatch.setattr(vf, "query_np_torch", lambda x: calls.append("torch") or NeuralValue.query_np_torch(vf, x))
    vf.query_np(_states(system, 1, 0))
    vf.query_np(_states(system, NUMPY_MAX_BATCH, 0))
    vf.query_np(_states(system, NUMPY_MAX_BATCH + 1, 0))
    assert calls == ["numpy", "numpy", "torch"]
    with pytest.raises(ValueError, match="states must have shape"):
        vf.query_np(np.zeros((1, 3)))


def test_unmirrored_network_falls_back_to_torch():
    system = make_system("inverted_pendulum")
    vf = _value(system, CONFIGS[0])
    assert vf.numpy_network() is not None
    vf.net.layers.hidden_dtype = torch.bfloat16  # bfloat16 hidden matmuls: no exact numpy twin
    assert vf.numpy_network() is None
    x = _states(system, 5, 6)
    q, qt = vf.query_np(x), vf.query_np_torch(x)
    for a, b in zip(q, qt):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="no numpy mirror"):
        vf.query_np_numpy(x)


def test_tabulated_failure_still_works():
    """A failure that is no registered system's is stored as a table: torch autograd for l, numpy net."""
    system = make_system("inverted_pendulum")
    torch.manual_seed(0)
    net = ValueNetwork(CONFIGS[0], system.domain, horizon=0.7, scale=2.0)
    vf = NeuralValue.from_model(net, system_model(system), lambda x: 1.0 - x[..., 1].abs() / 5,
                                system.describe(), table_resolution=33)
    assert vf.failure_spec["kind"] == "table" and vf.numpy_network() is not None
    x = _states(system, 50, 7)
    q, qt = vf.query_np_numpy(x), vf.query_np_torch(x)
    np.testing.assert_allclose(q.value, qt.value, rtol=0, atol=1e-5)
    np.testing.assert_allclose(q.gradient, qt.gradient, rtol=0, atol=1e-5 * (1 + np.abs(qt.gradient).max()))


def test_numpy_snapshot_follows_in_place_weight_changes():
    system = make_system("payload_turtlebot")
    vf = _value(system, CONFIGS[0], seed=0)
    x = _states(system, 20, 8)
    first = vf.query_np(x).value
    assert vf.numpy_network() is vf.numpy_network()  # cached
    other = _value(system, CONFIGS[0], seed=1)
    vf.net.load_state_dict(other.net.state_dict())  # in place: the parameters' versions move
    np.testing.assert_allclose(vf.query_np(x).value, other.query_np(x).value, rtol=0, atol=1e-12)
    assert not np.allclose(vf.query_np(x).value, first)
    vf.net = copy.deepcopy(_value(system, CONFIGS[0], seed=0).net)  # a replaced net
    np.testing.assert_allclose(vf.query_np(x).value, first, rtol=0, atol=1e-12)


# ---- the filter with the shipped checkpoint ---------------------------------------------------------
@pytest.mark.skipif(not CKPT.exists(), reason="no shipped pendulum neural checkpoint")
@pytest.mark.parametrize("mode", ["switch", "smooth"])
def test_filter_outputs_unchanged_with_the_neural_checkpoint(mode):
    kw = {"mode": "smooth", "margin": 1.0} if mode == "smooth" else {}
    fast, ref = SafetyFilter.from_checkpoint(CKPT, **kw), SafetyFilter.from_checkpoint(CKPT, **kw)
    ref.value_function.query_np = ref.value_function.query_np_torch  # the pre-issue path
    vf = fast.value_function
    x = vf.domain.sample(200, torch.Generator().manual_seed(9)).double().numpy()
    u = np.random.default_rng(10).uniform(vf.controls.lo[0], vf.controls.hi[0], size=(200, 1))
    near, acted = 0, set()
    for xi, ui in zip(x, u):
        d, r = fast.decide(xi, ui), ref.decide(xi, ui)
        acted.add(bool(r.intervened))
        assert abs(d.value - r.value) <= 1e-5 * (1 + abs(r.value))
        if abs(r.value - fast.level) < 1e-4:  # float32 rounding may decide either way this close
            near += 1
            continue
        assert d.intervened == r.intervened
        np.testing.assert_allclose(d.control, r.control, rtol=0, atol=1e-6 if mode == "smooth" else 0)
    assert near <= 4 and acted == {True, False}
    assert not math.isnan(float(fast.value(x[0])))
