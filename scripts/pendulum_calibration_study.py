"""Issue 17: is the calibrated score needlessly conservative, or is the recovery it loses the price of coverage?

Reads the ensembles `pendulum_ablation.py --keep` saved. Draws, per seed, the study's calibration rollouts
(seed + 20,000) and held-out rollouts (seed + 10,000), 5,000 transitions each, exactly as the study does.

``--stage scores`` (no grid solve): per (M, seed) and state component,
  - how the realised error scales with the ensemble's spread (median |e| / median spread per spread
    quintile: constant if the error is proportional to the spread), and with |u|;
  - a sweep of the floor fraction: kappa, held-out coverage and the mean half-width over uniform domain
    states at the largest |u| (the bound a solver sees); the ``width`` floor rule's choice and coverage;
  - the score with and without its ``sigma2 |u|`` term (coverage at large |u| too);
``--stage sets`` (grid solves, heavy): recovery against the ground truth of (ours and calibrated at
0.99 with the 0.1 floor, the ablation's rows, only with ``--reference``: for another grid than the ablation's)
  - ours with per-component multipliers chosen so that it covers 1 - eps (calibrated with no floor);
  - calibrated at levels 1 - eps in --levels (both components), and at ours' own coverage (each
    component at the held-out coverage ours reaches): recovery as a function of coverage;
  - calibrated at 1 - eps with the floor chosen from data (``floor_rule="width"``).

    nice -n 5 .venv/bin/python scripts/pendulum_calibration_study.py --stage scores --sizes 300
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from robustreach.data import collect_rollouts
from robustreach.ensemble import load_ensemble
from robustreach.experiments.pendulum import PendulumStudyConfig, grid_value, heldout_rollouts, set_metrics
from robustreach.files import write_json
from robustreach.grid import Grid
from robustreach.runtime import quiet_lightning
from robustreach.uncertainty import BoundsConfig, build_uncertain_model, coverage_report
from robustreach.uncertainty.bounds import _moments, conformal_quantile, ensemble_bounds
from robustreach.uncertainty.calibrated import calibrated_bounds, calibration_scores, spread_floor, spread_scale
from robustreach.uncertainty.model import ModelFields, UncertainModel

FRACTIONS = [1e-4, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0]


def scaled_spread(ensemble, system, kappa: torch.Tensor, floor: torch.Tensor, name: str) -> UncertainModel:
    """``D1 = kappa (sigma1 + floor)``, ``D2 = kappa sigma2`` for given per-component ``kappa``, ``floor``."""
    def fields(x):
        f1, f2, s1, s2 = _moments(ensemble, x)
        k = kappa.to(s1)
        return ModelFields(f1, f2, k * (s1 + floor.to(s1)), k[:, None] * s2)

    return UncertainModel(fields, system.controls, system.domain, name, {"kappa": kappa.tolist(),
                                                                        "floor": floor.tolist()})


def draws(system, cfg, seed: int):
    cal = collect_rollouts(system, replace(cfg.collection, num_samples=cfg.calibration_samples, seed=seed + 20_000))
    return cal, heldout_rollouts(system, cfg, seed)


@torch.no_grad()
def structure(ensemble, system, data) -> dict:
    """Median |e_j| / median spread_j per spread quintile, and Spearman-like rank correlations with |u|."""
    x, u = torch.as_tensor(data.states), torch.as_tensor(data.controls)
    f1, f2, _, _ = _moments(ensemble, x)
    err = (torch.as_tensor(data.derivatives) - f1 - torch.einsum("bnm,bm->bn", f2, u)).abs()
    spread = spread_scale(ensemble, x, u)
    out = {}
    for j in range(system.state_dim):
        order = spread[:, j].argsort()
        q = [order[i * len(order) // 5:(i + 1) * len(order) // 5] for i in range(5)]
        ratio = [float(err[i, j].median() / spread[i, j].median()) for i in q]
        med_spread = [float(spread[i, j].median()) for i in q]

        def rank(v):
            return v.argsort().argsort().double()
        corr_u = float(torch.corrcoef(torch.stack([rank(err[:, j]), rank(u.abs().sum(1))]))[0, 1])
        corr_s = float(torch.corrcoef(torch.stack([rank(err[:, j]), rank(spread[:, j])]))[0, 1])
        out[system.domain.names[j]] = {"error_over_spread_by_spread_quintile": ratio,
                                       "median_spread_by_quintile": med_spread,
                                       "rank_corr_error_spread": corr_s, "rank_corr_error_abs_u": corr_u}
    return out


@torch.no_grad()
def mean_width(model: UncertainModel, system, samples: int = 20_000) -> list[float]:
    """Mean of ``D1 + D2 max|u|`` over seeded uniform domain states, per component."""
    x = system.domain.sample(samples, torch.Generator().manual_seed(1))
    lo, hi = system.controls.tensors()
    f = model.fields(x)
    return (f.D1 + torch.einsum("bnm,m->bn", f.D2, torch.maximum(lo.abs(), hi.abs()).to(f.D2))).mean(0).tolist()


def kappa_for(ensemble, data, floor: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    scores = calibration_scores(ensemble, data, floor)
    return torch.stack([conformal_quantile(scores[:, j:j + 1], float(levels[j]))[0] for j in range(len(levels))])


@torch.no_grad()
def control_term(ensemble, system, cal, held, level: float) -> dict:
    """Does the ``sigma2 |u|`` term of the score follow the error? Calibrated with and without it (floor
    0.1): mean half-width at the largest |u|, held-out coverage overall and on samples with |u| in the
    top fifth of its range (where a missing control term would show)."""
    floor = spread_floor(ensemble, system, 0.1)
    lo, hi = system.controls.tensors()
    big = torch.as_tensor(held.controls).abs().sum(1) >= 0.8 * float(torch.maximum(lo.abs(), hi.abs()).sum())
    out = {}
    for name, use in (("with sigma2 |u|", True), ("without", False)):
        def model_for(kappa, use=use):
            def fields(x):
                f1, f2, s1, s2 = _moments(ensemble, x)
                k = kappa.to(s1)
                return ModelFields(f1, f2, k * (s1 + floor.to(s1)), k[:, None] * s2 * float(use))
            return UncertainModel(fields, system.controls, system.domain, name, {})
        x, u = torch.as_tensor(cal.states), torch.as_tensor(cal.controls)
        f1, f2, s1, s2 = _moments(ensemble, x)
        err = (torch.as_tensor(cal.derivatives) - f1 - torch.einsum("bnm,bm->bn", f2, u)).abs()
        denom = s1 + floor + (torch.einsum("bnm,bm->bn", s2, u.abs()) if use else 0)
        model = model_for(conformal_quantile(err / denom, level))
        out[name] = {"mean_width": mean_width(model, system),
                     "heldout_coverage": coverage_report(model, held).per_component,
                     "heldout_coverage_large_u": coverage_report(model, held.subset(big.nonzero()[:, 0].numpy())).per_component,
                     "large_u_samples": int(big.sum())}
    return out


def stage_scores(ensemble, system, cfg, seed: int) -> dict:
    cal, held = draws(system, cfg, seed)
    level = torch.full((system.state_dim,), cfg.calibration_level)
    sweep = []
    for fr in FRACTIONS:
        floor = spread_floor(ensemble, system, fr)
        kappa = kappa_for(ensemble, cal, floor, level)
        model = scaled_spread(ensemble, system, kappa, floor, f"floor {fr:g}")
        sweep.append({"fraction": fr, "floor": floor.tolist(), "kappa": kappa.tolist(),
                      "heldout_coverage": coverage_report(model, held).per_component,
                      "mean_width": mean_width(model, system)})
    ours = ensemble_bounds(ensemble, system.controls, system.domain, cfg.alpha, cfg.gamma)
    width = calibrated_bounds(ensemble, system, cal, cfg.calibration_level, floor_rule="width", floor_seed=seed)
    rec = width.info["calibration"]
    return {"control_term": control_term(ensemble, system, cal, held, cfg.calibration_level),
            "width_rule": {k: rec[k] for k in ("floor_fraction", "floor", "kappa", "samples", "tune_samples")} | {
                "heldout_coverage": coverage_report(width, held).per_component, "mean_width": mean_width(width, system)},
            "structure_calibration": structure(ensemble, system, cal), "floor_sweep": sweep,
            "ours": {"heldout_coverage": coverage_report(ours, held).per_component,
                     "mean_width": mean_width(ours, system)}}


def stage_sets(ensemble, system, cfg, seed: int, grid, truth_safe, levels: list[float], reference: bool) -> dict:
    cal, held = draws(system, cfg, seed)
    ours = ensemble_bounds(ensemble, system.controls, system.domain, cfg.alpha, cfg.gamma)
    ours_cov = coverage_report(ours, held).per_component
    floor = spread_floor(ensemble, system, 0.1)
    tiny = spread_floor(ensemble, system, 0.0)
    n = system.state_dim
    variants = {}
    if reference:  # the ablation's own rows, solved again on this grid for a same-grid comparison
        variants["ours (alpha = gamma = 3)"] = ours
        variants[f"calibrated at {cfg.calibration_level:g}"] = calibrated_bounds(ensemble, system, cal,
                                                                                 cfg.calibration_level)
    variants[f"ours x per-component kappa at {cfg.calibration_level:g} (no floor)"] = scaled_spread(
        ensemble, system, kappa_for(ensemble, cal, tiny, torch.full((n,), cfg.calibration_level)), tiny, "no floor")
    for lv in levels:
        variants[f"calibrated at {lv:g}"] = scaled_spread(
            ensemble, system, kappa_for(ensemble, cal, floor, torch.full((n,), lv)), floor, f"cal {lv:g}")
    variants[f"calibrated at {cfg.calibration_level:g}, width floor"] = calibrated_bounds(
        ensemble, system, cal, cfg.calibration_level, floor_rule="width", floor_seed=seed)
    variants["calibrated at ours' held-out coverage"] = scaled_spread(
        ensemble, system, kappa_for(ensemble, cal, floor, torch.tensor(ours_cov)), floor, "cal at ours")
    out = {}
    for name, model in variants.items():
        t0 = time.perf_counter()
        value = grid_value(model, system, grid, cfg)
        info = model.info.get("calibration", model.info)
        out[name] = {**set_metrics(value.value_grid, truth_safe), "heldout_coverage": coverage_report(model, held).per_component,
                     "mean_width": mean_width(model, system), "kappa": info.get("kappa"), "floor": info.get("floor"),
                     "solve_s": time.perf_counter() - t0}
        print(f"  {name}: recovered {out[name]['recovered']:.3f}, false safe {out[name]['false_safe']:.4f}, "
              f"coverage {[round(c, 4) for c in out[name]['heldout_coverage']]}", flush=True)
    return out


def plot_tradeoff(result: dict, path: Path) -> None:
    """Recovered against held-out thetadot coverage, one line a seed: the calibrated levels, ours, the
    calibrated bounds at ours' coverage and at 1 - eps with the width floor."""
    from matplotlib.figure import Figure

    from robustreach.files import save_figure

    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for i, (key, rows) in enumerate(result.items()):
        color = f"C{i}"
        levels = sorted((v["heldout_coverage"][-1], v["recovered"]) for k, v in rows.items()
                        if k.startswith("calibrated at 0") and "width" not in k)
        ax.plot([c * 100 for c, _ in levels], [r * 100 for _, r in levels], "o-", color=color,
                label=f"calibrated at 1 - eps, {key}")
        for name, marker in (("ours (alpha = gamma = 3)", "s"), ("calibrated at ours' held-out coverage", "x"),
                             ("calibrated at 0.99, width floor", "^")):
            if name in rows:
                v = rows[name]
                ax.plot(v["heldout_coverage"][-1] * 100, v["recovered"] * 100, marker, color=color, ms=8,
                        mfc="none" if marker != "x" else None, label=name if i == 0 else None)
    ax.set_xlabel("held-out coverage of thetadot errors [%]")
    ax.set_ylabel("safe set recovered [%]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path, dpi=150, bbox_inches="tight")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=["scores", "sets"], required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[300])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--levels", type=float, nargs="+", default=[0.8, 0.9, 0.95])
    ap.add_argument("--grid", type=int, default=201)
    ap.add_argument("--reference", action="store_true", help="also solve ours and calibrated at 0.99 (floor 0.1)")
    ap.add_argument("--ensembles", default="results/pendulum_ablation/ensembles")
    ap.add_argument("--out", default=None)
    ap.add_argument("--plot", default=None, help="sets stage: also draw recovered against coverage (.png)")
    args = ap.parse_args()
    quiet_lightning()
    cfg = PendulumStudyConfig(neural=False, grid_shape=[args.grid, args.grid])
    system = cfg.system.build()
    out_path = Path(args.out or f"results/pendulum_ablation/calibration_{args.stage}.json")
    result = json.loads(out_path.read_text()) if out_path.is_file() else {}
    grid = truth_safe = None
    if args.stage == "sets":
        grid = Grid.from_domain(system.domain, cfg.grid_shape)
        truth_safe = grid_value(build_uncertain_model(system, BoundsConfig(kind="truth")), system, grid, cfg).value_grid > 0
    for samples in args.sizes:
        for seed in args.seeds:
            key = f"M={samples} seed={seed}"
            path = Path(args.ensembles) / f"M{samples}_seed{seed}.ckpt"
            if key in result or not path.is_file():
                continue
            print(key, flush=True)
            ensemble = load_ensemble(path)
            result[key] = (stage_scores(ensemble, system, cfg, seed) if args.stage == "scores" else
                           stage_sets(ensemble, system, cfg, seed, grid, truth_safe, args.levels, args.reference))
            write_json(out_path, result)
    if args.plot and args.stage == "sets":
        plot_tradeoff(result, Path(args.plot))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
