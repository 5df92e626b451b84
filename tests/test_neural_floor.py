"""The value floor (``ValueTrainingConfig.value_floor``): fitting ``max(V, -c)`` instead of ``V``.

The claim (``networks.floored``): the BRT value of the floored failure function ``max(l, -c)`` is
``max(V, -c)``, so the zero level set is unchanged. It is checked here on the grid solver, which knows
nothing of floors; the network's floored form is checked against float64 autograd through ``max(l, -c)``,
and the numpy mirror and the checkpoint against the torch network.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from robustreach.grid import Grid, SolverSettings, solve_brt
from robustreach.neural.networks import NetworkConfig, ValueNetwork, failure_with_gradient
from robustreach.neural.sampling import PointPool
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.neural.value import NeuralValue
from robustreach.systems import DoubleIntegrator, InvertedPendulum
from robustreach.uncertainty.model import system_model

FLOOR = 0.3


@pytest.mark.usefixtures("one_thread")
def test_grid_value_of_the_floored_failure_is_the_floored_value():
    system = DoubleIntegrator(max_accel=1.0, bound=1.0)
    model = synthetic_robust_model(system, d1=0.15, d2=0.2, grow_dim=1)
    grid = Grid.from_domain(system.domain, 61)
    settings = SolverSettings(upwind="weno5", integrator="tvd_rk3", compile=False)

    def floored_failure(x: torch.Tensor) -> torch.Tensor:
        return torch.clamp(system.failure(x), min=-FLOOR)

    plain = solve_brt(model, system.failure, grid, settings, 0.7, device="cpu", progress=False).value.numpy()
    flat = solve_brt(model, floored_failure, grid, settings, 0.7, device="cpu", progress=False).value.numpy()
    assert np.mean(plain < -FLOOR - 0.1) > 0.2  # the floor binds on a good part of the grid
    away = plain > -FLOOR + 0.1  # the grid smooths the floor's kink over a few cells; away from it:
    err = np.abs(flat - np.maximum(plain, -FLOOR))
    print(f"max error away from the kink {err[away].max():.4f}, overall {err.max():.4f}")
    assert err[away].max() < 0.01 and err.max() < 0.05
    assert np.array_equal(flat > 0, plain > 0)
    assert flat.min() >= -FLOOR - 1e-3  # WENO overshoot at the kink


def _floored_value(system, floor: float | None, seed: int = 0) -> NeuralValue:
    torch.manual_seed(seed)
    net = ValueNetwork(NetworkConfig(kind="siren", hidden=(32, 32)), system.domain, horizon=0.7, scale=2.0, floor=floor)
    return NeuralValue.from_model(net, system_model(system), system, table_resolution=9)


def test_floored_network_is_the_plain_network_fed_the_floored_failure():
    system = InvertedPendulum()
    vf = _floored_value(system, FLOOR)
    x = system.domain.sample(500, generator=torch.Generator().manual_seed(1)).double()
    net = vf.net.double()
    lo, hi = system.domain.tensors(dtype=torch.float64)
    net.embed.lo, net.embed.width = lo, hi - lo
    tau = torch.rand(500, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 0.7
    xg = x.clone().requires_grad_(True)
    lf = torch.clamp(system.failure(xg), min=-FLOOR)  # autograd through the floor itself
    ref = lf + (tau / net.horizon) * net.scale * net.correction(xg, tau)
    (g_ref,) = torch.autograd.grad(ref.sum(), xg)
    l, grad_l = failure_with_gradient(system.failure, x)
    v, g, _ = net.value_and_derivatives(x, tau, l, grad_l)
    assert (l < -FLOOR).float().mean() > 0.1
    torch.testing.assert_close(v, ref.detach(), rtol=0, atol=1e-10)
    torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-8)
    clamped = net.value(x, tau, l)
    torch.testing.assert_close(clamped, torch.minimum(ref.detach(), lf.detach()), rtol=0, atol=1e-10)


def test_numpy_mirror_and_checkpoint_keep_the_floor(tmp_path):
    system = InvertedPendulum()
    vf = _floored_value(system, FLOOR)
    x = system.domain.sample(300, generator=torch.Generator().manual_seed(3)).double().numpy()
    q_np, q_t = vf.query_np_numpy(x), vf.query_np_torch(x)
    np.testing.assert_allclose(q_np.value, q_t.value, rtol=0, atol=1e-5)
    np.testing.assert_allclose(q_np.gradient, q_t.gradient, rtol=0, atol=1e-3)
    v_torch = vf.value(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(q_np.value, v_torch, rtol=0, atol=1e-5)
    loaded = NeuralValue.from_dict(torch.load(vf.save(tmp_path / "v.ckpt"), weights_only=True))
    assert loaded.net.floor == FLOOR
    np.testing.assert_array_equal(loaded.query_np_numpy(x).value, q_np.value)
    plain = _floored_value(system, None)  # the same weights without a floor differ where l < -c
    assert not np.allclose(plain.query_np_numpy(x).value, q_np.value)


def test_pool_thins_the_flat_region_only():
    system = InvertedPendulum()
    model = system_model(system)
    gen = torch.Generator().manual_seed(4)
    full = PointPool(model, system.failure, 20_000, gen)
    thin = PointPool(model, system.failure, 20_000, gen, flat_below=-2 * FLOOR, flat_keep=0.25)
    share = lambda pool: float((pool.l < -2 * FLOOR).float().mean())  # noqa: E731
    # uniform share p of the flat region becomes p k / (p k + 1 - p) after keeping a share k of it
    p = share(full)
    expected = p * 0.25 / (p * 0.25 + 1 - p)
    assert p > 0.2 and abs(share(thin) - expected) < 0.02
    assert thin.size == 20_000 and bool((thin.l >= -2 * FLOOR).any())
