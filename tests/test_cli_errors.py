"""Every user error through the real commands: one line ``robustreach <command>: error: ...``, exit code 2,
no traceback, and no output written (issue 15 item 5, issue 11's "Bad input").

Each case runs ``robustreach.cli.main`` in-process on tiny problems; the words checked are the ones a user
needs to fix the input (the file, the key, the line).
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from robustreach.cli import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "pendulum"
SOLVE = ["solve-grid", "--config", str(CONFIGS / "ours.yaml"), "--model.kind=truth", "--grid.shape=[11,11]",
         "--grid.progress=false", "--solver.compile=false"]
TRAJ = ["collect", "--config", str(CONFIGS / "data.yaml"), "--trajectories.trajectory=run", "--trajectories.time=t",
        "--trajectories.states=[theta, thetadot]", "--trajectories.controls=[tau]"]
HEADER = "run,t,theta,thetadot,tau\n"
DECLARED = """system:
  states:
    - {name: x, lo: LO, hi: 1.0}
    - {name: v, lo: -1.0, hi: 1.0, derivative_of: x}
  controls: {names: [a], lo: [-1.0], hi: [1.0]}
  keep_in:
    - {state: STATE, abs_le: 0.5}
model:
  kind: KIND
  ensemble: ENSEMBLE
grid:
  shape: [11, 11]
  horizon: 0.5
  progress: false
solver:
  compile: false
"""


def _files(tmp: Path) -> None:
    """The inputs the cases name, all small."""
    (tmp / "good.csv").write_text(HEADER + "".join(f"0,{k * 0.01:.2f},0.1,0.0,0.1\n" for k in range(5)))
    (tmp / "bad_row.csv").write_text(HEADER + "0,0.00,0.1,0.0,0.1\n0,0.01,abc,0.0,0.1\n0,0.02,0.1,0.0,0.1\n")
    (tmp / "latin1.yaml").write_bytes("grid:\n  accuracy: tr\xe8s_haute\n".encode("latin-1"))
    (tmp / "unknown_key.yaml").write_text("grid:\n  shape: [11, 11]\n  resolution: 3\n")
    (tmp / "afile").write_text("not a folder")
    for name, lo, state, kind in [("lo_hi", "2.0", "x", "ours"), ("unknown_state", "-1.0", "y", "ours"),
                                  ("declared_truth", "-1.0", "x", "truth")]:
        (tmp / f"{name}.yaml").write_text(DECLARED.replace("LO", lo).replace("STATE", state).replace("KIND", kind)
                                          .replace("ENSEMBLE", str(tmp / "none.ckpt")))


def _cuda_missing() -> str:
    """A CUDA device this machine does not have (none at all, or one past the last)."""
    return f"cuda:{torch.cuda.device_count() if torch.cuda.is_available() else 0}"


CASES = {
    # config files and overrides
    "missing config": (["solve-grid", "--config", "{tmp}/none.yaml"], ["none.yaml", "does not exist"]),
    "non-UTF-8 config": ([*SOLVE, "--config", "{tmp}/latin1.yaml"], ["latin1.yaml", "not UTF-8", "0xe8"]),
    "unknown config key": ([*SOLVE, "--config", "{tmp}/unknown_key.yaml"], ["resolution"]),
    "misspelt override": ([*SOLVE, "--grid.shap=[3,3]"], ["--grid.shap"]),
    "mistyped override": ([*SOLVE, "--grid.shape=[a,b]"], ["grid.shape"]),
    # systems
    "unknown system": ([*SOLVE, "--system.name=warp_core"], ["unknown system 'warp_core'", "inverted_pendulum"]),
    "misspelt system.params": ([*SOLVE, "--system.params={max_torqe: 1.0}"], ["max_torqe", "max_torque"]),
    "mistyped system.params": ([*SOLVE, "--system.params={max_torque: strong}"], ["max_torque", "number"]),
    "import path that does not import": ([*SOLVE, "--system.name=no_such_pkg.robots:Robot"], ["no_such_pkg"]),
    "import path that is not a system": ([*SOLVE, "--system.name=pathlib:Path"], ["ControlAffineSystem"]),
    "declared lo >= hi": ([*SOLVE[:3], "--config", "{tmp}/lo_hi.yaml"], ["'x'", "lo"]),
    "declared failure names an unknown state": ([*SOLVE[:3], "--config", "{tmp}/unknown_state.yaml"], ["'y'"]),
    "truth bounds on a declared system": ([*SOLVE[:3], "--config", "{tmp}/declared_truth.yaml"], ["truth"]),
    # the solve's own inputs
    "grid of the wrong dimension": ([*SOLVE, "--grid.shape=[21]"], ["grid shape", "2"]),
    "grid with too few nodes": ([*SOLVE, "--grid.shape=[21,0]"], ["0 nodes"]),
    "unknown accuracy preset": ([*SOLVE, "--grid.accuracy=ultra"], ["grid.accuracy", "very_high"]),
    "unknown bounds kind": ([*SOLVE, "--model.kind=warp"], ["warp", "ours"]),
    "missing ensemble": ([*SOLVE, "--model.kind=ours", "--model.ensemble={tmp}/none.ckpt"], ["none.ckpt"]),
    "a CSV as the ensemble": ([*SOLVE, "--model.kind=ours", "--model.ensemble={tmp}/good.csv"], ["good.csv", "CSV"]),
    "grid.device without the GPU": ([*SOLVE, f"--grid.device={_cuda_missing()}"], [f"grid.device={_cuda_missing()}"]),
    # outputs, checked before the work
    "out inside a file": ([*SOLVE, "--out={tmp}/afile/value.npz"], ["--out", "is a file, not a folder"]),
    "out in an unwritable place": ([*SOLVE, "--out=/proc/robustreach-test/value.npz"], ["--out", "cannot write"]),
    "out is a folder": ([*SOLVE, "--out={tmp}"], ["--out", "is a folder"]),
    # data
    "missing trajectory file": ([*TRAJ, "--trajectories.path={tmp}/none.csv"], ["none.csv"]),
    "bad CSV row": ([*TRAJ, "--trajectories.path={tmp}/bad_row.csv"], ["bad_row.csv", "line 3", "theta", "abc"]),
    "missing CSV column": ([*TRAJ, "--trajectories.path={tmp}/good.csv", "--trajectories.states=[theta, speed]"],
                           ["speed"]),
    "a CSV where a dataset is expected": (["coverage", "--model.kind=truth", "--data={tmp}/good.csv"],
                                          ["good.csv", "CSV", "collect"]),
    "missing dataset": (["coverage", "--model.kind=truth", "--data={tmp}/none.npz"], ["none.npz"]),
    "unknown gym env": (["collect", "--gym.env=NoSuchEnv-v0"], ["NoSuchEnv"]),
    "gym env without a Box action space": (["collect", "--gym.env=CartPole-v1"], ["Box"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_user_error_is_one_line_with_exit_code_2(case, tmp_path, monkeypatch, capsys):
    _files(tmp_path)
    monkeypatch.chdir(tmp_path)  # relative default outputs would land here
    monkeypatch.delenv("ROBUSTREACH_DEBUG", raising=False)
    argv, words = CASES[case]
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if not any(a.startswith("--out") for a in argv) and "coverage" not in argv:
        argv.append(f"--out={tmp_path}/out/result.npz")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    command = argv[0] if argv[0] != "reproduce" else " ".join(argv[:2])
    assert stop.value.code == 2
    assert len(lines) == 1 and lines[0].startswith(f"robustreach {command}: error: ") and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written


def test_fit_ensemble_refuses_a_csv_and_the_shipped_checkpoint_before_training(tmp_path, monkeypatch, capsys):
    """fit-ensemble (Lightning) cases, kept to one test: the import is the slow part."""
    _files(tmp_path)
    monkeypatch.chdir(tmp_path)
    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "pendulum" / "ensemble.ckpt"
    before = shipped.stat().st_mtime_ns if shipped.exists() else None
    base = ["fit-ensemble", "--config", str(CONFIGS / "ensemble.yaml"), "--logger.kind=none"]
    for argv, words in [([f"--data={tmp_path}/good.csv", f"--out={tmp_path}/e.ckpt"], ["good.csv", "CSV"]),
                        ([f"--data={tmp_path}/none.npz", f"--out={tmp_path}/e.ckpt"], ["none.npz"]),
                        ([f"--data={tmp_path}/none.npz", f"--out={shipped}"], ["--out", "shipped", "--overwrite"])]:
        with pytest.raises(SystemExit) as stop:
            main([*base, *argv])
        lines = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2 and len(lines) == 1 and lines[0].startswith("robustreach fit-ensemble: error: ")
        assert all(w in lines[0] for w in words), lines[0]
    assert not (tmp_path / "e.ckpt").exists()
    assert (shipped.stat().st_mtime_ns if shipped.exists() else None) == before
