"""Ship the MuJoCo cart-pole checkpoints from a full run of the gymnasium study.

    robustreach reproduce gym --env InvertedPendulum-v5 --out results/gym
    python scripts/make_gym_checkpoints.py results/gym

Copies from the run folder into checkpoints/inverted_pendulum_v5/: robust_grid.npz (ours, the discrete-time
sample-and-hold set: the one the study recommends), mean_grid.npz (mean dynamics, discrete time) and
robust_neural.ckpt (ours, neural solver, its level certified for the hold), plus the run's metrics.json as
study_metrics.json. Each file is loaded through robustreach.checkpoints.load_value first (a damaged or
foreign file is refused) and must be under --max-mb (git). A run made with --quick is refused.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from robustreach.checkpoints import load_value
from robustreach.files import atomic_write, write_json

OUT = Path(__file__).resolve().parents[1] / "checkpoints" / "inverted_pendulum_v5"
FILES = ("robust_grid.npz", "mean_grid.npz", "robust_neural.ckpt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the folder of a full `robustreach reproduce gym` run")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--max-mb", type=float, default=50.0)
    parser.add_argument("--skip-neural", action="store_true",
                        help="ship the grids only (the run had --study.neural false, or its neural value is uncertified)")
    args = parser.parse_args()
    metrics = json.loads((args.run / "metrics.json").read_text())
    shape = metrics["config"]["grid_shape"]
    if metrics["config"]["episodes"] < 200:
        raise SystemExit(f"{args.run} is a reduced run ({metrics['config']['episodes']} episodes a policy, grid "
                         f"{shape}); ship checkpoints from a full run")
    neural = metrics.get("neural") or {}
    if not args.skip_neural and not neural.get("certified", False):  # the project ships certified sets only
        what = neural.get("certificate", "no neural row")
        raise SystemExit(f"{args.run}: its neural value is not certified for the hold ({what}); ship the grids "
                         "alone with --skip-neural")
    names = [f for f in FILES if not (args.skip_neural and f.endswith(".ckpt"))]
    for name in names:
        path = args.run / name
        size = path.stat().st_size / 2 ** 20
        if size > args.max_mb:
            raise SystemExit(f"{path} is {size:.1f} MB, over --max-mb {args.max_mb}: choose a coarser grid")
        value = load_value(path)  # refuses damaged or foreign files
        print(f"{name}: {type(value).__name__}, {size:.1f} MB, level {value.level:.4g}")
    args.out.mkdir(parents=True, exist_ok=True)
    for name in names:
        with atomic_write(args.out / name) as fh:  # a reader never sees half a file
            fh.write((args.run / name).read_bytes())
    write_json(args.out / "study_metrics.json", metrics)
    print(f"wrote {', '.join(names)} and study_metrics.json to {args.out}")


if __name__ == "__main__":
    main()
