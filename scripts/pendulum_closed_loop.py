"""Issue 12 item 5: our own safety controller from inside our pendulum set, at every M and seed of the ablation.

For each (M, seed): train the ensemble as the pendulum study does, solve ours on the study's grid with
71 snapshots of V(., tau), and run the true pendulum (RK4, dt = 0.005 s) for the 0.7 s horizon from
``--starts`` states inside the set, once under the stationary controller (grad V(x, T) throughout) and
once under the finite-horizon controller u*(x, t) from grad V(x, T - t). Prints failures of each.

    .venv/bin/python scripts/pendulum_closed_loop.py [--sizes 100 200 300 500 1000 2000] [--seeds 3]
        [--grid 201] [--starts 500] [--out results/pendulum_closed_loop.json]
"""
from __future__ import annotations

import argparse
import time

import torch

from robustreach.evaluate.rollouts import rollout
from robustreach.experiments.common import solve_on_grid, starts_inside
from robustreach.experiments.pendulum import PendulumStudyConfig, method_model, train_ensemble
from robustreach.files import write_json
from robustreach.filter import SafetyFilter, TimeVaryingSafetyController
from robustreach.grid import Grid
from robustreach.runtime import quiet_lightning


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 300, 500, 1000, 2000])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--grid", type=int, default=201)
    ap.add_argument("--starts", type=int, default=500)
    ap.add_argument("--out", default="results/pendulum_closed_loop.json")
    args = ap.parse_args()
    quiet_lightning()
    cfg = PendulumStudyConfig()
    system = cfg.system.build()
    grid = Grid.from_domain(system.domain, [args.grid, args.grid])
    rows, started = [], time.perf_counter()
    print(f"{'M':>5} {'seed':>4} {'starts':>6} {'stationary':>10} {'time-varying':>12}")
    for samples in args.sizes:
        for seed in range(args.seeds):
            ensemble, _ = train_ensemble(system, cfg, samples, seed)
            model = method_model(system, "ours", ensemble, cfg, seed)
            value = solve_on_grid(model, system.failure, grid, system.describe(), cfg.accuracy, cfg.horizon, None,
                                  snapshots=cfg.snapshots).value
            cand = system.domain.sample(100 * args.starts, torch.Generator().manual_seed(seed))
            x = starts_inside(value, cand, args.starts)
            row = {"M": samples, "seed": seed, "starts": int(len(x))}
            if len(x):
                for name, ctrl in (("stationary", SafetyFilter(value)),
                                   ("time_varying", TimeVaryingSafetyController(value))):
                    r = rollout(system, ctrl, x, dt=0.005, horizon=cfg.horizon, integrator="rk4")
                    row[name] = int(r.failed.sum())
            rows.append(row)
            print(f"{samples:>5} {seed:>4} {row['starts']:>6} {row.get('stationary', '-'):>10} "
                  f"{row.get('time_varying', '-'):>12}", flush=True)
    write_json(args.out, {"rows": rows, "grid": args.grid, "wall_time_s": time.perf_counter() - started})
    print(f"wrote {args.out} in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
