"""docs/tutorial.md, executed: a user's CSV log -> dataset -> ensemble -> grid value -> filter, via the CLI."""
from pathlib import Path

import numpy as np
import torch

from robustreach import SafetyFilter
from robustreach.cli import main
from robustreach.systems import InvertedPendulum

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "pendulum"


def write_log(path: Path, runs: int = 30, steps: int = 40) -> None:
    """A robot log as hardware would give it: sampled states, held random torques, a run id column."""
    s = InvertedPendulum()
    g = torch.Generator().manual_seed(0)
    rows = []
    for run in range(runs):
        x = s.domain.sample(1, g) * torch.tensor([0.8, 0.5])
        for k in range(steps):
            u = s.controls.sample(1, g)
            rows.append(f"{run},{k * 0.01:.2f},{float(x[0, 0]):.6f},{float(x[0, 1]):.6f},{float(u[0, 0]):.6f}")
            for _ in range(10):  # the plant runs faster than the logger
                x = s.step(x, u, 0.001)
    path.write_text("run,t,theta,thetadot,tau\n" + "\n".join(rows) + "\n")


def test_csv_log_to_filter_checkpoint_through_the_cli(tmp_path):
    log = tmp_path / "my_log.csv"
    write_log(log)
    data, ens, value = tmp_path / "data.npz", tmp_path / "ensemble.ckpt", tmp_path / "robust_grid.npz"
    main(["collect", "--config", str(CONFIGS / "data.yaml"), f"--trajectories.path={log}",
          "--trajectories.trajectory=run", "--trajectories.time=t", "--trajectories.states=[theta, thetadot]",
          "--trajectories.controls=[tau]", f"--out={data}"])
    main(["fit-ensemble", "--config", str(CONFIGS / "ensemble.yaml"), f"--data={data}", f"--out={ens}",
          "--model.hidden=[32, 32]", "--model.max_epochs=15", "--logger.kind=csv", f"--logger.save_dir={tmp_path}",
          "--trainer.progress_bar=false", f"--trainer.default_root_dir={tmp_path}"])
    main(["solve-grid", "--config", str(CONFIGS / "ours.yaml"), f"--model.ensemble={ens}", "--grid.shape=[41, 41]",
          "--grid.accuracy=medium", "--grid.progress=false", "--solver.compile=false", f"--out={value}"])
    f = SafetyFilter.from_checkpoint(value, system="inverted_pendulum")
    x = np.array([0.1, 0.0])
    u, intervened = f.filter(x, np.array([0.0]))
    assert u.shape == (1,) and isinstance(u, np.ndarray) and np.isfinite(u).all()
    batch = torch.tensor([[0.1, 0.0], [2.5, 8.0]])
    ub, ib = f.filter(batch, torch.zeros(2, 1))
    assert isinstance(ub, torch.Tensor) and ub.shape == (2, 1)
    assert bool(ib[1]) and not bool(ib[0])  # near upright: nominal kept; falling fast: the filter steps in
