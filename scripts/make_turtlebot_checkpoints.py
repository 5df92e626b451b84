"""Write the shipped TurtleBot value checkpoints, so a safety filter works without training:

    checkpoints/turtlebot/robust_neural.ckpt   ours: the learned 4-D model's robust value (neural solver)
    checkpoints/turtlebot/dubins_grid.npz      the Dubins3D value (3-D grid; lift it with LiftedValue
                                               to filter the 4-D vehicle)

Either copy them from a finished study run (``--from-run results/turtlebot``, the checkpoints that run's
figures and metrics came from) or compute them here (record data, fit the ensemble, fit the neural
value and certify its level, solve the Dubins grid; ``--quick`` for the reduced config). Both files are then loaded back
with ``SafetyFilter.from_checkpoint`` as a check, and their sizes printed.

    python scripts/make_turtlebot_checkpoints.py --from-run results/turtlebot
    python scripts/make_turtlebot_checkpoints.py [--quick] [--out checkpoints/turtlebot]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

NAMES = {"robust_neural.ckpt": "payload_turtlebot", "dubins_grid.npz": "dubins3d"}


def compute(out: Path, quick: bool) -> None:
    from robustreach.experiments.turtlebot import (TurtleBotStudyConfig, certify_neural, collect_trajectories,
                                                   fit_neural, solve_dubins, train_ensemble)
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    cfg = TurtleBotStudyConfig()
    cfg = cfg.quick() if quick else cfg
    vehicle = cfg.system.build()
    start = time.perf_counter()
    ensemble, _ = train_ensemble(collect_trajectories(vehicle, cfg.data), cfg)
    print(f"ensemble fitted ({time.perf_counter() - start:.0f} s)", flush=True)
    ours = build_uncertain_model(vehicle, BoundsConfig(kind="ours", ensemble=None, alpha=cfg.alpha, gamma=cfg.gamma),
                                 ensemble)
    neural = fit_neural(ours, vehicle, cfg)
    print(f"neural value fitted ({time.perf_counter() - start:.0f} s)", flush=True)
    if cfg.certify:
        print(f"certified: {certify_neural(neural, cfg)}", flush=True)
    neural.save(out / "robust_neural.ckpt")
    solve_dubins(cfg).value.save(out / "dubins_grid.npz")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from-run", help="a study output directory holding both checkpoints")
    p.add_argument("--quick", action="store_true", help="compute with the reduced study config")
    p.add_argument("--out", default="checkpoints/turtlebot")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.from_run:
        for name in NAMES:
            shutil.copyfile(Path(args.from_run) / name, out / name)
    else:
        compute(out, args.quick)
    from robustreach.filter import SafetyFilter

    for name, system in NAMES.items():
        filt = SafetyFilter.from_checkpoint(out / name, system=system)
        print(f"{out / name}: {(out / name).stat().st_size / 2**20:.2f} MiB, loads as {filt!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
