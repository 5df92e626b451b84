"""Issue 17: the calibrated bounds' coverage over repeated calibration draws, on a gymnasium study's ensemble.

The split-conformal guarantee is marginal: averaged over calibration draws, a fresh sample from the calibration
distribution is covered with probability >= 1 - eps. One draw's held-out coverage can lie below 1 - eps, and
when samples come in runs of ``run_steps`` steps (the study's collection) they are correlated, so the
Clopper-Pearson interval of one draw is too narrow. This script draws ``--draws`` independent (calibration,
held-out) pairs with the study's collection settings (seeds ``--seed0 + 2 k``, ``+ 2 k + 1``; the study itself
uses seed + 1 and + 2, so these are other draws), calibrates with each floor rule, and prints per component:
the mean held-out coverage over draws with its standard error, the lowest draw, and the share of draws at or
above 1 - eps. ``--run-steps 2`` (the study's hold of 2 steps: one central-difference label a reset) makes the
samples independent.

    python scripts/gym_calibration_draws.py --run DIR --draws 40 --threads 1
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from robustreach.ensemble import load_ensemble
from robustreach.experiments.gym_config import GymStudyConfig
from robustreach.files import write_json
from robustreach.gym.collect import collect_transitions
from robustreach.gym.config import GymCollectConfig
from robustreach.systems import make_system
from robustreach.uncertainty.calibrated import calibrated_bounds
from robustreach.uncertainty.coverage import coverage_report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a `reproduce gym` output folder (its ensemble.ckpt and config)")
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--rules", default="fixed,width")
    ap.add_argument("--calibration-samples", type=int, default=None, help="default: the study's")
    ap.add_argument("--heldout-samples", type=int, default=2000)
    ap.add_argument("--run-steps", type=int, default=None, help="steps per reset (default: the study's)")
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    run = Path(args.run)
    saved = json.loads((run / "study_config.json").read_text())  # the run's settings (study.reuse's record)
    cfg = GymStudyConfig(env=saved["env"], system=saved.get("system"), calibration_level=saved["calibration_level"],
                         calibration_samples=saved["calibration_samples"])
    system = make_system(declaration=cfg.declaration())
    collection = replace(GymCollectConfig(**saved["collection"]), env=cfg.env)
    if args.run_steps is not None:
        collection = replace(collection, run_steps=args.run_steps)
    n_cal = args.calibration_samples or cfg.calibration_samples
    ensemble = load_ensemble(run / "ensemble.ckpt")
    rules = args.rules.split(",")
    names = list(system.domain.names)
    cover: dict[str, list[list[float]]] = {r: [] for r in rules}
    rows: list[str] = []
    started = time.perf_counter()
    for k in range(args.draws):
        cal = collect_transitions(system, replace(collection, samples=n_cal, seed=args.seed0 + 2 * k))
        held = collect_transitions(system, replace(collection, samples=args.heldout_samples, seed=args.seed0 + 2 * k + 1))
        for rule in rules:
            model = calibrated_bounds(ensemble, system, cal, cfg.calibration_level, floor_rule=rule, floor_seed=k)
            rep = coverage_report(model, held).to_dict()
            rows = [names[j] for j in model.info["calibration"]["rows"]]  # the learned (calibrated) components
            cover[rule].append([rep["per_component"][name]["coverage"] for name in rows] + [rep["joint"]["coverage"]])
    level = cfg.calibration_level
    summary: dict = {"env": cfg.env, "draws": args.draws, "calibration_samples": n_cal,
                     "heldout_samples": args.heldout_samples, "run_steps": collection.run_steps, "level": level,
                     "wall_s": time.perf_counter() - started, "rules": {}}
    print(f"{cfg.env}: {args.draws} draws of {n_cal} calibration + {args.heldout_samples} held-out samples, "
          f"runs of {collection.run_steps} steps, level {level:g}")
    for rule in rules:
        c = np.asarray(cover[rule])
        entry = {}
        for i, name in enumerate([*rows, "joint"]):
            col = c[:, i]
            entry[name] = {"mean": float(col.mean()), "stderr": float(col.std(ddof=1) / np.sqrt(len(col))),
                           "std": float(col.std(ddof=1)), "min": float(col.min()),
                           "share_at_least_level": float((col >= level).mean())}
            print(f"  {rule:>5} {name:>9}: mean {col.mean():.2%} +- {entry[name]['stderr']:.2%} (stderr), "
                  f"draw std {entry[name]['std']:.2%}, lowest {col.min():.2%}, "
                  f"draws >= {level:g}: {(col >= level).mean():.0%}")
        summary["rules"][rule] = entry
    print(f"wall {summary['wall_s']:.0f} s")
    if args.json:
        write_json(args.json, summary)


if __name__ == "__main__":
    main()
