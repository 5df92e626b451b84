"""The control-affine ensemble and its data module: units, vectorisation, training, checkpoints."""
from __future__ import annotations

import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from robustreach.data.dataset import DataError, TransitionDataset
from robustreach.data.datamodule import TransitionDataModule
from robustreach.ensemble import EnsembleModule, fit_ensemble, load_ensemble
from robustreach.ensemble.vectorised import ControlAffineEnsembleNet
from robustreach.systems import InvertedPendulum

PENDULUM = InvertedPendulum()
BOX_LO, BOX_HI = torch.tensor([-1.0, -4.0]), torch.tensor([1.0, 4.0])  # the training sub-box of states


def pendulum_data(n: int, seed: int = 0, lo: torch.Tensor = BOX_LO, hi: torch.Tensor = BOX_HI) -> TransitionDataset:
    """Uniform states in a box, uniform controls, exact derivatives."""
    gen = torch.Generator().manual_seed(seed)
    x = lo + (hi - lo) * torch.rand(n, 2, generator=gen)
    u = PENDULUM.controls.sample(n, gen)
    return TransitionDataset(x.numpy(), u.numpy(), PENDULUM.dynamics(x, u).numpy(), {"source": "test"})


def trainer_kwargs(max_epochs: int, **kwargs) -> dict:
    """A quiet CPU trainer for tests."""
    return dict(max_epochs=max_epochs, accelerator="cpu", logger=False, enable_checkpointing=False,
                enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0, **kwargs)


def trainer(max_epochs: int, **kwargs) -> pl.Trainer:
    return pl.Trainer(**trainer_kwargs(max_epochs, **kwargs))


def uniform(n: int, lo, hi, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32)
    return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=gen)


pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def trained(one_thread_module):
    """A tiny 5-member ensemble trained on 2000 samples from the sub-box (about 2 s on one core)."""
    data = pendulum_data(2000)
    model, tr = fit_ensemble(data, dict(hidden=(64, 64), lr=3e-3, periodic_inputs=(0,), seed=1),
                             trainer_kwargs(60), dict(fractions=(0.8, 0.2, 0.0), seed=0))
    return model.eval(), tr, data


# ------------------------------------------------------------------ vectorisation
def test_vectorised_forward_equals_a_loop_over_the_same_member_weights():
    net = ControlAffineEnsembleNet(4, in_dim=3, state_dim=2, control_dim=3, hidden=(16, 8), activation="tanh",
                                   seed=5).double()
    z = torch.randn(7, 3, dtype=torch.float64)
    g1, g2 = net(z)
    assert g1.shape == (4, 7, 2) and g2.shape == (4, 7, 2, 3)
    for k in range(4):
        nn1, nn2 = net.subnets(k)
        torch.testing.assert_close(g1[k], nn1(z), rtol=0, atol=1e-12)
        torch.testing.assert_close(g2[k], nn2(z).reshape(7, 2, 3), rtol=0, atol=1e-12)
    # Members start from different weights; the same seed gives the same ensemble.
    assert not torch.allclose(g1[0], g1[1])
    again = ControlAffineEnsembleNet(4, 3, 2, 3, (16, 8), "tanh", seed=5).double()
    torch.testing.assert_close(again(z)[0], g1, rtol=0, atol=0)


def test_member_gradients_are_independent():
    """Member k's loss moves only member k's weights (all members share one backward pass)."""
    model = EnsembleModule(2, 1, num_members=3, hidden=(8,))
    data = pendulum_data(64)
    model.fit_normalisation(data)
    x, u, y = (torch.as_tensor(a) for a in (data.states, data.controls, data.derivatives))
    target = (y - model.label_mean) / model.label_std
    err = (model.standardised_prediction(x, u) - target).pow(2).mean((1, 2))
    err[1].backward()
    for p in model.net.parameters():
        K = p.shape[0]
        mine = [1] if K == 3 else [1, 4]  # hidden layers hold 2K slices: NN1s then NN2s
        others = [k for k in range(K) if k not in mine]
        assert p.grad[mine].abs().sum() > 0
        assert p.grad[others].abs().sum() == 0


# ------------------------------------------------------------------ units and normalisation
def scaled_data(n: int = 256) -> TransitionDataset:
    """Labels and controls far from unit scale, so any unit slip shows."""
    d = pendulum_data(n, seed=3)
    return TransitionDataset(d.states, 10.0 * d.controls, 100.0 * d.derivatives + np.array([5.0, -50.0]))


def test_physical_fields_are_the_destandardised_training_prediction():
    """xdot = mu_y + s_y (g1 + g2 u / s_u), so f1 = mu_y + s_y g1 and f2 = s_y[:, None] g2 / s_u."""
    model = EnsembleModule(2, 1, num_members=3, hidden=(16,), periodic_inputs=(0,)).double()
    data = scaled_data()
    model.fit_normalisation(data)
    assert model.label_std.min() > 10 and abs(model.control_scale.item() - 10 * 0.25 / math.sqrt(3)) < 0.2
    x = torch.as_tensor(data.states[:50], dtype=torch.float64)
    u = torch.as_tensor(data.controls[:50], dtype=torch.float64)
    g1, g2 = model.standardised_members(x)
    f1, f2 = model.members(x)
    torch.testing.assert_close(f1, model.label_mean + model.label_std * g1)
    torch.testing.assert_close(f2, model.label_std[:, None] * g2 / model.control_scale)
    # The physical prediction is the training-space prediction mapped back through the label scaling.
    training_space = model.label_mean + model.label_std * model.standardised_prediction(x, u)
    torch.testing.assert_close(model(x, u), training_space)
    torch.testing.assert_close(model.predict(x, u), training_space.mean(0))
    f1bar, f2bar = model.nominal(x)
    torch.testing.assert_close(model.predict(x, u), f1bar + (f2bar @ u[:, :, None])[..., 0])


def test_fit_normalisation_standardises_the_training_data():
    model = EnsembleModule(2, 1, num_members=2, hidden=(8,), periodic_inputs=(0,))
    data = scaled_data(512)
    model.fit_normalisation(data)
    x, u, y = (torch.as_tensor(a) for a in (data.states, data.controls, data.derivatives))
    z = (model.features(x) - model.feature_mean) / model.feature_std
    assert z.shape == (512, 3)  # sin theta, cos theta, thetadot
    torch.testing.assert_close(z.mean(0), torch.zeros(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std(0, correction=0), torch.ones(3), atol=1e-4, rtol=0)
    ys = (y - model.label_mean) / model.label_std
    torch.testing.assert_close(ys.std(0, correction=0), torch.ones(2), atol=1e-4, rtol=0)
    torch.testing.assert_close((u / model.control_scale).pow(2).mean().sqrt(), torch.tensor(1.0), atol=1e-4, rtol=0)
    # A constant component (no spread) gets scale 1 instead of a division by zero.
    flat = TransitionDataset(data.states, data.controls, np.c_[np.full(512, 3.0), data.derivatives[:, 1]])
    model.fit_normalisation(flat)
    assert model.label_std[0] == 1.0 and torch.isfinite(model.members(x)[0]).all()


def test_input_dims_and_periodic_inputs_shape_what_the_nets_see():
    model = EnsembleModule(3, 1, num_members=2, hidden=(8,), input_dims=(2,), periodic_inputs=(2,))
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(32, 3, generator=gen)
    model.fit_normalisation(TransitionDataset(x.numpy(), torch.randn(32, 1, generator=gen).numpy(),
                                              torch.randn(32, 3, generator=gen).numpy()))
    moved = x.clone()
    moved[:, :2] += torch.randn(32, 2, generator=gen) * 5  # translate px, py: invisible to the nets
    moved[:, 2] += 2 * math.pi  # a full turn of the heading: the same input
    for a, b in zip(model.members(x), model.members(moved)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="periodic_inputs"):
        EnsembleModule(3, 1, input_dims=(1, 2), periodic_inputs=(0,))


def test_std_is_the_population_std_across_members_by_default():
    data = pendulum_data(64)
    x = torch.as_tensor(data.states)
    pop = EnsembleModule(2, 1, num_members=4, hidden=(8,), seed=2)
    sample = EnsembleModule(2, 1, num_members=4, hidden=(8,), seed=2, std_ddof=1)
    for m in (pop, sample):
        m.fit_normalisation(data)
    f1, f2 = pop.members(x)
    s1, s2 = pop.std(x)
    torch.testing.assert_close(s1, (f1 - f1.mean(0)).pow(2).mean(0).sqrt())
    torch.testing.assert_close(s2, (f2 - f2.mean(0)).pow(2).mean(0).sqrt())
    torch.testing.assert_close(sample.std(x)[0], s1 * math.sqrt(4 / 3))
    for a, b in zip(pop.moments(x), (*pop.nominal(x), s1, s2)):
        torch.testing.assert_close(a, b)


def test_an_unnormalised_ensemble_refuses_to_predict():
    model = EnsembleModule(2, 1, num_members=2, hidden=(8,))
    with pytest.raises(RuntimeError, match="fit_normalisation"):
        model.nominal(torch.zeros(3, 2))
    loader = DataLoader(TensorDataset(torch.zeros(8, 2), torch.zeros(8, 1), torch.zeros(8, 2)), batch_size=4)
    with pytest.raises(RuntimeError, match="normalisation"):
        trainer(1).fit(model, train_dataloaders=loader)


# ------------------------------------------------------------------ training quality
def test_trained_ensemble_reaches_low_validation_error(trained):
    model, tr, data = trained
    label_std = data.derivatives.std(0)
    for i in range(2):
        assert tr.callback_metrics[f"val_rmse_{i}"] < 0.05 * label_std[i]
    assert tr.callback_metrics["val_loss"] < 0.01  # standardised MSE: 1 would be predicting the mean


def test_nominal_fields_match_the_true_pendulum_where_data_is_dense(trained):
    model, _, data = trained
    x = uniform(500, BOX_LO * 0.9, BOX_HI * 0.9, seed=11)
    with torch.no_grad():
        f1bar, f2bar = model.nominal(x)
    # True f2 = [0, -6]: a small absolute error relative to |f2| = 6 means f2bar is in physical units.
    f2_err = (f2bar - PENDULUM.f2(x)).abs().mean(0)[:, 0]
    assert f2_err[0] < 0.1 and f2_err[1] < 0.05 * 6.0
    f1_err = (f1bar - PENDULUM.f1(x)).abs().mean(0)
    assert (f1_err < 0.05 * torch.as_tensor(data.derivatives.std(0))).all()


def test_std_grows_away_from_the_data(trained):
    model, _, _ = trained
    inside = uniform(500, BOX_LO * 0.9, BOX_HI * 0.9, seed=12)
    outside = uniform(500, [2.5, 7.0], [3.1, 10.0], seed=13)
    with torch.no_grad():
        s1_in, s2_in = model.std(inside)
        s1_out, s2_out = model.std(outside)
    assert (s1_out.mean(0) > 5 * s1_in.mean(0)).all()
    assert s2_out[:, 1].mean() > 5 * s2_in[:, 1].mean()


# ------------------------------------------------------------------ checkpoints
def test_checkpoint_round_trip_predicts_identically(trained, tmp_path):
    model, tr, _ = trained
    path = tmp_path / "ensemble.ckpt"
    tr.save_checkpoint(path)
    x = uniform(64, [-3.0, -10.0], [3.0, 10.0], seed=14)
    u = uniform(64, [-0.25], [0.25], seed=15)
    with torch.no_grad():
        expected = (model(x, u), *model.std(x))
        for loaded in (load_ensemble(path), EnsembleModule.load_from_checkpoint(path, map_location="cpu").eval()):
            assert not loaded.training and loaded.num_members == 5 and loaded.hparams.hidden == (64, 64)
            for a, b in zip(expected, (loaded(x, u), *loaded.std(x))):
                assert torch.equal(a, b)
            buffers = dict(loaded.named_buffers())  # the normalisation statistics came back exactly
            assert all(torch.equal(b, buffers[name]) for name, b in model.named_buffers())
    # LightningCLI stores extra keys among the hyper-parameters; loading ignores them.
    ckpt = torch.load(path, weights_only=True)
    ckpt["hyper_parameters"]["_instantiator"] = "lightning.pytorch.cli.instantiate_module"
    torch.save(ckpt, path)
    with torch.no_grad():
        assert torch.equal(load_ensemble(path)(x, u), expected[0])


def test_resuming_from_a_checkpoint_continues_the_same_run(tmp_path):
    data = pendulum_data(300, seed=4)
    kwargs = dict(state_dim=2, control_dim=1, num_members=3, hidden=(16,), lr=1e-2, bootstrap=True, seed=3)

    def run(epochs: int, ckpt: str | None = None) -> tuple[EnsembleModule, pl.Trainer]:
        model = EnsembleModule(**kwargs)
        tr = trainer(epochs, default_root_dir=tmp_path)
        tr.fit(model, datamodule=TransitionDataModule(data, batch_size=64, seed=7), ckpt_path=ckpt)
        return model, tr

    straight, _ = run(4)
    _, first = run(2)
    first.save_checkpoint(tmp_path / "half.ckpt")
    resumed, tr = run(4, str(tmp_path / "half.ckpt"))
    assert tr.current_epoch == 4 and tr.global_step == 4 * 4
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_load_ensemble_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.ckpt: no such ensemble checkpoint file"):
        load_ensemble(tmp_path / "absent.ckpt")
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint")
    with pytest.raises(ValueError, match=r"notes.ckpt: not a torch ensemble checkpoint \(it is a text file"):
        load_ensemble(text)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}}, other)
    with pytest.raises(ValueError, match="not a robustreach ensemble checkpoint"):
        load_ensemble(other)


# ------------------------------------------------------------------ bootstrap
def test_bootstrap_resamples_differ_per_member_and_weight_the_loss():
    data = pendulum_data(40)
    model = EnsembleModule(2, 1, num_members=3, hidden=(8,), bootstrap=True, seed=0)
    model.fit_normalisation(data)
    model.set_bootstrap(len(data))
    counts = model.bootstrap_counts
    assert counts.shape == (3, 40) and (counts.sum(1) == 40).all()
    assert not torch.equal(counts[0], counts[1])
    # A sample member 0 did not draw cannot move member 0, but moves a member that drew it.
    i = int(torch.nonzero((counts[0] == 0) & (counts[1] > 0))[0])
    batch = [torch.as_tensor(a) for a in (data.states, data.controls, data.derivatives)] + [torch.arange(40)]

    def grads(y: torch.Tensor) -> torch.Tensor:
        model.zero_grad()
        model._member_losses([batch[0], batch[1], y, batch[3]], weighted=True).sum().backward()
        return model.net.head1_w.grad.clone()

    base = grads(batch[2])
    y = batch[2].clone()
    y[i] += 10.0
    moved = grads(y)
    assert torch.equal(base[0], moved[0]) and not torch.equal(base[1], moved[1])


# ------------------------------------------------------------------ data module
def test_datamodule_splits_are_seeded_disjoint_and_complete():
    data = pendulum_data(100)
    dm = TransitionDataModule(data, fractions=(0.6, 0.3, 0.1), seed=1)
    sizes = [len(dm.train_set), len(dm.val_set), len(dm.calibration_set)]
    assert sizes == [60, 30, 10]
    rows = np.concatenate([dm.train_set.states, dm.val_set.states, dm.calibration_set.states])
    assert len(np.unique(rows, axis=0)) == 100
    same = TransitionDataModule(data, fractions=(0.6, 0.3, 0.1), seed=1)
    assert np.array_equal(same.val_set.states, dm.val_set.states)
    other = TransitionDataModule(data, fractions=(0.6, 0.3, 0.1), seed=2)
    assert not np.array_equal(other.val_set.states, dm.val_set.states)
    no_cal = TransitionDataModule(data, fractions=(0.8, 0.2, 0.0))
    assert no_cal.calibration_set is None and len(no_cal.train_set) == 80


def test_train_loader_shuffles_reproducibly_and_covers_each_sample_once():
    dm = TransitionDataModule(pendulum_data(100), fractions=(0.7, 0.3, 0.0), batch_size=32, seed=3)

    def epoch(loader: DataLoader, e: int) -> torch.Tensor:
        loader.sampler.set_epoch(e)
        batches = list(loader)
        assert [len(b[0]) for b in batches] == [32, 32, 6]
        for x, u, y, idx in batches:  # the index addresses the same rows of the train split
            assert np.array_equal(x.numpy(), dm.train_set.states[idx.numpy()])
        return torch.cat([b[3] for b in batches])

    loader = dm.train_dataloader()
    e0, e1 = epoch(loader, 0), epoch(loader, 1)
    assert torch.equal(e0.sort().values, torch.arange(70)) and not torch.equal(e0, e1)
    again = TransitionDataModule(pendulum_data(100), fractions=(0.7, 0.3, 0.0), batch_size=32, seed=3)
    assert torch.equal(epoch(again.train_dataloader(), 1), e1)
    assert torch.equal(torch.cat([b[3] for b in dm.val_dataloader()]), torch.arange(30))


def test_datamodule_reads_a_saved_dataset_and_rejects_bad_settings(tmp_path):
    path = pendulum_data(50).save(tmp_path / "data.npz")
    assert len(TransitionDataModule(path).train_set) == 40
    with pytest.raises(ValueError, match="sum to 1"):
        TransitionDataModule(path, fractions=(0.5, 0.2, 0.2))
    with pytest.raises(ValueError, match="batch_size"):
        TransitionDataModule(path, batch_size=0)
    with pytest.raises(DataError, match="calibration split"):
        TransitionDataModule(pendulum_data(10), fractions=(0.9, 0.08, 0.02)).setup()
