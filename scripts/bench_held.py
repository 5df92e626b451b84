"""Accuracy of the sample-and-hold neural fit against what it aims at: the held backup's fixed point on a grid.

The held fit (``ValueTrainingConfig.hold``) estimates the discrete-time robust value by fitted value iteration,
and fitted value iteration drifts optimistic (README, sessions 8-9). This bench fits it on a problem where a grid
still fits, iterates the same one-hold backup on the grid's nodes
(:func:`robustreach.neural.held_fixed_point.held_fixed_point`) and scores the fit's set against that fixed
point: IoU and the share of the fit's set outside it (optimism), for each ``--variant`` side by side
(``--set``: overrides of the base every fit starts from). ``one_step_violations``: the share of states uniform in the
fit's set from which the deployed one-hold look-ahead filter finds no candidate keeping the worst next value in the
set (:func:`robustreach.filter.invariance.one_step_violations`; 0 for an invariant set).

Default problem: the shipped robust pendulum (``checkpoints/pendulum/ensemble.ckpt``, ours alpha = gamma = 3),
holds of 0.05 s over 0.7 s (14 holds), 9 held controls, a 201^2 grid. ``--variant NAME:KEY=VALUE,...``
adds a fit; ``base`` is the script's defaults (session 9's setting: 1,500 steps of 2,048 points).

``--run DIR``: a gym study's run instead (``robustreach reproduce gym ... --out DIR``): its ensemble (ours),
its declared system, hold and horizon, scored against the run's own discrete-time grid (``robust_grid.npz``,
the rigorous box recursion; on the pendulum its set lies inside the backup's fixed point, session 9) on that
grid's nodes; no fixed point is iterated (at 4-D it takes about 20 min on 15^4 nodes).

    python scripts/bench_held.py --threads 1
    python scripts/bench_held.py --variant 'targets:rollout_weight=2.0,rollout_every=100'
    python scripts/bench_held.py --run results/gym_quick --variant 'nstep:rollout_weight=2.0,rollout_holds=5'
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path


DEFAULTS = dict(steps=1500, batch_points=2048, hold_controls=9, hold_substeps=2, value_floor=0.3,
                validation_interval=1500, table_resolution=201, fields_from_table=True)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ensemble", default="checkpoints/pendulum/ensemble.ckpt")
    p.add_argument("--run", type=Path, help="a gym study's output folder (module docstring)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides of the base (JSON values)")
    p.add_argument("--dt", type=float, default=0.05, help="the hold [s]")
    p.add_argument("--holds", type=int, default=14)
    p.add_argument("--grid", type=int, default=201, help="nodes a dim of the fixed point's grid")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                   help="a fit with these ValueTrainingConfig overrides (JSON values); base runs too unless --skip-base")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--skip-base", action="store_true", help="fit the --variant settings only")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--save", type=Path, help="save each fit here as NAME_seedS.ckpt")
    p.add_argument("--invariance", type=int, default=4000, metavar="N",
                   help="one-step violations of each fit's set on N states uniform in it, under the filter's "
                        "one-hold look-ahead (9 candidates a control, 4 RK4 sub-steps; 0: off)")
    return p.parse_args(argv)


# The gym study's held fit (the double pendulum's profile): 5 held controls, 1 RK4 sub-step, a table of 21 a dim.
GYM_DEFAULTS = dict(steps=3000, hold_controls=5, hold_substeps=1, table_resolution=21, validation_interval=3000)


def gym_run_problem(run: Path):
    """``(system, ours model, dt, holds, grid nodes, the run's discrete-time value there)`` of a gym study run."""
    from robustreach.checkpoints import load_value
    from robustreach.ensemble import load_ensemble
    from robustreach.experiments.gym_config import GymStudyConfig
    from robustreach.systems import make_system
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    config = json.loads((run / "study_config.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    study = GymStudyConfig(env=config["env"], system=config.get("system"))
    system = make_system(declaration=study.declaration())
    model = build_uncertain_model(system, BoundsConfig(kind="ours", ensemble=None, alpha=config["alpha"],
                                                       gamma=config["gamma"]), load_ensemble(run / "ensemble.ckpt"))
    grid_value = load_value(run / "robust_grid.npz")
    points = grid_value.grid.points()
    return system, model, float(metrics["dt"]), int(config["holds"]), points, grid_value.value(points).numpy()


def invariance(value, model, dt: float, states: int, seed: int) -> float:
    """:func:`~robustreach.filter.invariance.one_step_violations` of ``value``'s set at level 0 on ``states``
    states uniform in it, under the study's filter setting (9 candidates a control, 4 sub-steps)."""
    from robustreach.filter.invariance import set_invariance
    from robustreach.filter.neural_hold_level import held_filter

    value.level = 0.0
    return set_invariance(held_filter(value, model, dt, 9, 4), states, seed)[0]


def variants(specs: list[str]) -> dict[str, dict]:
    out: dict[str, dict] = {"base": {}}
    for spec in specs:
        name, _, body = spec.partition(":")
        if not name or not body:
            raise SystemExit(f"--variant takes NAME:KEY=VALUE,..., got {spec!r}")
        out[name] = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in body.split(","))}
    return out


def main(argv=None) -> int:
    args = parse(argv)
    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    from robustreach.grid import Grid
    from robustreach.grid.discrete_boxes import candidate_controls
    from robustreach.neural import ValueTrainingConfig, fit_value
    from robustreach.neural.fields import tabulated_model
    from robustreach.neural.fit import solved_failure
    from robustreach.neural.held_fixed_point import held_fixed_point
    from robustreach.neural.validation import safe_set_metrics
    from robustreach.systems import InvertedPendulum
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    if args.run:
        system, model, dt, holds, points, fixed = gym_run_problem(args.run)
        base = ValueTrainingConfig(**{**DEFAULTS, **GYM_DEFAULTS, **overrides}, hold=dt)
    else:
        system = InvertedPendulum()
        model = build_uncertain_model(system, BoundsConfig(kind="ours", ensemble=args.ensemble, alpha=3.0, gamma=3.0))
        dt, holds = args.dt, args.holds
        base = ValueTrainingConfig(**{**DEFAULTS, **overrides}, hold=dt)
        grid = Grid.from_domain(system.domain, (args.grid,) * system.domain.dim)
        start = time.perf_counter()
        fixed = held_fixed_point(tabulated_model(model, base.table_resolution), solved_failure(system, model, base),
                                 grid, dt, holds, candidate_controls(model.controls, base.hold_controls),
                                 base.hold_substeps)
        fixed = fixed.reshape(-1).numpy()
        points = grid.points()
    print(f"reference: safe share {(fixed > 0).mean():.2%} of {fixed.size} nodes", flush=True)
    rows = []
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
    fits = variants(args.variant)
    if args.skip_base and args.variant:
        del fits["base"]
    for name, variant in fits.items():
        for seed in args.seeds:
            cfg = replace(base, **variant, seed=seed)
            start = time.perf_counter()
            value = fit_value(model, system, dt * holds, cfg,
                              trainer_kwargs={"logger": False, "enable_progress_bar": False})
            wall = time.perf_counter() - start
            v = value.value(points).numpy()
            m = safe_set_metrics(v, fixed)  # false_safe: the share of the fit's set outside the fixed point's
            row = {"variant": name, "seed": seed, "overrides": variant, "fit_s": wall, "iou": m["iou"],
                   "outside_share_of_fit": m["false_safe"], "missed_share_of_fixed_point": 1.0 - m["recovered"],
                   "safe_share": float((v > 0).mean())}
            if args.invariance:
                row["one_step_violations"] = invariance(value, model, dt, args.invariance, seed)
            if args.save:
                row["checkpoint"] = str(value.save(args.save / f"{name}_seed{seed}.ckpt"))
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"fixed_point_safe_share": float((fixed > 0).mean()), "rows": rows},
                                              indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
