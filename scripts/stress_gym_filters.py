"""Failing episodes of a gym study's filters under every nominal policy, filtered and unfiltered, in the real env.

A certified filter's promise holds for any nominal controller; this checks it against nominal policies the study
does not use (``upper``/``lower``: every control at a bound; ``square``: switching between them; ``push_value``:
bang-bang against the filter's own value; ``zero``), beside the study's ``random`` and ``push``. Each checkpoint's
episodes start uniform in its own set (seeded) and run the same starts unfiltered.

    python scripts/stress_gym_filters.py checkpoints/inverted_pendulum_v5/robust_grid.npz \\
        checkpoints/inverted_pendulum_v5/mean_grid.npz --episodes 200 --json results/stress.json
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path


def main(argv=None) -> None:
    from robustreach.experiments.gym_episodes import POLICIES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path, help="value checkpoints of the env's declared system")
    p.add_argument("--env", default="InvertedPendulum-v5", help="gymnasium id with a built-in declaration")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--steps", type=int, default=250, help="env steps an episode (the cart-pole's 10 s)")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    p.add_argument("--seed", type=int, default=5, help="seeds starts, resets and the random policy")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args(argv)

    import numpy as np

    from robustreach.experiments.gym_config import GymStudyConfig
    from robustreach.experiments.gym_stress import stress_filters
    from robustreach.files import write_json
    from robustreach.filter.loading import load_filter
    from robustreach.runtime import quiet_lightning, set_threads
    from robustreach.systems import make_system

    set_threads(args.threads)
    quiet_lightning()
    system = make_system(declaration=GymStudyConfig(env=args.env).declaration())
    filters = {path.stem: load_filter(path, system=system, outside="safe") for path in args.checkpoints}
    t0 = time.perf_counter()
    out = stress_filters(args.env, {}, system.state_dim, filters, lambda x: system.failure_np(np.asarray(x))[0],
                         args.policies, args.episodes, args.steps, args.seed, progress=print)
    wall = time.perf_counter() - t0
    print(f"\nfailing episodes, filtered / unfiltered ({args.steps} steps of {args.env}; {wall:.0f} s):")
    print("| policy | " + " | ".join(f"{n} ({out[n]['starts']} starts)" for n in filters) + " |")
    print("|---" * (len(filters) + 1) + "|")
    for policy in args.policies:
        cells = [f"{out[n][policy]['filtered']} / {out[n][policy]['unfiltered']}" if policy in out[n] else "-"
                 for n in filters]
        print(f"| {policy} | " + " | ".join(cells) + " |")
    if args.json:
        write_json(args.json, {"env": args.env, "episodes": args.episodes, "steps": args.steps, "seed": args.seed,
                               "checkpoints": [str(c) for c in args.checkpoints], "wall_s": wall, "results": out})
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
