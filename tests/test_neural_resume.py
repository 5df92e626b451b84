"""Resuming a value fit: the module's state survives, validation is not repeated, crafted files never run."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from robustreach.grid import Grid, SolverSettings, solve_brt
from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.systems import InvertedPendulum
from robustreach.trusted_load import CheckpointReadError, check_resumable

SMALL = dict(batch_points=128, pool_size=1024, table_resolution=11, hidden=(16, 16), validation_interval=5,
             sampling="boundary", residual_candidates=256, residual_refresh_every=2)


@pytest.fixture(scope="module")
def problem():
    system = InvertedPendulum()
    model = synthetic_robust_model(system)
    grid = Grid.from_domain(system.domain, 21)
    sol = solve_brt(model, system.failure, grid, SolverSettings(upwind="first_order", integrator="tvd_rk1"), 0.7,
                    device="cpu", progress=False)
    return system, model, (sol, grid)


def test_a_resumed_fit_keeps_history_time_and_adaptive_points(problem, tmp_path):
    system, model, ref = problem
    # Saved after each validation (so the checkpoint holds that validation's row).
    ckpt = ModelCheckpoint(dirpath=tmp_path, save_last=True, save_on_train_epoch_end=False)
    first = fit_value(model, system, 0.7, ValueTrainingConfig(steps=10, **SMALL), reference=ref,
                      trainer_kwargs={"callbacks": [ckpt], "enable_checkpointing": True,
                                      "default_root_dir": str(tmp_path)})
    assert [h["step"] for h in first.info["history"]] == [5, 10]  # the last step is validated once
    saved = check_resumable(tmp_path / "last.ckpt")  # weights-only readable: plain state only
    assert [h["step"] for h in saved["robustreach_value_module"]["history"]] == [5, 10]
    assert saved["CollocationData"]["adaptive"]["x"].shape[0] > 0  # the data module's state is saved too
    resumed = fit_value(model, system, 0.7, ValueTrainingConfig(steps=17, **SMALL), reference=ref,
                        ckpt_path=str(tmp_path / "last.ckpt"), trainer_kwargs={"default_root_dir": str(tmp_path)})
    history = resumed.info["history"]
    assert [h["step"] for h in history] == [5, 10, 15, 17]  # kept, continued, last step validated
    assert history[:2] == first.info["history"]
    # The clock goes on from the first run's time (Lightning's Timer state is in the checkpoint).
    assert history[2]["train_time_s"] >= first.info["history"][-1]["train_time_s"]
    assert resumed.info["train_time_s"] >= history[-1]["train_time_s"]


def test_validation_runs_once_a_step_when_the_interval_divides_the_steps(problem, tmp_path):
    system, model, ref = problem
    value = fit_value(model, system, 0.7, ValueTrainingConfig(steps=10, **SMALL), reference=ref,
                      trainer_kwargs={"default_root_dir": str(tmp_path)})
    assert [h["step"] for h in value.info["history"]] == [5, 10]


@pytest.fixture
def crafted(tmp_path, monkeypatch, code_payload):
    """A resumable-looking value-fit checkpoint carrying a payload, with the unsafe override set."""
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    marker, path = tmp_path / "marker", tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"net.layers.linears.0.weight": torch.zeros(2, 2)}, "optimizer_states": [],
                "loops": {}, "epoch": 0, "global_step": 0, "callbacks": {"x": code_payload(marker)}}, path)
    torch.load(path)  # the payload is live: an unrestricted load runs it
    assert marker.read_text() == "ran"
    marker.unlink()
    return path, marker


def test_fit_value_resume_never_runs_a_crafted_checkpoint(crafted, problem, tmp_path):
    path, marker = crafted
    system, model, _ = problem
    with pytest.raises(CheckpointReadError, match="evil.ckpt: refused"):
        check_resumable(path)
    with pytest.raises(Exception):  # Lightning itself reads it weights-only too
        fit_value(model, system, 0.7, ValueTrainingConfig(steps=12, **SMALL), ckpt_path=str(path),
                  trainer_kwargs={"default_root_dir": str(tmp_path)})
    assert not marker.exists()


def test_fit_value_cli_resume_refuses_a_crafted_checkpoint(crafted, tmp_path):
    path, marker = crafted
    env = {**os.environ, "ROBUSTREACH_THREADS": "1", "WANDB_MODE": "offline", "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1"}
    proc = subprocess.run([sys.executable, "-m", "robustreach", "fit-value", "--model.kind=truth", "--logger.kind=none",
                           f"--resume={path}", f"--out={tmp_path / 'v.ckpt'}", "--value.steps=2"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "refused" in proc.stderr and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not marker.exists() and not (tmp_path / "v.ckpt").exists()
