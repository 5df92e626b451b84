"""Properties of the neural value solver: exact boundary condition, derivatives, VI sign convention,
tabulated fields, checkpoints, metrics, scenario bound, DDP, and agreement with the grid solver."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from robustreach.checkpoints import CheckpointError
from robustreach.neural import (CertificationConfig, GridReference, NetworkConfig, NeuralValue, Reference,
                                ValueNetwork, ValueTrainingConfig, certify, fit_value, safe_set_metrics,
                                violation_bound)
from robustreach.neural.certify import sample_safe_states
from robustreach.neural.networks import failure_with_gradient
from robustreach.neural.residual import hji_residual
from robustreach.neural.sampling import PointBatch
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.neural.table import StateTable, detect_dependencies
from robustreach.systems import Dubins3D, InvertedPendulum
from robustreach.systems.base import ControlBox, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel
from robustreach.checkpoints import load_value

ROOT = Path(__file__).resolve().parents[1]
NETWORKS = [NetworkConfig("siren", (32, 32)), NetworkConfig("mlp", (32, 32), "tanh"),
            NetworkConfig("mlp", (32, 32), "softplus")]


def _perturbed(net: ValueNetwork, seed: int = 0) -> ValueNetwork:
    """Give the output layer non-trivial weights so the correction is far from zero."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return net


@pytest.mark.parametrize("config", NETWORKS, ids=lambda c: f"{c.kind}-{c.activation}")
def test_boundary_condition_is_exact_at_zero_time_to_go(config):
    system = InvertedPendulum()
    net = _perturbed(ValueNetwork(config, system.domain, 0.7, scale=5.0))
    x = system.domain.sample(4096, generator=torch.Generator().manual_seed(1))
    l, grad_l = failure_with_gradient(system.failure, x)
    zero = torch.zeros(x.shape[0])
    for clamp in (True, False):
        assert torch.allclose(net.value(x, zero, l, clamp=clamp), l, atol=1e-6, rtol=0)
    v, _, _ = net.value_and_derivatives(x, zero, l, grad_l)
    assert (v - l).abs().max() <= 1e-6
    # Away from tau = 0 the perturbed network does move the value (the check above can fail).
    assert (net.value(x, torch.full_like(zero, 0.7), l, clamp=False) - l).abs().max() > 1e-2


@pytest.mark.parametrize("config", NETWORKS, ids=lambda c: f"{c.kind}-{c.activation}")
def test_hand_propagated_derivatives_equal_autograd(config):
    system = InvertedPendulum()
    net = _perturbed(ValueNetwork(config, system.domain, 0.7, scale=2.0)).double()
    g = torch.Generator().manual_seed(2)
    x = system.domain.sample(256, generator=g).double().requires_grad_(True)
    tau = (0.7 * torch.rand(256, generator=g)).double().requires_grad_(True)
    l = system.failure(x)
    grad_l = torch.autograd.grad(l.sum(), x, retain_graph=True)[0]
    v_ref = net.value(x, tau, l, clamp=False)
    gx_ref, gt_ref = torch.autograd.grad(v_ref.sum(), (x, tau))
    v, gx, gt = net.value_and_derivatives(x.detach(), tau.detach(), l.detach(), grad_l)
    assert torch.allclose(v, v_ref.detach(), atol=1e-10)
    assert torch.allclose(gx, gx_ref, atol=1e-8)
    assert torch.allclose(gt, gt_ref, atol=1e-8)


def test_bfloat16_hidden_layers_stay_close_to_float32():
    system = InvertedPendulum()
    net = ValueNetwork(NetworkConfig(), system.domain, 0.7, scale=2.0)
    x = system.domain.sample(512, generator=torch.Generator().manual_seed(7))
    tau = torch.full((512,), 0.5)
    l, grad_l = failure_with_gradient(system.failure, x)
    full = net.value_and_derivatives(x, tau, l, grad_l)
    net.layers.hidden_dtype = torch.bfloat16
    low = net.value_and_derivatives(x, tau, l, grad_l)
    for a, b in zip(full, low):
        assert (a - b).abs().max() <= 0.03 * (1 + a.abs().max())
        assert not torch.equal(a, b)  # the low-precision path really ran


def test_network_is_periodic_in_periodic_dimensions():
    system = InvertedPendulum()
    net = _perturbed(ValueNetwork(NetworkConfig(), system.domain, 0.7)).double()  # float64: no round-off
    x = system.domain.sample(512, generator=torch.Generator().manual_seed(3)).double()
    period = float(net.embed.width[0])  # 2 pi as the network holds it
    shifted = x + torch.tensor([period, 0.0], dtype=torch.float64)
    tau = torch.full((512,), 0.35, dtype=torch.float64)
    assert torch.allclose(net.correction(x, tau), net.correction(shifted, tau), atol=1e-8)
    moved = x + torch.tensor([0.0, 0.5], dtype=torch.float64)  # the other dim is not periodic
    assert not torch.allclose(net.correction(x, tau), net.correction(moved, tau), atol=1e-3)


def _drift_problem(c: float):
    """1-D ``xdot = c``, failure ``x < 0``: the BRT value is ``x`` if ``c >= 0`` and ``x + c tau`` if ``c < 0``."""
    domain = StateDomain((-1.0,), (1.0,))
    controls = ControlBox((-1.0,), (1.0,))

    def fields(x):
        b = x.shape[0]
        return ModelFields(torch.full((b, 1), c), torch.zeros(b, 1, 1), torch.zeros(b, 1), torch.zeros(b, 1, 1))

    model = UncertainModel(fields, controls, domain, "drift")
    x = torch.linspace(-0.9, 0.9, 101).unsqueeze(-1)
    tau = torch.linspace(0.0, 1.0, 101)
    batch = PointBatch(x, tau, x[:, 0], torch.ones_like(x), model.fields(x))
    return model, batch


@pytest.mark.parametrize("c", [-0.8, 0.8])
def test_residual_vanishes_on_the_analytic_value_and_not_on_the_time_reversed_one(c):
    model, batch = _drift_problem(c)
    net = ValueNetwork(NetworkConfig("mlp", (4,)), model.domain, horizon=1.0, scale=1.0)
    lo, hi = model.controls.tensors()

    def constant_correction(k: float) -> torch.Tensor:
        with torch.no_grad():  # NN == k, so V = x + tau * k
            for p in net.parameters():
                p.zero_()
            net.layers.linears[-1].bias.fill_(k)
        return hji_residual(net, batch, lo, hi)[0]

    right, wrong = (c, 0.0) if c < 0 else (0.0, -c)
    assert constant_correction(right).abs().max() < 1e-6
    assert constant_correction(wrong).abs().max() > 0.1


def test_table_finds_dependencies_and_interpolates():
    gen = torch.Generator().manual_seed(4)
    dubins = Dubins3D()
    dims = detect_dependencies(lambda x: dubins.f1(x), dubins.domain, gen)
    assert dims == [2]  # the drift depends on the heading only
    pend = InvertedPendulum()
    table = StateTable.tabulate(lambda x: pend.f1(x), pend.domain, gen, resolution=201)
    assert table.dims == [0, 1]
    x = pend.domain.sample(2000, generator=gen)
    err = (table(x) - pend.f1(x)).abs().max(0).values
    assert err[0] < 1e-4           # linear in thetadot: exact up to round-off
    assert err[1] < 5e-3           # sin(theta) between nodes 2 pi / 201 apart
    # Periodic wrap: between the last node and the seam the table interpolates towards the first node,
    # and one period further gives the same values.
    seam = torch.tensor([[math.pi - 1e-3, 1.0], [math.pi - 0.01, -2.0], [-math.pi + 1e-3, 3.0]])
    assert torch.allclose(table(seam), pend.f1(seam), atol=5e-3)
    assert torch.allclose(table(seam + torch.tensor([2 * math.pi, 0.0])), table(seam), atol=1e-5)


def _tiny_value(tmp_path: Path) -> tuple[NeuralValue, UncertainModel, InvertedPendulum]:
    system = InvertedPendulum()
    model = synthetic_robust_model(system)
    net = _perturbed(ValueNetwork(NetworkConfig("siren", (16, 16), first_omega=10), system.domain, 0.7))
    return NeuralValue.from_model(net, model, system, table_resolution=101), model, system


def test_checkpoint_round_trip_is_exact_and_self_contained(tmp_path):
    value, model, system = _tiny_value(tmp_path)
    value.level = 0.0123
    path = value.save(tmp_path / "v.ckpt")
    loaded = load_value(path)
    assert isinstance(loaded, NeuralValue) and loaded.failure_spec["kind"] == "system"
    x = system.domain.sample(500, generator=torch.Generator().manual_seed(5))
    assert torch.equal(loaded.value(x), value.value(x))
    assert torch.equal(loaded.gradient(x), value.gradient(x))
    assert loaded.level == pytest.approx(0.0123)
    # The tabulated fields reproduce the uncertain model they were taken from.
    f_true, f_tab = model.fields(x), loaded.fields(x)
    assert (f_tab.f1 - f_true.f1).abs().max() < 1e-2 and (f_tab.D1 - f_true.D1).abs().max() < 1e-4
    assert torch.allclose(f_tab.f2, f_true.f2, atol=1e-5) and torch.allclose(f_tab.D2, f_true.D2, atol=1e-4)
    assert torch.equal(loaded.safe_control(x), value.safe_control(x))
    # V = min(l, ...) never exceeds the failure function.
    assert (loaded.value(x) <= system.failure(x) + 1e-7).all()


def test_safe_state_sampler_equals_plain_rejection_and_draws_until_a_tiny_set_is_sampled(tmp_path):
    """The certificate's sampler skips the network where ``l <= level`` (``V <= l``); that must not change
    which states it returns (the same draws give the same states as plain rejection on ``V``), and a set of
    a small share of the box must get the requested count, not what a fixed number of draws finds."""
    from robustreach.neural.certify import _value_ceiling

    value, _, system = _tiny_value(tmp_path)
    floored = NeuralValue(ValueNetwork(value.net.config, system.domain, 0.7, floor=0.3), value.failure_spec,
                          value.field_store, value.controls, value.domain, value.system)
    x = system.domain.sample(20_000, generator=torch.Generator().manual_seed(1))
    for v in (value, floored):
        assert (v.value(x) <= _value_ceiling(v, x) + 1e-7).all()
    v_all = value.value(x)
    level = float(torch.quantile(v_all, 0.5))
    got, got_v = sample_safe_states(value, 300, level, torch.Generator().manual_seed(2), batch=1000)
    plain_x = system.domain.sample(1000, generator=torch.Generator().manual_seed(2))
    plain = plain_x[value.value(plain_x) > level][:300]
    assert plain.shape[0] == 300  # one batch of 1000 draws holds about 500 states above the median
    assert torch.equal(got, plain) and (got_v > level).all()
    # A set of about 0.05% of the box: 50 states need about 10^5 draws, 100 batches of 1000 find ~25.
    tiny = float(torch.quantile(v_all, 0.9995))
    few, _ = sample_safe_states(value, 50, tiny, torch.Generator().manual_seed(3), batch=1000, max_drawn=50_000)
    full, full_v = sample_safe_states(value, 50, tiny, torch.Generator().manual_seed(3), batch=1000)
    assert few.shape[0] < 50 and full.shape[0] == 50 and (full_v > tiny).all()


def test_certificate_tunes_shell_after_shell_until_narrower_and_narrower_shells_hold_no_failure(tmp_path, monkeypatch):
    """Failures sit just above whatever level is current, so one tuning shell above the starting level
    leaves failing states above the raised one. Under an oracle where every state with ``V < c`` fails,
    each tuning round after the first must sample only the shell above the level its predecessors raised
    (a quarter as wide after each clean round, the full width again after a failure), the level must end at
    the largest failing value seen (below ``c``), and tuning must stop after ``1 + tune_narrowing`` clean shells."""
    cert = sys.modules["robustreach.neural.certify"]  # the package's ``certify`` names the function
    value, model, system = _tiny_value(tmp_path)
    v = value.value(system.domain.sample(20_000, generator=torch.Generator().manual_seed(4)))
    c = float(torch.quantile(v[v > 0], 0.5))
    calls = []

    def oracle(val, x, *args):
        vx = val.value(x)
        calls.append((vx, vx < c))
        return vx < c, torch.zeros(x.shape[0], dtype=torch.bool), vx - c

    monkeypatch.setattr(cert, "rollout_outcomes", oracle)
    result = certify(value, model, config=CertificationConfig(tune_samples=2000, tune_band=c / 3, samples=0,
                                                              tune_narrowing=2, max_tune_rounds=50))
    assert len(calls) == result.tune_rounds and 4 <= result.tune_rounds < 50
    level, clean = float(value.level), 0
    for i, (vx, failed) in enumerate(calls):
        # every round samples above the level its predecessors raised; rounds after the first, the shell only
        assert bool((vx > level).all()) and (i == 0 or bool((vx < level + c / 3 / 4 ** clean).all()))
        if failed.any():
            level, clean = max(level, float(vx[failed].max())), 0
        else:
            clean += 1
    assert clean == 3 and bool(calls[-4][1].any())
    assert result.delta == level < c and result.tune_failures == sum(int(f.sum()) for _, f in calls)
    with pytest.raises(ValueError, match="tune_narrowing"):
        CertificationConfig(tune_narrowing=-1)


def test_loading_a_bad_file_names_it(tmp_path):
    value, _, _ = _tiny_value(tmp_path)
    good = value.save(tmp_path / "good.ckpt")
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(good.read_bytes()[:200])
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "epoch": 3}, foreign)  # what a Lightning training checkpoint looks like
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_text("not a checkpoint")
    for path in (truncated, foreign, garbage, tmp_path / "missing.ckpt"):
        with pytest.raises(ValueError, match=path.name):
            load_value(path)
    with pytest.raises(CheckpointError):
        load_value(foreign)


def test_safe_set_metrics_on_known_sets():
    ref = np.array([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
    net = np.array([1.0, 1.0, 1.0, -1.0, 1.0, -1.0, -1.0, -1.0])
    m = safe_set_metrics(net, ref)
    assert m["iou"] == pytest.approx(3 / 5)
    assert m["false_safe"] == pytest.approx(1 / 4)
    assert m["recovered"] == pytest.approx(3 / 4)
    assert m["value_mse"] == pytest.approx(8 / 8)
    assert safe_set_metrics(net, ref, level=2.0)["false_safe"] == 0.0


def test_violation_bound_matches_the_closed_form_and_grows_with_failures():
    beta, n = 1 - 1e-6, 10_000
    assert violation_bound(n, 0, beta) == pytest.approx(1 - (1 - beta) ** (1 / n), rel=1e-9)
    bounds = [violation_bound(n, k, beta) for k in range(5)]
    assert all(a < b for a, b in zip(bounds, bounds[1:]))
    assert violation_bound(n, n, beta) == 1.0


def test_fit_resumes_from_a_lightning_checkpoint(tmp_path):
    from lightning.pytorch.callbacks import ModelCheckpoint

    system = InvertedPendulum()
    model = synthetic_robust_model(system)
    small = dict(batch_points=256, pool_size=2048, table_resolution=21)
    ckpt = ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=5, save_last=True)
    first = fit_value(model, system, 0.7, ValueTrainingConfig(steps=10, **small),
                      trainer_kwargs={"callbacks": [ckpt], "enable_checkpointing": True, "default_root_dir": str(tmp_path)})
    assert first.info["steps"] == 10
    resumed = fit_value(model, system, 0.7, ValueTrainingConfig(steps=15, **small), ckpt_path=str(tmp_path / "last.ckpt"),
                        trainer_kwargs={"default_root_dir": str(tmp_path)})
    assert resumed.info["steps"] == 15
    # A Lightning training checkpoint is not a value checkpoint, and says so.
    with pytest.raises(CheckpointError, match="last.ckpt"):
        load_value(tmp_path / "last.ckpt")


def test_intermediate_validations_score_a_subsample_and_the_last_every_reference_state():
    system = InvertedPendulum()
    model = synthetic_robust_model(system)
    x = system.domain.sample(3000, generator=torch.Generator().manual_seed(0)).double().numpy()
    reference = Reference(x, np.minimum(system.failure_np(x)[0], 0.1))
    cfg = ValueTrainingConfig(steps=9, batch_points=128, pool_size=1024, table_resolution=21, validation_interval=3,
                              validation_points=500)
    history = fit_value(model, system, 0.7, cfg, reference=reference).info["history"]
    assert [r["step"] for r in history] == [3, 6, 9]
    assert [r["points"] for r in history] == [500, 500, 3000]
    # A fit stopped before its steps still ends with a validation on every state.
    stopped = fit_value(model, system, 0.7, cfg, reference=reference, trainer_kwargs={"max_steps": 6}).info["history"]
    assert [(r["step"], r["points"]) for r in stopped] == [(3, 500), (6, 500), (6, 3000)]
    assert ValueTrainingConfig(validation_points=0).validation_points == 0
    with pytest.raises(ValueError, match="validation_points"):
        ValueTrainingConfig(validation_points=-1)


def test_ddp_fit_with_two_cpu_processes(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "ddp_smoke.py"), "--out", str(tmp_path),
                           "--steps", "6"], capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(r["world_size"] == 2 and r["global_step"] == 6 for r in ranks)
    assert ranks[0]["weights_checksum"] == pytest.approx(ranks[1]["weights_checksum"], abs=1e-9)  # synced
    assert ranks[0]["pool_checksum"] != ranks[1]["pool_checksum"]  # per-rank sampling
    assert isinstance(load_value(tmp_path / "value.ckpt"), NeuralValue)


def test_learnt_robust_pendulum_matches_the_grid_and_certifies(tmp_path):
    """Within a small budget the network's robust safe set matches the grid's (IoU >= 0.9)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: robust to a shared CPU, where two threads can run 5x slower
    from robustreach.grid import Grid, SolverSettings, solve_brt

    system = InvertedPendulum()
    model = synthetic_robust_model(system)
    grid = Grid.from_domain(system.domain, 101)
    solution = solve_brt(model, system.failure, grid, SolverSettings(compile=False), 0.7, device="cpu",
                         progress=False)
    config = ValueTrainingConfig(steps=900, batch_points=4096, pool_size=50_000, validation_interval=300,
                                 table_resolution=101)
    # The budget is the step count (900 steps of 4096 points: about 35 s on one quiet core, well under
    # the 2 minutes); wall time is measured by scripts/bench_neural.py, not asserted here.
    value = fit_value(model, system, 0.7, config, reference=(solution, grid),
                      trainer_kwargs={"default_root_dir": str(tmp_path)})
    history = value.info["history"]
    assert [h["step"] for h in history] == [300, 600, 900]
    assert history[-1]["iou"] >= 0.9, history

    # The trained value's exact boundary condition, via the public API: the failure function it solved,
    # the system's with the conservative edge margin, which only binds near the speed edges.
    x = system.domain.sample(2048, generator=torch.Generator().manual_seed(6))
    assert (value.value(x, tau=0.0) - value.failure(x)).abs().max() <= 1e-6
    inner = (x[:, 1].abs() < 0.9 * system.domain.hi[1])
    assert torch.equal(value.failure(x)[inner], system.failure(x)[inner])

    # Certification undoes an optimistic level: starting from {V > -0.1}, it raises the level until
    # the sampled safe states survive worst-case rollouts, so almost no grid-unsafe state stays in.
    ref = GridReference(grid.axes_np(), solution.value.numpy(), grid.periodic)
    v_grid = value.value(torch.as_tensor(ref.points(), dtype=torch.float32)).numpy()
    value.level = -0.1
    result = certify(value, model, config=CertificationConfig(tune_samples=2000, samples=1000, dt=0.01))
    assert result.delta > -0.05
    assert result.epsilon == pytest.approx(violation_bound(result.samples, result.failures, result.beta))
    optimistic = safe_set_metrics(v_grid, ref.value, level=-0.1)["false_safe"]
    certified = safe_set_metrics(v_grid, ref.value, level=result.delta)["false_safe"]
    assert certified < 0.02 < optimistic
    torch.set_num_threads(threads)


def test_slope_weighted_residual_loss_divides_each_point_by_one_plus_the_failure_slope():
    from robustreach.neural import ValueTrainingConfig
    from robustreach.neural.module import ValueModule, slope_weight

    l = torch.tensor([[0.5, 2.0], [3.0, -1.0]])
    grad = torch.tensor([[[3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]]])  # the smallest part's slopes: 5, 1
    assert torch.allclose(slope_weight(l, grad), torch.tensor([6.0, 2.0]))
    assert torch.allclose(slope_weight(l[:, 0], grad[:, 0]), torch.tensor([6.0, 1.0]))
    model, batch = _drift_problem(0.8)
    plain = ValueModule(model, lambda x: x[:, 0], 1.0, ValueTrainingConfig(hidden=(4,)))
    weighted = ValueModule(model, lambda x: x[:, 0], 1.0, ValueTrainingConfig(hidden=(4,), residual_weight="failure_slope"))
    weighted.net.load_state_dict(plain.net.state_dict())
    lo, hi = model.controls.tensors()
    r, _ = hji_residual(plain.net, batch, lo, hi)
    assert torch.allclose(weighted.residual_loss(batch, lo, hi), (r.abs() / slope_weight(batch.l, batch.grad_l)).mean())
    assert torch.allclose(plain.residual_loss(batch, lo, hi), r.abs().mean())


def test_tuning_proposals_are_states_of_the_set_near_its_known_states_and_join_every_tuning_round(tmp_path, monkeypatch):
    """``tune_proposals`` adds, to each tuning round, states of ``{V > delta}`` drawn by Gaussian steps from the set's
    states found so far: inside the box, above the level, within a few steps of a seed; none without seeds."""
    from robustreach.neural.certify import propose_safe_states

    cert = sys.modules["robustreach.neural.certify"]
    value, model, system = _tiny_value(tmp_path)
    gen = torch.Generator().manual_seed(6)
    v = value.value(system.domain.sample(20_000, generator=torch.Generator().manual_seed(7)))
    level = float(torch.quantile(v, 0.99))
    seeds, _ = sample_safe_states(value, 50, level, gen)
    x, vx = propose_safe_states(value, seeds, 400, level, 0.02, gen)
    assert x.shape[0] == 400 and (vx > level).all() and system.domain.contains(x).all()
    lo, hi = system.domain.tensors()
    gap = ((x[:, None, :] - seeds[None]) / (hi - lo)).abs().amax(-1).amin(-1)  # nearest seed, in box widths
    assert float(gap.max()) < 6 * 0.02
    assert propose_safe_states(value, seeds[:0], 400, level, 0.02, gen)[0].shape[0] == 0
    calls = []

    def no_failures(val, xs, *args):
        calls.append(val.value(xs))
        return torch.zeros(xs.shape[0], dtype=torch.bool), torch.zeros(xs.shape[0], dtype=torch.bool), torch.ones(xs.shape[0])

    monkeypatch.setattr(cert, "rollout_outcomes", no_failures)
    value.level = level
    plain = certify(value, model, config=CertificationConfig(tune_samples=200, samples=0, tune_narrowing=1))
    sizes_plain = [c.shape[0] for c in calls]
    calls.clear()
    proposed = certify(value, model, config=CertificationConfig(tune_samples=200, samples=0, tune_narrowing=1,
                                                                tune_proposals=300))
    assert plain.tune_rounds == proposed.tune_rounds == 2
    assert [c.shape[0] for c in calls] == [n + 300 for n in sizes_plain]
    assert all(bool((c > level).all()) for c in calls)
    with pytest.raises(ValueError, match="tune_proposals"):
        CertificationConfig(tune_proposals=-1)


def test_rollout_margin_is_the_smallest_failure_value_along_the_rollout_and_negative_exactly_on_failure(tmp_path):
    from robustreach.neural.rollouts import controller_rollout, rollout_outcomes

    value, _, system = _tiny_value(tmp_path)
    x = system.domain.sample(300, generator=torch.Generator().manual_seed(8))
    failed, left, margin = rollout_outcomes(value, x, dt=0.02)
    r = controller_rollout(value, x, 0.02)
    assert torch.equal(failed, r.failed) and torch.equal(left, r.left_domain)
    direct = torch.stack([value.failure(r.states[:, t]) for t in range(r.states.shape[1])], 1).amin(1)
    assert torch.allclose(margin, direct) and torch.equal(margin < 0, failed) and 0 < int(failed.sum()) < 300


def test_falsifying_proposals_find_a_thin_failing_patch_that_uniform_and_shell_tuning_miss(tmp_path, monkeypatch):
    """Under an oracle whose failing states are a small patch of the set (a ball of 1.5% of each domain width), with
    margins that shrink towards it, tuning on uniform and shell draws alone finds too few failing states to raise
    the level over the patch; with ``tune_falsify`` the proposals near the failing and closest-to-failing states
    concentrate there, more failing states are found, and the level rises to within a fifth of the gap that
    plain tuning leaves below the patch's top value."""
    cert = sys.modules["robustreach.neural.certify"]
    value, model, system = _tiny_value(tmp_path)
    lo, hi = system.domain.tensors()
    safe, _ = sample_safe_states(value, 1, 0.0, torch.Generator().manual_seed(9))
    centre, radius = safe[0], 0.015 * (hi - lo)

    def patch_oracle(val, x, *args):
        dist = ((x - centre) / radius).norm(dim=-1)  # 1 on the patch's edge
        return dist < 1, torch.zeros(x.shape[0], dtype=torch.bool), dist - 1

    monkeypatch.setattr(cert, "rollout_outcomes", patch_oracle)
    near = centre + radius * (2 * torch.rand(20_000, 2, generator=torch.Generator().manual_seed(10)) - 1)
    top = float(value.value(near[((near - centre) / radius).norm(dim=-1) < 1]).max())
    config = dict(tune_samples=400, tune_band=1.0, samples=0, max_tune_rounds=6, tune_narrowing=1, seed=1)
    plain = certify(value, model, config=CertificationConfig(**config))
    falsified = certify(value, model, config=CertificationConfig(**config, tune_falsify=400))
    assert falsified.tune_failures > 5 * max(plain.tune_failures, 1)
    assert falsified.delta < top + 1e-3 and top - falsified.delta < 0.2 * (top - plain.delta)
    with pytest.raises(ValueError, match="tune_falsify"):
        CertificationConfig(tune_falsify=-1)


def test_auto_compiles_exactly_the_fits_long_enough_to_repay_a_cold_compile(monkeypatch):
    from robustreach.neural import ValueTrainingConfig
    from robustreach.neural.config import COMPILE_STEPS_FROM
    from robustreach.neural.module import ValueModule

    auto = ValueTrainingConfig(steps=COMPILE_STEPS_FROM - 1, hidden=(4,))
    assert auto.compile == "auto" and not auto.compiles()
    assert ValueTrainingConfig(steps=COMPILE_STEPS_FROM).compiles()
    assert ValueTrainingConfig(steps=10, compile=True).compiles()
    assert not ValueTrainingConfig(steps=10**5, compile=False).compiles()
    assert not ValueTrainingConfig(steps=10**5, hold=0.1).compiles()  # the held backup never compiles
    with pytest.raises(ValueError, match="compile"):
        ValueTrainingConfig(compile="sometimes")
    compiled = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: compiled.append(fn) or fn)
    model, _ = _drift_problem(0.8)
    ValueModule(model, lambda x: x[:, 0], 1.0, auto)
    assert compiled == []
    ValueModule(model, lambda x: x[:, 0], 1.0, ValueTrainingConfig(steps=COMPILE_STEPS_FROM, hidden=(4,)))
    assert len(compiled) == 2  # the residual loss and the rollout loss
