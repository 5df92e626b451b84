"""Wall time and peak memory of the TurtleBot study's two 4-D solves: the neural robust safe set (main
path) and the coarse grid cross-check, and their agreement (IoU of the safe sets on the grid nodes).

Each solve runs in its own process, so its peak resident memory (``resource.getrusage``: the whole
process, torch's C++ allocations included, which ``tracemalloc`` does not see) is its own. The ensemble
comes from a study run (``results/turtlebot/ensemble.ckpt``) or is trained first (not timed here).
The 1-minute load average before and after each stage is printed: the CPU may be shared.

    python scripts/bench_turtlebot.py --ensemble results/turtlebot/ensemble.ckpt
    python scripts/bench_turtlebot.py --quick --threads 2 --json bench.json

Targets (issue 13 item 5): the full neural stage in <= 4 minutes on 2 cores at IoU >= 0.99 with the grid,
peak <= 2 GiB (issue 7's were 20 minutes and 0.95). ``--keep DIR`` reuses a grid stage solved before.
``--fine-grid 71,71,56,23`` also solves a finer grid (reused from ``--keep`` like the grid) and scores both the
study's grid and the neural fit against it on the study grid's nodes: how much of the neural-grid gap is the
grid's own error.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ensemble", help="ensemble checkpoint of a study run (default: train one first)")
    p.add_argument("--quick", action="store_true", help="the --quick study config (small nets, coarse grid)")
    p.add_argument("--steps", type=int, help="neural training steps (default: the config's)")
    p.add_argument("--grid", help="4-D grid shape, e.g. 31,31,24,11 (default: the config's)")
    p.add_argument("--fine-grid", help="also score against a finer 4-D grid of this shape, e.g. 71,71,56,23")
    p.add_argument("--neural-horizon", type=float, help="time-to-go [s] of the neural solve (default: the config's)")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="neural ValueTrainingConfig overrides (JSON values), e.g. batch_points=4096")
    p.add_argument("--keep", help="keep the work folder here; a grid stage already in it (same grid and "
                                  "ensemble) is reused instead of solved again")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--stage", choices=["grid", "fine", "neural"], help=argparse.SUPPRESS)  # child processes
    p.add_argument("--work", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def study_config(args):
    from robustreach.experiments.turtlebot import TurtleBotStudyConfig

    cfg = TurtleBotStudyConfig()
    cfg = cfg.quick() if args.quick else cfg
    if args.steps:
        cfg = replace(cfg, value=replace(cfg.value, steps=args.steps))
    if args.grid:
        cfg = replace(cfg, grid_shape=shape_of(args.grid))
    if args.neural_horizon:
        cfg = replace(cfg, neural_horizon=args.neural_horizon)
    if args.set:
        overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
        cfg = replace(cfg, value=replace(cfg.value, **overrides))
    return cfg


FINE_ON_COARSE = "fine_on_grid_nodes.npy"  # the fine grid's V at the study grid's nodes


def shape_of(text: str) -> list[int]:
    return [int(v) for v in text.split(",")]


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def child(args) -> None:
    """One stage in this process; prints one JSON line."""
    import numpy as np

    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    from robustreach.ensemble import load_ensemble
    from robustreach.experiments.turtlebot import GridSolve, fit_neural, set_agreement, solve_on_grid
    from robustreach.grid import Grid
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    cfg = study_config(args)
    vehicle = cfg.system.build()
    ensemble = load_ensemble(args.ensemble)
    model = build_uncertain_model(vehicle, BoundsConfig(kind="ours", ensemble=None, alpha=cfg.alpha, gamma=cfg.gamma),
                                  ensemble)
    grid = Grid.from_domain(vehicle.domain, cfg.grid_shape)
    work = Path(args.work)
    base_rss, load0 = peak_rss_mib(), os.getloadavg()[0]
    start, cpu = time.perf_counter(), time.process_time()
    if args.stage == "grid":
        solve = solve_on_grid(model, vehicle.failure, grid, vehicle.describe(), cfg)
        wall = time.perf_counter() - start
        np.save(work / "grid_nodes.npy", solve.nodes)
        row = {"stage": "grid", "grid_shape": list(grid.shape), **solve.check}
    elif args.stage == "fine":
        fine = Grid.from_domain(vehicle.domain, shape_of(args.fine_grid))
        solve = solve_on_grid(model, vehicle.failure, fine, vehicle.describe(), cfg)
        wall = time.perf_counter() - start
        on_coarse = solve.value.value(grid.points()).numpy()
        np.save(work / FINE_ON_COARSE, on_coarse)
        coarse_safe = np.load(work / "grid_nodes.npy").reshape(-1) > 0
        row = {"stage": "fine", "grid_shape": list(fine.shape), **solve.check,
               **{f"{k}_grid_vs_fine": v for k, v in set_agreement(coarse_safe, on_coarse > 0).items()}}
    else:
        nodes = np.load(work / "grid_nodes.npy")
        reference = GridSolve(None, nodes, {})
        neural = fit_neural(model, vehicle, cfg, reference, grid)
        wall = time.perf_counter() - start
        neural.save(work / "neural.ckpt")  # for a look at where the two sets differ (not timed)
        safe = neural.value(grid.points()).numpy() > 0
        ref = nodes.reshape(-1) > 0
        index = np.indices(grid.shape).reshape(len(grid.shape), -1)  # off the non-periodic edge planes
        interior = np.all([(index[d] > 0) & (index[d] < n - 1) for d, n in enumerate(grid.shape)
                           if not grid.periodic[d]], axis=0)
        row = {"stage": "neural", "steps": neural.info.get("steps"), "batch_points": cfg.value.batch_points,
               "train_time_s": neural.info.get("train_time_s"),
               **{f"{k}_vs_grid": v for k, v in set_agreement(safe, ref).items()},
               **{f"{k}_vs_grid_interior": v for k, v in set_agreement(safe[interior], ref[interior]).items()},
               "history": neural.info.get("history"), "config": cfg.value.to_dict()}
        if args.fine_grid:
            fine_safe = np.load(work / FINE_ON_COARSE) > 0
            row.update({f"{k}_vs_fine": v for k, v in set_agreement(safe, fine_safe).items()})
    row.update({"wall_s": wall, "cpu_s": time.process_time() - cpu, "peak_rss_mib": peak_rss_mib(), "rss_before_mib": base_rss,
                "load_before": load0, "load_after": os.getloadavg()[0], "threads": args.threads})
    print("RESULT " + json.dumps(row), flush=True)


def main(argv=None) -> int:
    args = parse(argv)
    if args.stage:
        child(args)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or tmp
        Path(work).mkdir(parents=True, exist_ok=True)
        ensemble = args.ensemble
        if ensemble is None:
            from robustreach.experiments.turtlebot import collect_trajectories, train_ensemble

            cfg = study_config(args)
            print("training the ensemble (not timed) ...", flush=True)
            module, trainer = train_ensemble(collect_trajectories(cfg.system.build(), cfg.data), cfg)
            ensemble = str(Path(work) / "ensemble.ckpt")
            trainer.save_checkpoint(ensemble)
        rows = {}
        for stage in ("grid", "fine", "neural"):
            if stage == "fine" and not args.fine_grid:
                continue
            saved = Path(work) / f"{stage}_row.json"
            shape = shape_of(args.fine_grid) if stage == "fine" else list(study_config(args).grid_shape)
            if stage != "neural" and saved.exists():
                row = json.loads(saved.read_text())
                # the fine stage scores the study grid too, so it is reused only with that grid
                same_grid = stage == "grid" or rows["grid"].get("reused")
                if row.get("grid_shape") == shape and row.get("ensemble") == ensemble and same_grid:
                    rows[stage] = {**row, "reused": True}
                    print(f"{stage} stage reused from", saved, flush=True)
                    continue
            cmd = [sys.executable, __file__, "--stage", stage, "--work", work, "--ensemble", ensemble,
                   "--threads", str(args.threads)] + (["--quick"] if args.quick else []) + \
                  (["--steps", str(args.steps)] if args.steps else []) + (["--grid", args.grid] if args.grid else []) + \
                  (["--neural-horizon", str(args.neural_horizon)] if args.neural_horizon else []) + \
                  (["--fine-grid", args.fine_grid] if args.fine_grid else []) + (["--set", *args.set] if args.set else [])
            proc = subprocess.run(cmd, capture_output=True, text=True)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not lines:
                print(proc.stdout[-3000:], proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"stage {stage} failed (exit {proc.returncode})")
            row = json.loads(lines[-1][len("RESULT "):])
            rows[stage] = row
            if stage != "neural":
                from robustreach.files import write_json
                write_json(saved, {**row, "ensemble": ensemble})
            shown = {k: v for k, v in row.items() if k != "history"}
            print(json.dumps(shown), flush=True)
    grid_row, neural_row = rows["grid"], rows["neural"]
    verdict = {"neural_wall_min": neural_row["wall_s"] / 60, "neural_cpu_min": neural_row["cpu_s"] / 60,
               "neural_peak_gib": neural_row["peak_rss_mib"] / 1024,
               "under_4_min": neural_row["wall_s"] <= 240, "iou": neural_row["iou_vs_grid"],
               "iou_at_least_0.99": neural_row["iou_vs_grid"] >= 0.99,
               "peak_at_most_2_gib": neural_row["peak_rss_mib"] <= 2048, "grid_wall_s": grid_row["wall_s"]}
    if "fine" in rows:
        verdict.update({"fine_grid": rows["fine"]["grid_shape"], "grid_iou_vs_fine": rows["fine"]["iou_grid_vs_fine"],
                        "neural_iou_vs_fine": neural_row["iou_vs_fine"]})
    print(json.dumps(verdict))
    if args.json:
        Path(args.json).write_text(json.dumps({**rows, "verdict": verdict}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
