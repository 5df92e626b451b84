"""Neural checkpoints above 4 field dims keep the ensemble itself (not an 11-node-a-dim table), and the
sample-and-hold filter looks one hold ahead on a neural value where no grid can go."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from robustreach.checkpoints import load_value
from robustreach.ensemble import EnsembleModule
from robustreach.experiments.gym_config import DECLARATIONS
from robustreach.filter.discrete import DiscreteSafetyFilter
from robustreach.neural.ensemble_fields import NUMPY_MAX_STATES, EnsembleFields
from robustreach.neural.fields import TabulatedFields, table_unsuitable
from robustreach.neural.held_residual import held_step, worst_held_values
from robustreach.neural.networks import NetworkConfig, ValueNetwork
from robustreach.neural.value import NeuralValue
from robustreach.systems import make_system
from robustreach.uncertainty import BoundsConfig, build_uncertain_model
from robustreach.data.dataset import TransitionDataset


def _ensemble(system, seed: int = 0, input_dims=None) -> EnsembleModule:
    """A small untrained ensemble with fitted statistics: its fields are a fixed function of the state."""
    torch.manual_seed(seed)
    ens = EnsembleModule(system.state_dim, system.control_dim, num_members=3, hidden=(16,), seed=seed,
                         input_dims=input_dims)
    rng = np.random.default_rng(seed)
    x = rng.uniform(system.domain.lo, system.domain.hi, (256, system.state_dim))
    ens.fit_normalisation(TransitionDataset(x, rng.uniform(-1, 1, (256, system.control_dim)),
                                            rng.normal(0, 3, (256, system.state_dim))))
    return ens.eval()


@pytest.fixture(scope="module")
def double_pendulum():
    """The gym study's declared double pendulum on a cart (6 states, 1 control), with an ensemble model."""
    system = make_system(declaration=DECLARATIONS["InvertedDoublePendulum-v5"])
    model = build_uncertain_model(system, BoundsConfig(kind="ours", ensemble=None), _ensemble(system))
    torch.manual_seed(1)
    net = ValueNetwork(NetworkConfig(kind="siren", hidden=(32, 32)), system.domain, horizon=0.5, scale=1.0)
    return system, model, net


def test_a_six_dimensional_ensemble_model_is_stored_as_its_weights_and_reloads_bit_for_bit(double_pendulum, tmp_path):
    system, model, net = double_pendulum
    assert table_unsuitable(model, 31)  # 2e6 ** (1/6) = 11 nodes a dim
    value = NeuralValue.from_model(net, model, system, table_resolution=31)
    assert isinstance(value.field_store, EnsembleFields)
    path = value.save(tmp_path / "dp.ckpt")
    assert path.stat().st_size < 200_000  # the ensemble's weights, not a 6-D table
    loaded = load_value(path)
    x = system.domain.sample(500, generator=torch.Generator().manual_seed(2))
    f, g = model.fields(x), loaded.fields(x)
    for k in ("f1", "f2", "D1", "D2"):
        assert torch.equal(getattr(f, k), getattr(g, k)), k
    assert torch.equal(loaded.value(x), value.value(x))
    assert loaded.field_store.bounds["kind"] == "ours" and loaded.field_store.bounds["alpha"] == 3.0


def test_models_a_table_resolves_and_kinds_without_an_origin_are_still_tabulated(double_pendulum):
    system, _, net = double_pendulum
    pendulum = make_system("inverted_pendulum")
    small = build_uncertain_model(pendulum, BoundsConfig(kind="ours", ensemble=None), _ensemble(pendulum))
    assert small.origin is not None and not table_unsuitable(small, 201)
    pnet = ValueNetwork(NetworkConfig(kind="siren", hidden=(16,)), pendulum.domain, horizon=0.5, scale=1.0)
    assert isinstance(NeuralValue.from_model(pnet, small, pendulum, table_resolution=21).field_store, TabulatedFields)
    # Without an origin (fields transformed after building) a 6-D model is tabulated, coarse as it is.
    big = build_uncertain_model(system, BoundsConfig(kind="mean", ensemble=None), _ensemble(system, 3, [1, 2, 3, 4, 5]))
    assert big.origin is not None and big.origin["bounds"]["kind"] == "mean"
    assert big.with_fields(big.fields_fn, "changed").origin is None


def test_the_held_adversary_is_at_least_as_bad_as_every_constant_sign_disturbance(double_pendulum):
    """The look-ahead's worst next value is below the value after any constant-sign disturbance of the hold,
    to first order in dt (exact for V linear over the box), and equals the undisturbed next value without
    bounds."""
    system, model, net = double_pendulum
    value = NeuralValue.from_model(net, model, system, table_resolution=31)
    gen = torch.Generator().manual_seed(4)
    lo, hi = system.domain.tensors()
    x = lo * 0.3 + (hi - lo) * 0.3 * torch.rand(64, 6, generator=gen)  # well inside the box
    u = torch.rand(64, 1, generator=gen) * 2 - 1
    dt, T = 0.01, torch.full((64,), value.horizon)
    hold = torch.full((64,), dt)
    worst = worst_held_values(value.net, model, value.failure, x, u, hold, T, 2)
    tried = []
    for _ in range(64):
        s1 = torch.randint(0, 2, (64, 6), generator=gen).float() * 2 - 1
        s2 = torch.randint(0, 2, (64, 6, 1), generator=gen).float() * 2 - 1
        tried.append(value.value(held_step(model, x, u, hold, 2, s1, s2)))
    gap = torch.stack(tried).amin(0) - worst
    mean = build_uncertain_model(system, BoundsConfig(kind="mean", ensemble=None), model.origin["ensemble"])
    nominal = value.value(held_step(mean, x, u, hold, 2))
    assert float(gap.min()) > -1e-4  # second-order terms at dt = 0.01
    assert float((nominal - worst).max()) > 1e-3  # the bounds matter
    torch.testing.assert_close(worst_held_values(value.net, mean, value.failure, x, u, hold, T, 2), nominal)


def test_the_neural_sample_and_hold_filter_applies_the_nominal_control_exactly_when_its_look_ahead_passes(
        double_pendulum, tmp_path):
    system, model, net = double_pendulum
    path = NeuralValue.from_model(net, model, system, table_resolution=31).save(tmp_path / "dp.ckpt")
    filt = DiscreteSafetyFilter.from_checkpoint(path, system=system, dt=0.05, outside="safe")
    x = system.domain.sample(300, generator=torch.Generator().manual_seed(5)).numpy()
    u = np.random.default_rng(6).uniform(-1, 1, (300, 1))
    d = filt.decide(x, u)
    nominal_next = filt.next_value(x, u)
    np.testing.assert_array_equal(d.intervened, ~(nominal_next > filt.level))
    np.testing.assert_allclose(d.control[~d.intervened], u[~d.intervened])
    best_u, best_w = filt.step.best(x)
    np.testing.assert_allclose(d.control[d.intervened], best_u[d.intervened])
    np.testing.assert_array_equal(d.certified, np.where(d.intervened, best_w, nominal_next) > filt.level)
    assert 0 < d.intervened.mean() < 1  # both branches are exercised
    with pytest.raises(ValueError, match="needs dt"):
        DiscreteSafetyFilter(load_value(path))


@pytest.mark.parametrize("kind", ["ours", "mean", "partial"])
def test_the_ensembles_numpy_mirror_gives_the_torch_fields_and_serves_small_batches(kind, double_pendulum, tmp_path):
    """The filter's few-state path (numpy) and the batch path (torch) are the same model: every bound kind
    stored as weights, with the declared kinematic rows, agrees to float32 rounding."""
    system, model, net = double_pendulum
    ens = _ensemble(system, 7, [1, 2, 3, 4, 5])
    kmodel = build_uncertain_model(system, BoundsConfig(kind=kind, ensemble=None), ens)
    store = load_value(NeuralValue.from_model(net, kmodel, system, table_resolution=31).save(tmp_path / "k.ckpt")
                       ).field_store
    assert isinstance(store, EnsembleFields) and store.numpy_model is not None
    x = system.domain.sample(NUMPY_MAX_STATES, generator=torch.Generator().manual_seed(8)).double().numpy()
    small = store.fields_np(x)  # the mirror
    big = store.fields_np(np.concatenate([x] * 2))  # torch
    f = kmodel.fields(torch.as_tensor(x, dtype=torch.float32))
    mirrored = store.numpy_model.fields_fn(x)
    for got, other, want, m in zip(small, big, (f.f1, f.f2, f.D1, f.D2), (mirrored.f1, mirrored.f2, mirrored.D1,
                                                                           mirrored.D2)):
        np.testing.assert_array_equal(got, m)  # the few-state path is the mirror's
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want.double().numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got, other[:len(x)], rtol=1e-5, atol=1e-5)
    kin = system.kinematic_rows()
    assert kin and all(np.array_equal(small[0][:, i], x[:, j]) for i, j in kin.items())
    assert all(np.all(small[2][:, i] == 0) for i in kin)


@pytest.mark.parametrize("activation", ["relu", "tanh", "softplus", "silu", "elu"])
def test_the_numpy_mirror_follows_each_activation_and_refuses_one_it_lacks(activation):
    from robustreach.ensemble.numpy_mirror import NumpyEnsemble

    pendulum = make_system("inverted_pendulum")
    torch.manual_seed(0)
    ens = EnsembleModule(2, 1, num_members=3, hidden=(8, 8), activation=activation, std_ddof=1,
                         periodic_inputs=[0])
    rng = np.random.default_rng(2)
    ens.fit_normalisation(TransitionDataset(rng.normal(0, 2, (64, 2)), rng.uniform(-3, 3, (64, 1)),
                                            rng.normal(1, 5, (64, 2))))
    x = pendulum.domain.sample(16, generator=torch.Generator().manual_seed(1))
    mirror = NumpyEnsemble.from_module(ens)
    with torch.no_grad():
        want = ens.moments(x)
    for got, w in zip(mirror.moments(x.double().numpy()), want):
        np.testing.assert_allclose(got, w.double().numpy(), rtol=1e-5, atol=1e-6)
    assert NumpyEnsemble.from_module(EnsembleModule(2, 1, num_members=2, activation="gelu")) is None
