"""The neural solver where no grid can go, scored against exact references: products of 2-D copies.

For each dimension (2, 4, 6, 10; the copies are in ``highdim_problems.py``: the shipped robust pendulum
with learned ensemble bounds, pendulums and double integrators with other constants and synthetic
state-dependent bounds) the neural value is fitted on the product's robust HJI-VI, scored against the
exact ``V_ref = min_i V_i`` (each copy solved on a 201 x 201 grid) on ``--random`` uniform states and on
``--band-count`` states uniform on ``{|V_ref| < --band}``, certified (worst-case rollouts under the learned
model, scenario bound) and scored again at the certified level. Each dimension runs in its own process, so
its peak resident memory is its own; wall and CPU seconds of the fit are both reported (the CPU may be
shared: CPU seconds say what a quiet machine would take).

    nice python scripts/bench_highdim.py --dims 2 4 6 --json results/bench_highdim/bench.json
    nice python scripts/bench_highdim.py --dims 6 --steps 6000 --set hidden=[192,192,192]

Targets (issue 13, 2 cores): 6-D IoU >= 0.97 and false-safe <= 0.5% before certification in <= 20 min;
10-D IoU >= 0.95 in <= 45 min; certified sets with 0 false-safe states among the scored samples.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from highdim_problems import CERTIFY_SAMPLES, TUNE_FALSIFY, TUNE_PROPOSALS  # noqa: E402
# 10-D fills its 45 min budget (session 18, one thread beside another run: 32,000 steps IoU 0.628 in 40.6 min,
# against 0.523 at 16,000 in 18.4 min)
# 6-D: four layers over 24,000 steps, ending with a weight average, since oneDNN's float32 matmuls (session 26)
# fit them in about 20 min on 2 cores: IoU 0.9739 with 0.399% false-safe in 19.8 min, and 0.9671 / 0.858% in
# 20.0 min for the run before it (the recipe's 3 x 128 over 16,000 steps: 0.94-0.95).
DEFAULT_STEPS = {2: 3000, 4: 4000, 6: 24000, 10: 32000}
# per-dimension departures from highdim_problems.recipe (under --set). 10-D: the symmetric rollout-target loss
# (session 16: 16,000 steps IoU 0.306, where pessimism 0.7 over 12,000 kept 1 state of the 10^6, IoU 0.012), and the
# rollout labels at four times the weight (session 27, 24,000 steps back to back: IoU 0.609, false-safe 3.6%, band IoU
# 0.374 against 0.494, 8.3%, 0.343 at weight 2; the fit lies below its own labels, scripts/highdim_heads.py --rollouts),
# and every head labelled with its own part's rollout outcome (session 28, 24,000 steps: IoU 0.706, false-safe 0%, band
# IoU 0.394; over the default 32,000 steps 0.586, 3.8%, 0.380 in 34.6 min; value weight 32 without head labels: 0.533,
# 9.4%, 0.297). The head labels halve the heads' cross-talk; their gain in the scores is within one run's variation.
DEFAULT_SETTINGS = {6: {"hidden": [128, 128, 128, 128], "average_decay": 0.998},
                    10: {"rollout_pessimism": 0.5, "rollout_weight": 8.0, "rollout_head_weight": 8.0}}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dims", nargs="+", default=["2", "4", "6", "10"], help="dimensions (or pendulum_x3)")
    p.add_argument("--steps", type=int, help="training steps for every dimension (default: per dimension)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="ValueTrainingConfig overrides (JSON values)")
    p.add_argument("--random", type=int, default=1_000_000)
    p.add_argument("--band-count", type=int, default=100_000)
    p.add_argument("--band", type=float, default=0.05, help="near-boundary states: |V_ref| < band")
    p.add_argument("--certify-samples", type=int, default=CERTIFY_SAMPLES, help="tuning and verification states "
                                                                                 "of the certificate (0 skips it)")
    p.add_argument("--tune-narrowing", type=int, default=0, help="CertificationConfig.tune_narrowing")
    p.add_argument("--tune-proposals", type=int, default=TUNE_PROPOSALS, help="CertificationConfig.tune_proposals (0 = none)")
    p.add_argument("--tune-falsify", type=int, default=TUNE_FALSIFY, help="CertificationConfig.tune_falsify (0 = none)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--load", type=Path, help="score and certify this saved fit (level reset to 0) instead of fitting; "
                                              "one dimension only")
    p.add_argument("--out", type=Path, default=Path("results/bench_highdim"))
    p.add_argument("--json", type=Path, help="also write all rows here")
    p.add_argument("--child", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def _key(text: str):
    return int(text) if text.isdigit() else text


def child(args) -> dict:
    """One dimension in this process."""

    from highdim_problems import HORIZON, filter_latency_us, product_problem, recipe, score, scoring_sets

    from robustreach.checkpoints import load_value
    from robustreach.config import quiet_lightning
    from robustreach.neural import CertificationConfig, certify, fit_value

    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    quiet_lightning()
    key = _key(args.child)
    steps = args.steps or DEFAULT_STEPS.get(key, 6000)
    overrides = {**DEFAULT_SETTINGS.get(key, {}), **{k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}}
    config = recipe(key, steps, **overrides)
    system, model, reference = product_problem(key)
    sets = scoring_sets(reference, args.random, args.band_count, args.band)
    start, cpu = time.perf_counter(), time.process_time()
    if args.load:  # a fit saved before: its uncertified set, certified afresh by this code
        value = load_value(args.load)
        value.level, config = 0.0, type(config)(**value.info.get("training", config.to_dict()))
        steps = config.steps
    else:
        value = fit_value(model, system, HORIZON, config, system=system.describe())
    row = {"loaded": str(args.load) if args.load else None, "dim": system.state_dim, "key": str(key),
           "copies": reference.info["copies"], "steps": steps,
           "fit_wall_s": time.perf_counter() - start, "fit_cpu_s": time.process_time() - cpu,
           "config": config.to_dict(), "before": score(value, sets)}
    if args.certify_samples:
        start = time.perf_counter()
        cert = certify(value, config=CertificationConfig(tune_samples=args.certify_samples, samples=args.certify_samples,
                                                         tune_narrowing=args.tune_narrowing,
                                                         tune_proposals=args.tune_proposals,
                                                         tune_falsify=args.tune_falsify))
        value.level = cert.delta
        value.info["certificate"] = cert.to_dict()
        row.update(certificate=cert.to_dict(), certify_wall_s=time.perf_counter() - start,
                   after=score(value, sets, cert.delta))
    row["filter_latency_us"] = filter_latency_us(value)
    args.out.mkdir(parents=True, exist_ok=True)
    value.info["scores"] = {k: row[k] for k in ("before", "after") if k in row}
    row["checkpoint"] = str(value.save(args.out / f"neural_{key}.ckpt"))
    row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def table(rows: list[dict]) -> str:
    head = (f"{'dim':>4} {'IoU':>6} {'false-safe':>10} {'band IoU':>8} {'cert. IoU':>9} {'cert. FS':>8} "
            f"{'FS count':>8} {'fit wall':>9} {'fit CPU':>8} {'peak MiB':>8} {'filter us':>9}")
    lines = [head]
    for r in rows:
        b, a = r["before"], r.get("after")
        cert = (f"{a['random']['iou']:9.4f} {100 * a['random']['false_safe']:7.3f}% "
                f"{a['random']['false_safe_count'] + a.get('boundary', {}).get('false_safe_count', 0):8d}") if a \
            else f"{'-':>9} {'-':>8} {'-':>8}"
        band = b.get("boundary", {}).get("iou", float("nan"))
        lines.append(f"{r['dim']:4d} {b['random']['iou']:6.4f} {100 * b['random']['false_safe']:9.3f}% {band:8.4f} "
                     f"{cert} {r['fit_wall_s'] / 60:7.1f} m {r['fit_cpu_s'] / 60:6.1f} m {r['peak_rss_mib']:8.0f} "
                     f"{r['filter_latency_us']:9.0f}")
    return "\n".join(lines)


def _without_dims(argv: list[str]) -> list[str]:
    """The command line minus ``--dims`` and its values (each child gets one dimension)."""
    out, skipping = [], False
    for a in argv:
        if a == "--dims":
            skipping = True
        elif skipping and not a.startswith("--"):
            continue
        else:
            skipping = False
            out.append(a)
    return out


def main() -> None:
    args = parse()
    if args.child:
        print(json.dumps(child(args)))
        return
    rows = []
    if args.load and len(args.dims) != 1:
        raise SystemExit("--load takes one dimension (--dims N)")
    for dim in args.dims:
        cmd = [sys.executable, __file__, "--child", dim] + _without_dims(sys.argv[1:])
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"dimension {dim} failed:\n{proc.stderr[-4000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
        if args.json:
            from robustreach.files import write_json
            write_json(args.json, rows)
    print(table(rows))


if __name__ == "__main__":
    main()
