"""Regenerate the shipped high-dimensional checkpoint: ``checkpoints/highdim/pendulum_x3_neural.ckpt``.

The 6-D product of three copies of exactly the shipped robust pendulum problem
(``checkpoints/pendulum/ensemble.ckpt``, alpha = gamma = 3, T = 0.7 s), state
``[theta1, thetadot1, theta2, thetadot2, theta3, thetadot3]``, one torque per copy. The neural value is fitted
with the high-dimensional recipe (``highdim_problems.recipe``), certified by worst-case rollouts under the
learned model (its level is the certified one), scored against the exact reference ``min_i V_i`` of the
shipped 201 x 201 grid, and written with one field table per copy (``SafetyFilter.from_checkpoint`` loads it). A certified set that
is empty on the scored samples is not written (exit status 2) unless ``--keep-empty``.

    nice python scripts/make_highdim_checkpoints.py [--steps 24000] [--out checkpoints/highdim]

The defaults are the shipped checkpoint's settings (session 16): the products' recipe (one head per copy, Adam
2e-4, the network's own rollout outcomes as targets, every 100 steps), 16,000 steps on one thread, the certificate tuning
shell after shell. Since session 20 the certificate is bench_highdim.py's: 40,000 tuning and 40,000 verification
states, and 20,000 tuning states a round proposed near the set's known states. The shipped fit, recertified so
(``--recertify``; session 16's certificate of 20,000 + 20,000 uniform states had put the level at 0.0992), is certified
at level 0.1062 (681 tuning failures, 0 of 40,000 verification rollouts failing, epsilon 0.035%). Its certified set
keeps 175 of the 592 exact safe states among 10^6 uniform ones (IoU 0.296), with 0 false-safe among those and among
10^5 near-boundary states; session 13's (``--steps 24000 --set rollout_weight=0``) kept 55 (IoU 0.093).
Since session 22 each tuning round also rolls out 20,000 states proposed near the hardest states tested
(``--tune-falsify``); the shipped fit recertified so keeps the same level, bit for bit.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from highdim_problems import CERTIFY_SAMPLES, TUNE_FALSIFY, TUNE_PROPOSALS  # noqa: E402
OUT = HERE.parent / "checkpoints" / "highdim"
# The shipped fit's settings on top of highdim_problems.recipe (session 16's rollout labels); --set overrides them
SHIPPED = {"rollout_every": 100, "rollout_batch": 1024, "rollout_starts": 512}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--steps", type=int, default=16000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--certify-samples", type=int, default=CERTIFY_SAMPLES, help="verification states of the certificate")
    parser.add_argument("--tune-proposals", type=int, default=TUNE_PROPOSALS,
                        help="CertificationConfig.tune_proposals: tuning states proposed near the set's known states")
    parser.add_argument("--tune-falsify", type=int, default=TUNE_FALSIFY,
                        help="CertificationConfig.tune_falsify: tuning states proposed near the hardest states tested")
    parser.add_argument("--tune-samples", type=int, default=CERTIFY_SAMPLES,
                        help="tuning states of the certificate (the more, the more of the states just above the level it tries)")
    parser.add_argument("--recertify", type=Path, help="certify this fitted checkpoint again from level 0 instead of fitting")
    parser.add_argument("--keep-empty", action="store_true", help="write the checkpoint even if its certified set is empty")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="ValueTrainingConfig overrides (JSON)")
    args = parser.parse_args()


    from highdim_problems import HORIZON, filter_latency_us, product_problem, recipe, score, scoring_sets

    from robustreach.config import quiet_lightning
    from robustreach.neural import CertificationConfig, certify, fit_value

    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    quiet_lightning()
    system, model, reference = product_problem("pendulum_x3")
    sets = scoring_sets(reference, 1_000_000, 100_000, 0.05)
    overrides = {**SHIPPED, **{k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}}
    if args.recertify:
        from robustreach.checkpoints import load_value

        value = load_value(args.recertify)
        value.level, fit_s = 0.0, value.info.get("fit_wall_s")
    else:
        started = time.perf_counter()
        value = fit_value(model, system, HORIZON, recipe(6, args.steps, **overrides), system=system.describe())
        fit_s = time.perf_counter() - started
    before = score(value, sets)
    cert = certify(value, config=CertificationConfig(tune_samples=args.tune_samples, samples=args.certify_samples,
                                                     tune_proposals=args.tune_proposals,
                                                     tune_falsify=args.tune_falsify))
    value.level = cert.delta
    after = score(value, sets, cert.delta)
    value.info.update(certificate=cert.to_dict(), scores={"before": before, "after": after}, fit_wall_s=fit_s,
                      reference="min_i V_i of checkpoints/pendulum/robust_grid.npz (exact for the product)")
    report = {"fit_wall_s": fit_s, "certificate": cert.to_dict(), "before": before, "after": after,
              "filter_latency_us": filter_latency_us(value)}
    if after["random"]["safe_count"] == 0 and not args.keep_empty:
        # An empty certified set is no checkpoint to ship: say so and leave the shipped directory alone.
        print(json.dumps({**report, "checkpoint": None, "why": "the certified set is empty on the scored samples"},
                         indent=1))
        sys.exit(2)
    path = value.save(args.out / "pendulum_x3_neural.ckpt")
    print(json.dumps({**report, "checkpoint": str(path), "size_mb": path.stat().st_size / 1e6}, indent=1))


if __name__ == "__main__":
    main()
