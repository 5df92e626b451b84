"""Time-to-accuracy of the neural value solver against the 201 x 201 grid on the pendulum's robust BRT.

The uncertain model is the paper's (alpha = gamma = 3, an ensemble trained on M = 300 samples,
horizon 0.7 s): pass ``--ensemble PATH`` for a trained ensemble checkpoint, or let the script train one
(375 rollout samples split 300 / 75, 5 members 3 x 256 ReLU, 128 epochs, as configs/pendulum). ``--model
synthetic`` uses the true pendulum with state-dependent boxes instead, ``--model truth`` no uncertainty.

The recipe is the pendulum study's (``experiments.pendulum.pendulum_value``: 500 steps with rollout
targets, the fields tabulated first, compiled only from 1,500 steps); ``--recipe defaults`` starts from
``ValueTrainingConfig()`` instead (the residual alone), and ``--set`` overrides either. For each step budget in ``--steps`` (default:
the recipe's) the network is fitted from scratch (each budget its own learning-rate
schedule), validated against the grid along the way, and its final accuracy reported against its
training time: the curve (time, IoU, false-safe). The largest fit is then certified (worst-case rollouts
under the uncertain model and on the true plant) and the grid is checked for states with ``V > delta``
that the grid calls unsafe. Results go to ``--out/bench_neural.json``.

Examples: ``python scripts/bench_neural.py --threads 1 --certify-samples 0`` (the study's recipe, issue 13's
target IoU >= 0.98 in <= 45 s); ``python scripts/bench_neural.py --recipe defaults --compile --steps 500 1200``
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def build_model(kind: str, ensemble: str | None, out: Path, system):
    """The uncertain model to solve: a trained ensemble's (ours, alpha = gamma = 3), synthetic or truth."""
    from robustreach.neural.synthetic import synthetic_robust_model
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model, system_model

    if kind == "truth":
        return system_model(system), {"model": "truth"}
    if kind == "synthetic":
        return synthetic_robust_model(system), {"model": "synthetic"}
    info: dict = {"model": "ensemble"}
    if ensemble is None:
        from robustreach.data.rollouts import RolloutConfig, collect_rollouts
        from robustreach.ensemble import fit_ensemble

        start = time.perf_counter()
        data = collect_rollouts(system, RolloutConfig(num_samples=375, dt=0.01, max_steps=100, seed=0))
        module, trainer = fit_ensemble(
            data, module_kwargs={"num_members": 5, "hidden": (256, 256, 256), "activation": "relu", "lr": 2e-4,
                                 "periodic_inputs": (0,), "seed": 0},
            trainer_kwargs={"max_epochs": 128, "accelerator": "cpu", "devices": 1, "logger": False,
                            "enable_checkpointing": False, "enable_progress_bar": False,
                            "enable_model_summary": False},
            datamodule_kwargs={"fractions": (0.8, 0.2, 0.0), "batch_size": 256, "seed": 0})
        ensemble = str(out / "ensemble.ckpt")
        trainer.save_checkpoint(ensemble)
        info["ensemble_train_s"] = time.perf_counter() - start
    info["ensemble"] = ensemble
    model = build_uncertain_model(system, BoundsConfig(kind="ours", ensemble=ensemble, alpha=3.0, gamma=3.0))
    return model, info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=("ensemble", "synthetic", "truth"), default="ensemble")
    parser.add_argument("--ensemble", default=None, help="ensemble checkpoint (default: train one)")
    parser.add_argument("--recipe", choices=("study", "defaults"), default="study",
                        help="the pendulum study's value recipe, or ValueTrainingConfig's defaults")
    parser.add_argument("--steps", type=int, nargs="+", default=None, help="step budgets (default: the recipe's)")
    parser.add_argument("--batch-points", type=int, default=None, help="points a step (default: the recipe's)")
    parser.add_argument("--validation-interval", type=int, default=500)
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                        help="torch.compile the loss (about 1.3x faster a step, 13-43 s to compile; "
                             "default: the recipe's, auto)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--grid", type=int, default=201)
    parser.add_argument("--certify-samples", type=int, default=10_000, help="0 skips certification")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="ValueTrainingConfig overrides (JSON values), e.g. value_floor=0.3 batch_points=2048")
    parser.add_argument("--out", type=Path, default=Path("results/bench_neural"))
    args = parser.parse_args()
    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    args.out.mkdir(parents=True, exist_ok=True)

    from robustreach.grid import Grid, SolverSettings, solve_brt
    from robustreach.neural import (CertificationConfig, GridReference, ValueTrainingConfig, certify, fit_value,
                                    safe_set_metrics)
    from robustreach.experiments.pendulum import pendulum_value
    from robustreach.systems import InvertedPendulum

    system, horizon = InvertedPendulum(), 0.7
    model, model_info = build_model(args.model, args.ensemble, args.out, system)
    start = time.perf_counter()
    grid = Grid.from_domain(system.domain, args.grid)
    solution = solve_brt(model, system.failure, grid, SolverSettings.preset("very_high"), horizon, device="cpu",
                         progress=False)
    grid_s = time.perf_counter() - start
    ref = GridReference(grid.axes_np(), solution.value.cpu().numpy(), grid.periodic)
    print(f"model {model_info}; grid {args.grid}^2 solve {grid_s:.1f} s, grid safe share {np.mean(ref.value > 0):.4f}")

    recipe = pendulum_value() if args.recipe == "study" else ValueTrainingConfig()
    flags = {k: v for k, v in (("batch_points", args.batch_points), ("compile", args.compile)) if v is not None}
    runs, value = [], None
    print(f"{'steps':>6} {'train s':>8} {'wall s':>7} {'CPU s':>7} {'IoU':>7} {'false-safe':>10} {'recovered':>9} {'load':>5}")
    for steps in sorted(args.steps or [recipe.steps]):
        overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
        config = replace(recipe, **{**flags, **overrides, "steps": steps,
                                    "validation_interval": min(args.validation_interval, steps)})
        start, cpu = time.perf_counter(), time.process_time()
        value = fit_value(model, system, horizon, config, reference=ref,
                          trainer_kwargs={"default_root_dir": str(args.out / f"logs_{steps}")})
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        final = value.info["history"][-1]
        runs.append({"steps": steps, "train_s": value.info["train_time_s"], "wall_s": wall, "cpu_s": cpu,
                     "load_after": os.getloadavg()[0],
                     "history": value.info["history"], **{k: final[k] for k in ("iou", "false_safe", "recovered", "value_mse")}})
        print(f"{steps:6d} {value.info['train_time_s']:8.1f} {wall:7.1f} {cpu:7.1f} {final['iou']:7.4f} "
              f"{100 * final['false_safe']:9.2f}% {100 * final['recovered']:8.2f}% {os.getloadavg()[0]:5.1f}", flush=True)
    assert value is not None
    value.save(args.out / "value.ckpt")
    report = {"model": model_info, "grid": {"shape": args.grid, "solve_s": grid_s}, "runs": runs,
              "threads": args.threads, "recipe": args.recipe, "config": config.to_dict()}
    if args.certify_samples <= 0:
        (args.out / "bench_neural.json").write_text(json.dumps(report, indent=1))
        return

    start = time.perf_counter()
    cert_cfg = CertificationConfig(tune_samples=args.certify_samples, samples=args.certify_samples)
    result = certify(value, model, plant=system, config=cert_cfg)
    cert_s = time.perf_counter() - start
    v_net = value.value(torch.as_tensor(ref.points(), dtype=torch.float32)).numpy()
    unsafe_above = int(np.sum((v_net > result.delta) & (ref.value.reshape(-1) <= 0)))
    at_delta = safe_set_metrics(v_net, ref.value, level=result.delta)
    print(f"certified: delta {result.delta:.4f}, epsilon {result.epsilon:.2e} at confidence {result.beta}, "
          f"{result.failures} failures of {result.samples} (tuning found {result.tune_failures}), {cert_s:.1f} s")
    print(f"at delta: IoU {at_delta['iou']:.4f}, false-safe {100 * at_delta['false_safe']:.2f}%, "
          f"recovered {100 * at_delta['recovered']:.2f}%; grid-unsafe states with V > delta: {unsafe_above}")
    value.level = result.delta
    value.info["certificate"] = result.to_dict()
    value.save(args.out / "value_certified.ckpt")
    report.update(certificate=result.to_dict(), certify_s=cert_s, at_delta=at_delta,
                  grid_unsafe_above_delta=unsafe_above)
    (args.out / "bench_neural.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
