"""The pendulum study's ablation over M alone (no main-run figures, no neural solver).

Each (M, seed) row is exactly :func:`robustreach.experiments.pendulum.ablation_row`, the row
`robustreach reproduce pendulum` computes (same config, seeds, grid, held-out and calibration draws), so the
grid-based ablation costs the grid solves and nothing else. The JSON is rewritten after every row and a
rerun skips the rows already there (an interrupted run resumes). With ``--keep`` every trained ensemble and
its training data are saved too, so other bounds can later be scored on the same ensembles.

    nice -n 5 .venv/bin/python scripts/pendulum_ablation.py [--sizes 100 200 300 500 1000 2000] [--seeds 3]
        [--grid 201] [--out results/pendulum_ablation/ablation.json] [--keep results/pendulum_ablation/ensembles]
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

from robustreach.ensemble import CHECKPOINT_KIND
from robustreach.experiments.pendulum import (METHODS, PendulumStudyConfig, ablation_row, grid_value,
                                              train_ensemble)
from robustreach.files import torch_save, write_json
from robustreach.grid import Grid
from robustreach.runtime import quiet_lightning
from robustreach.uncertainty import BoundsConfig, build_uncertain_model


def save_ensemble(module, data, folder: Path, samples: int, seed: int) -> None:
    """The ensemble in the format :func:`robustreach.ensemble.load_ensemble` reads, and its training data."""
    folder.mkdir(parents=True, exist_ok=True)
    torch_save({"robustreach": {"kind": CHECKPOINT_KIND}, "hyper_parameters": dict(module.hparams),
                "state_dict": module.state_dict()}, folder / f"M{samples}_seed{seed}.ckpt")
    data.save(folder / f"M{samples}_seed{seed}_data.npz")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="M values (default: the study's)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per M (default: the study's)")
    ap.add_argument("--grid", type=int, default=None, help="grid points per axis (default: the study's)")
    ap.add_argument("--out", default="results/pendulum_ablation/ablation.json")
    ap.add_argument("--keep", default=None, help="folder to save each trained ensemble and its data in")
    args = ap.parse_args()
    quiet_lightning()
    cfg = PendulumStudyConfig(neural=False)
    sizes = args.sizes or cfg.ablation_sizes
    seeds = args.seeds if args.seeds is not None else cfg.ablation_seeds
    if args.grid:
        cfg.grid_shape = [args.grid, args.grid]
    out = Path(args.out)
    done = json.loads(out.read_text()) if out.is_file() else {"rows": [], "wall_time_s": 0.0}
    have = {(r["M"], r["seed"]) for r in done["rows"]}
    started = time.perf_counter()
    system = cfg.system.build()
    grid = Grid.from_domain(system.domain, cfg.grid_shape)
    truth = grid_value(build_uncertain_model(system, BoundsConfig(kind="truth")), system, grid, cfg)
    truth_safe = truth.value_grid > 0
    print(f"ground truth: {truth_safe.mean():.1%} of the {cfg.grid_shape} grid is safe", flush=True)
    for samples in sizes:
        for seed in range(seeds):
            if (samples, seed) in have:
                continue
            t0 = time.perf_counter()
            trained = train_ensemble(system, cfg, samples, seed)
            if args.keep:
                save_ensemble(*trained, Path(args.keep), samples, seed)
            row = ablation_row(system, grid, truth_safe, cfg, samples, seed, trained=trained)
            row["wall_time_s"] = time.perf_counter() - t0
            done["rows"].append(row)
            done.update(config={k: v for k, v in json.loads(json.dumps(asdict(cfg), default=str)).items()
                                if k not in ("value", "ablation_sizes", "ablation_seeds")},
                        load_average=list(os.getloadavg()),
                        wall_time_s=done["wall_time_s"] + time.perf_counter() - started)
            started = time.perf_counter()
            write_json(out, done)
            print(f"M={samples} seed={seed} ({row['wall_time_s']:.0f} s, load {os.getloadavg()[0]:.1f}): " + ", ".join(
                f"{k} {row[k]['recovered']:.3f}/{row[k]['false_safe']:.4f}" for k in METHODS), flush=True)
    print(f"wrote {out}; total wall time {done['wall_time_s'] / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
