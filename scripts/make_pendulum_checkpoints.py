"""Regenerate the shipped pendulum checkpoints (the paper's setting: M = 300, alpha = gamma = 3, 0.7 s).

    python scripts/make_pendulum_checkpoints.py            # all of them
    python scripts/make_pendulum_checkpoints.py --skip-neural

Writes into checkpoints/pendulum/: ensemble.ckpt (weights only), robust_grid.npz (ours, 201 x 201,
WENO5 + TVD-RK3), mean_grid.npz (baseline 1, for the closed-loop comparison), truth_grid.npz (ground
truth) and robust_neural.ckpt (ours, neural solver, validated against robust_grid.npz).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from robustreach.config import quiet_lightning, set_threads
from robustreach.experiments.pendulum import PendulumStudyConfig, method_model, train_ensemble
from robustreach.grid import Grid, GridValue, SolverSettings, solve_brt
from robustreach.uncertainty import BoundsConfig, build_uncertain_model

OUT = Path(__file__).resolve().parents[1] / "checkpoints" / "pendulum"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--skip-neural", action="store_true")
    parser.add_argument("--neural-steps", type=int, default=4000)
    args = parser.parse_args()
    set_threads()
    quiet_lightning()
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = PendulumStudyConfig()
    system = cfg.system.build()
    grid = Grid.from_domain(system.domain, cfg.grid_shape)
    settings = SolverSettings.preset(cfg.accuracy)

    started = time.perf_counter()
    ensemble, data = train_ensemble(system, cfg, cfg.train_samples, cfg.seed)
    ensemble.trainer.save_checkpoint(args.out / "ensemble.ckpt", weights_only=True)
    print(f"ensemble: {len(data)} transitions, {time.perf_counter() - started:.0f} s")

    values = {}
    for kind, name in (("truth", "truth_grid"), ("ours", "robust_grid"), ("mean", "mean_grid")):
        model = build_uncertain_model(system, BoundsConfig(kind="truth")) if kind == "truth" else \
            method_model(system, kind, ensemble, cfg, cfg.seed)
        solution = solve_brt(model, system.failure, grid, settings, cfg.horizon, device="cpu", progress=False)
        config = {"bounds": kind, "alpha": cfg.alpha, "gamma": cfg.gamma, "train_samples": cfg.train_samples,
                  "horizon": cfg.horizon, "grid": cfg.grid_shape, "solver": settings.to_dict(), "seed": cfg.seed}
        values[kind] = GridValue.from_solution(solution, grid, system.describe(), system.controls, system.domain, config)
        path = values[kind].save(args.out / f"{name}.npz")
        print(f"{kind}: safe share {(solution.value > 0).float().mean():.1%}, wrote {path} "
              f"({path.stat().st_size / 1e6:.1f} MB)")

    if not args.skip_neural:
        from dataclasses import replace

        from robustreach.neural.fit import fit_value
        model = method_model(system, "ours", ensemble, cfg, cfg.seed)
        neural = fit_value(model, system, cfg.horizon, replace(cfg.value, steps=args.neural_steps),
                           reference=values["ours"], system=system.describe())
        path = neural.save(args.out / "robust_neural.ckpt")
        print(f"neural: wrote {path} ({path.stat().st_size / 1e6:.1f} MB); "
              f"validation: {json.dumps(neural.info.get('history', [])[-1:])}")
    print(f"done in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
