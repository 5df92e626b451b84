"""Issue 15 for the data and ensemble stages: no code runs from a crafted checkpoint, saves are atomic,
an interrupted fit-ensemble resumes to the same result, and bad data is split, refused or dropped with
the file's line numbers."""
from __future__ import annotations

import csv
import os
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from robustreach.config import LoggerConfig, TrainerConfig
from robustreach.data import (DataError, TrajectoryFileConfig, TransitionDataset, VehicleTrajectoryConfig,
                              collect_trajectories, load_trajectories)
from robustreach.ensemble import EnsembleModule, SafeCheckpointIO, fit_ensemble, load_ensemble, train_ensemble
from robustreach.ensemble.config import CheckpointConfig, EnsembleConfig, SplitConfig
from robustreach.errors import UserError
from robustreach.systems import InvertedPendulum, PayloadTurtleBot
from robustreach.trusted_load import RESUME_KEYS, CheckpointReadError, check_resumable, load_trusted

PENDULUM = InvertedPendulum()
TINY = EnsembleConfig(num_members=2, hidden=[8], lr=1e-2, max_epochs=4, seed=1)


def pendulum_data(n: int = 200, seed: int = 0) -> TransitionDataset:
    gen = torch.Generator().manual_seed(seed)
    x = PENDULUM.domain.sample(n, gen) * 0.5
    u = PENDULUM.controls.sample(n, gen)
    return TransitionDataset(x.numpy(), u.numpy(), PENDULUM.dynamics(x, u).numpy(), {"source": "test"})


def quiet(epochs: int, **kw) -> dict:
    return dict(max_epochs=epochs, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                enable_progress_bar=False, enable_model_summary=False, **kw)


def cli(*args: str, env: dict | None = None, cwd: Path | None = None) -> subprocess.Popen:
    full_env = {**os.environ, "ROBUSTREACH_THREADS": "1", "WANDB_MODE": "offline", **(env or {})}
    return subprocess.Popen([sys.executable, "-m", "robustreach", *args], env=full_env, cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# ------------------------------------------------------------------ crafted checkpoints
@pytest.fixture
def crafted(tmp_path, monkeypatch, code_payload):
    """A resumable-looking Lightning checkpoint carrying a payload, with the unsafe override set."""
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    marker = tmp_path / "marker"
    path = tmp_path / "evil.ckpt"
    module = EnsembleModule(2, 1, num_members=2, hidden=(4,))
    torch.save({"state_dict": module.state_dict(), "optimizer_states": [], "loops": {}, "epoch": 0,
                "global_step": 0, "robustreach": {"kind": "robustreach-ensemble-v1"},
                "hyper_parameters": dict(module.hparams), "callbacks": {"x": code_payload(marker)}}, path)
    # The payload is live: an unrestricted load (what an unset weights_only becomes) runs it.
    torch.load(path)
    assert marker.read_text() == "ran"
    marker.unlink()
    return path, marker


def test_a_crafted_checkpoint_never_runs_through_any_loader(crafted, tmp_path):
    path, marker = crafted
    loaders = [load_trusted, check_resumable, load_ensemble,
               lambda p: EnsembleModule.load_from_checkpoint(p),
               lambda p: SafeCheckpointIO().load_checkpoint(p, weights_only=False),
               lambda p: fit_ensemble(pendulum_data(), {"num_members": 2, "hidden": (4,)}, quiet(1), ckpt_path=p)]
    for load in loaders:
        with pytest.raises(CheckpointReadError, match=r"evil.ckpt: refused: .*could run code \(found exec\)"):
            load(path)
        assert not marker.exists()


def test_fit_ensemble_resume_refuses_a_crafted_checkpoint_through_the_cli(crafted, tmp_path):
    path, marker = crafted
    pendulum_data().save(tmp_path / "data.npz")
    proc = cli("fit-ensemble", f"--data={tmp_path / 'data.npz'}", f"--out={tmp_path / 'out.ckpt'}",
               f"--resume={path}", "--logger.kind=none", env={"TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1"})
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    assert "refused" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not marker.exists() and not (tmp_path / "out.ckpt").exists()


def test_check_resumable_refuses_exports_damage_and_other_settings(tmp_path, one_thread):
    data = pendulum_data()
    module, tr = fit_ensemble(data, {"num_members": 2, "hidden": (4,)}, quiet(1))
    full, weights = tmp_path / "full.ckpt", tmp_path / "weights.ckpt"
    tr.save_checkpoint(full)
    tr.save_checkpoint(weights, weights_only=True)
    assert set(RESUME_KEYS) <= set(check_resumable(full))
    with pytest.raises(CheckpointReadError, match="weights.ckpt: cannot resume from it: no optimizer_states"):
        check_resumable(weights)
    blob = full.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointReadError, match="cut.ckpt: damaged or unreadable"):
        check_resumable(tmp_path / "cut.ckpt")
    with pytest.raises(CheckpointReadError, match=r"other settings \(hidden: checkpoint \[4\], now \[5\]"):
        fit_ensemble(data, {"num_members": 2, "hidden": (5,)}, quiet(2), ckpt_path=full)
    with pytest.raises(CheckpointReadError, match="split seed: checkpoint 0, now 3"):
        fit_ensemble(data, {"num_members": 2, "hidden": (4,)}, quiet(2), {"seed": 3}, ckpt_path=full)


def test_load_ensemble_refuses_non_finite_or_inconsistent_contents(tmp_path, one_thread):
    module, tr = fit_ensemble(pendulum_data(), {"num_members": 2, "hidden": (4,)}, quiet(1))
    good = tmp_path / "good.ckpt"
    tr.save_checkpoint(good)
    for name, change, match in [("nan", lambda c: c["state_dict"]["net.head1_w"].view(-1)[0].fill_(float("nan")),
                                 "'net.head1_w' has NaN"),
                                ("scale", lambda c: c["state_dict"]["label_std"].fill_(-1.0), "'label_std' must be positive"),
                                ("shape", lambda c: c["hyper_parameters"].update(hidden=(7,)), "inconsistent ensemble"),
                                ("hparam", lambda c: c["hyper_parameters"].update(num_members=0), "inconsistent ensemble")]:
        ckpt = torch.load(good, weights_only=True)
        change(ckpt)
        torch.save(ckpt, tmp_path / f"{name}.ckpt")
        with pytest.raises(CheckpointReadError, match=f"{name}.ckpt: .*{match}"):
            load_ensemble(tmp_path / f"{name}.ckpt")


def _tensors(obj):
    """Every tensor in a nested checkpoint, in a fixed order."""
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _tensors(v)


def test_a_flipped_bit_inside_a_tensor_is_refused(tmp_path, one_thread):
    _, tr = fit_ensemble(pendulum_data(), {"num_members": 2, "hidden": (4,)}, quiet(1))
    good, bad = tmp_path / "good.ckpt", tmp_path / "flipped.ckpt"
    tr.save_checkpoint(good)
    with zipfile.ZipFile(good) as archive:  # torch stores tensors uncompressed, one record a storage
        record = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    blob = bytearray(good.read_bytes())
    name_len, extra_len = struct.unpack("<HH", blob[record.header_offset + 26: record.header_offset + 30])
    blob[record.header_offset + 30 + name_len + extra_len + record.file_size // 2] ^= 0x40
    bad.write_bytes(bytes(blob))
    # torch.load alone does not notice: a stored tensor silently changes.
    before, after = (list(_tensors(torch.load(p, weights_only=True))) for p in (good, bad))
    assert len(before) == len(after) and sum(not torch.equal(a, b) for a, b in zip(before, after)) == 1
    with pytest.raises(CheckpointReadError, match=r"flipped.ckpt: damaged ensemble checkpoint: record .* fails its CRC-32"):
        load_ensemble(bad)


# ------------------------------------------------------------------ atomic saves
def _write_part_then_fail(*args, **kwargs):
    """Stands in for np.savez_compressed(fh, ...) or torch.save(obj, fh): a fragment, then a full disk."""
    fh = next(a for a in args if hasattr(a, "write"))
    fh.write(b"PK\x03\x04 a fragment")
    raise OSError(28, "No space left on device")


def test_a_save_that_fails_midway_keeps_the_previous_file(tmp_path, monkeypatch):
    old, new = pendulum_data(50, seed=1), pendulum_data(60, seed=2)
    path = old.save(tmp_path / "data.npz")
    monkeypatch.setattr(np, "savez_compressed", _write_part_then_fail)
    with pytest.raises(OSError, match="No space left"):
        new.save(path)
    back = TransitionDataset.load(path)
    np.testing.assert_array_equal(back.states, old.states)
    ckpt = tmp_path / "train.ckpt"
    SafeCheckpointIO().save_checkpoint({"w": torch.arange(3.0)}, ckpt)
    monkeypatch.setattr(torch, "save", _write_part_then_fail)
    with pytest.raises(OSError, match="No space left"):
        SafeCheckpointIO().save_checkpoint({"w": torch.zeros(3)}, ckpt)
    assert torch.equal(load_trusted(ckpt)["w"], torch.arange(3.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.npz", "train.ckpt"]  # no temporaries left


# ------------------------------------------------------------------ SIGINT and --resume
def _fit_args(tmp: Path, data: Path, out: Path, epochs: int) -> list[str]:
    return ["fit-ensemble", f"--data={data}", f"--out={out}", "--model.num_members=2", "--model.hidden=[8]",
            "--model.lr=0.01", "--model.bootstrap=true", f"--model.max_epochs={epochs}", "--split.batch_size=64",
            "--trainer.accelerator=cpu", "--trainer.devices=1", "--trainer.progress_bar=false",
            "--checkpoints.last_every_n_epochs=1", "--checkpoints.every_n_epochs=0",
            f"--trainer.default_root_dir={tmp}"]


def test_sigint_saves_a_checkpoint_and_resume_ends_with_the_uninterrupted_result(tmp_path, one_thread):
    from robustreach.commands.fit_ensemble import fit_ensemble_command

    epochs = 120
    data = pendulum_data(200).save(tmp_path / "data.npz")
    # The uninterrupted reference, in this process (one thread, as the CLI runs below).
    reference = tmp_path / "ref" / "ens.ckpt"
    fit_ensemble_command(EnsembleConfig(num_members=2, hidden=[8], lr=0.01, bootstrap=True, max_epochs=epochs),
                         SplitConfig(batch_size=64), TrainerConfig(accelerator="cpu", devices=1, progress_bar=False,
                                                                   default_root_dir=str(tmp_path)),
                         LoggerConfig(kind="none"), CheckpointConfig(last_every_n_epochs=0, every_n_epochs=0),
                         str(data), str(reference), None, False, {})
    out = tmp_path / "run" / "ens.ckpt"
    last = tmp_path / "run" / "ens_training" / "last.ckpt"
    proc = cli(*_fit_args(tmp_path, data, out, epochs), "--logger.kind=none")
    deadline = time.monotonic() + 300
    while not last.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)  # polling for the file, not a timing assertion
    assert last.exists(), proc.communicate()[1]
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "--resume" in stdout and not out.exists()
    stopped = load_trusted(last)
    done = stopped["epoch"] + 1  # Lightning stores the index of the epoch that just ended
    assert 1 <= done < epochs and stopped["global_step"] == done * 3  # 160 train samples, batches of 64
    assert stopped["optimizer_states"][0]["state"]  # Adam's moments are in it

    logs = tmp_path / "logs"
    proc = cli(*_fit_args(tmp_path, data, out, epochs), "--resume=last", "--logger.kind=csv",
               f"--logger.save_dir={logs}")
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    with open(next(logs.rglob("metrics.csv")), newline="") as fh:
        logged = sorted({int(row["epoch"]) for row in csv.DictReader(fh)})
    assert logged == list(range(done, epochs))  # it trained only the epochs the first run had not
    final, ref = load_trusted(out), load_trusted(reference)
    assert final["epoch"] == ref["epoch"] and final["global_step"] == ref["global_step"] == epochs * 3
    assert final["state_dict"].keys() == ref["state_dict"].keys()
    for key in ref["state_dict"]:
        assert torch.equal(final["state_dict"][key], ref["state_dict"][key]), key
    for a, b in zip(final["optimizer_states"][0]["state"].values(), ref["optimizer_states"][0]["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_fit_ensemble_default_out_and_existing_out(tmp_path):
    from robustreach.commands import fit_ensemble as command

    assert not Path(command.DEFAULT_OUT).parts[0] == "checkpoints"
    data = pendulum_data().save(tmp_path / "data.npz")
    existing = tmp_path / "ens.ckpt"
    existing.write_bytes(b"keep me")
    args = (TINY, SplitConfig(), TrainerConfig(accelerator="cpu"), LoggerConfig(kind="none"), CheckpointConfig())
    with pytest.raises(UserError, match="ens.ckpt exists; pass --overwrite"):
        command.fit_ensemble_command(*args, str(data), str(existing), None, False, {})
    assert existing.read_bytes() == b"keep me"
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(UserError, match="not writable"):
        command.fit_ensemble_command(*args, str(data), str(blocker / "ens.ckpt"), None, False, {})
    with pytest.raises(UserError, match="--resume last: no .*last.ckpt"):
        command.fit_ensemble_command(*args, str(data), str(tmp_path / "new.ckpt"), "last", False, {})


# ------------------------------------------------------------------ train_ensemble and collect_trajectories
def test_train_ensemble_matches_the_studies_trainer_and_honours_trainer_config(one_thread):
    data = pendulum_data()
    module, _ = train_ensemble(data, TINY, seed=3)
    # What both studies hand-built: one CPU device, no logger, 80/20 split seeded like the members.
    by_hand, _ = fit_ensemble(data, {**TINY.module_kwargs(), "seed": 3}, quiet(TINY.max_epochs),
                              {"fractions": [0.8, 0.2, 0.0], "seed": 3, "batch_size": 256})
    for a, b in zip(module.state_dict().values(), by_hand.state_dict().values()):
        assert torch.equal(a, b)
    assert not module.training
    double, trainer = train_ensemble(data, TINY, TrainerConfig(accelerator="cpu", devices=1, precision="64-true"))
    assert isinstance(trainer.accelerator, pl.accelerators.CPUAccelerator) and trainer.precision == "64-true"
    assert double.net.head1_w.dtype == torch.float64 and trainer.logger is None and trainer.global_step == 4


def test_collect_trajectories_keeps_whole_runs_inside_the_arena():
    system = PayloadTurtleBot()
    cfg = VehicleTrajectoryConfig(trajectories=6, duration=2.0, state_noise_std=0.0, seed=4)
    data = collect_trajectories(system, cfg)
    again = collect_trajectories(system, cfg)
    np.testing.assert_array_equal(data.states, again.states)
    assert data.meta["trajectories"] <= 6 and len(data) <= 6 * 40
    assert (system.failure(torch.as_tensor(data.states)) >= -0.05).all()  # midpoints of samples in the arena
    x, u = torch.as_tensor(data.states), torch.as_tensor(data.controls)
    err = (system.dynamics(x, u) - torch.as_tensor(data.derivatives)).abs().mean(0)
    assert (err[:3] < 0.05).all()  # noise-free midpoint differences of poses track the true rates


# ------------------------------------------------------------------ bad data
def write_log(path: Path, rows: list[list[float]], header: str = "t,theta,thetadot,u") -> Path:
    path.write_text(header + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    return path


def log_config(path: Path, **kw) -> TrajectoryFileConfig:
    return TrajectoryFileConfig(path=str(path), time="t", states=["theta", "thetadot"], controls=["u"],
                                min_samples=2, **kw)


def test_a_time_gap_inside_a_trajectory_splits_it(tmp_path):
    t = np.r_[np.arange(10) * 0.01, 100.0 + np.arange(10) * 0.01]  # a 100 s pause after line 11
    rows = [[tk, 0.5 * tk - (50.0 if tk >= 100 else 0.0), 0.5, 0.0] for tk in t]  # slope 0.5 on both sides
    path = write_log(tmp_path / "gap.csv", rows)
    with pytest.warns(UserWarning, match="gaps_split"):
        data = load_trajectories(log_config(path), PENDULUM.domain, PENDULUM.controls)
    assert len(data) == 18  # 9 + 9 transitions, none across the gap
    np.testing.assert_allclose(data.derivatives[:, 0], 0.5, rtol=1e-6)
    assert data.meta["load_report"]["gaps_split"]["first"] == "line 12"
    unsplit = load_trajectories(log_config(path, max_gap_factor=0.0))  # the bogus label the split avoids
    assert len(unsplit) == 19 and np.abs(unsplit.derivatives[:, 0] - 0.5).max() > 0.4


@pytest.mark.parametrize("column, value, what", [(3, 100.0, "controls"), (2, 1000.0, "states")])
def test_far_out_of_bounds_rows_are_refused_dropped_or_kept(tmp_path, column, value, what):
    rows = [[0.01 * k, 0.01 * k, 1.0, 0.1] for k in range(12)]
    rows[4][column] = value  # line 6 of the file
    rows[6][1] = 50.0  # theta is periodic: never out of the domain
    path = write_log(tmp_path / f"{what}.csv", rows)
    with pytest.raises(DataError, match=rf"{what}.csv: 1 rows with {what} far outside .* first at line 6"):
        load_trajectories(log_config(path), PENDULUM.domain, PENDULUM.controls)
    with pytest.warns(UserWarning, match=f"{what}_out_of_bounds"):
        dropped = load_trajectories(log_config(path, out_of_bounds="drop"), PENDULUM.domain, PENDULUM.controls)
    assert len(dropped) == 11 - 2  # the row and the two transitions touching it are gone
    assert np.abs(dropped.controls).max() < 1 and np.abs(dropped.states[:, 1]).max() < 10
    with pytest.warns(UserWarning, match="'action': 'kept'"):
        kept = load_trajectories(log_config(path, out_of_bounds="keep"), PENDULUM.domain, PENDULUM.controls)
    assert len(kept) == 11


def test_errors_name_file_line_numbers(tmp_path):
    text = 't,theta,thetadot,u\n0,0,1,0\n\n0.01,0.01,1,0\n"0.02",0.02,1,0\n\n\n0.03,0.03,x,0\n'
    (tmp_path / "lines.csv").write_text(text)
    with pytest.raises(DataError, match=r"lines.csv: line 8 has a non-numeric value in column 'thetadot': 'x'"):
        load_trajectories(log_config(tmp_path / "lines.csv"))
    (tmp_path / "order.csv").write_text("t,theta,thetadot,u\n0,0,1,0\n\n0.01,0,1,0\n0.005,0,1,0\n")
    with pytest.raises(DataError, match=r"dt = -0.005 <= 0\) at line 5"):
        load_trajectories(log_config(tmp_path / "order.csv"))
    (tmp_path / "latin1.csv").write_bytes("t,theta,thetadot,u\n0,0,1,0\n# caf\xe9\n".encode("latin-1"))
    with pytest.raises(DataError, match="latin1.csv: line 3 is not UTF-8"):
        load_trajectories(log_config(tmp_path / "latin1.csv"))


def test_a_csv_where_an_npz_is_expected_says_so(tmp_path):
    log = write_log(tmp_path / "log.csv", [[0.01 * k, 0.0, 1.0, 0.0] for k in range(5)])
    with pytest.raises(DataError, match=r"log.csv: not a robustreach transition dataset \(.npz\): it is a text "
                                        r"file, e.g. a CSV log") as err:
        TransitionDataset.load(log)
    assert "pickle" not in str(err.value)
    renamed = tmp_path / "log.npz"
    renamed.write_bytes(log.read_bytes())
    for load in (TransitionDataset.load, lambda p: load_trajectories(log_config(p))):
        with pytest.raises(DataError, match="log.npz: not a") as err:
            load(renamed)
        assert "pickle" not in str(err.value)
