"""The paper's TurtleBot study in simulation: a learned 4-D model of a payload-carrying vehicle.

The simulated :class:`~robustreach.systems.PayloadTurtleBot` stands in for the real robot; the learning
code sees it only through recorded trajectories. Pipeline:

1. record 120 runs of about 5 s under random angular-velocity set points (finite differences of noisy
   poses) and fit the 5-member ensemble over ``(theta, omega)``: the vehicle's dynamics do not depend on
   where it is, so the nets drop ``px, py`` (``input_dims=[2, 3]``);
2. our robust safe set (alpha = gamma = 3) with the neural solver, its level certified by worst-case
   rollouts on the learned model, cross-checked by a coarse 4-D grid; the mean-dynamics set (grid); the
   Dubins3D set at the nominal speed and turn limit (3-D grid); and, since this is a simulation, the
   true vehicle's set (grid, noise-free) as a diagnostic; the ``calibrated`` bounds' set (grid), whose
   split-conformal multipliers come from held-out runs, with its bounds' coverage on further held-out
   runs (:mod:`.turtlebot_calibrated`);
3. closed-loop tests on the true vehicle: safety controllers from inside each set, and the nominal
   ``u = 0`` filtered least-restrictively by the Dubins3D value and by ours.

The Dubins value lives on ``[px, py, theta]``; :class:`LiftedValue` lets a filter of the 4-D vehicle use it
(the Dubins model has no yaw-rate state: exactly the mismatch the study is about).
"""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..checkpoints import load_value
from ..data import TransitionDataset, collect_trajectories
from ..evaluate.metrics import compare_sets
from ..files import write_json
from ..grid import Grid
from ..simulation import RolloutResult
from ..systems import ControlAffineSystem
from ..uncertainty import BoundsConfig, build_uncertain_model, system_model
from ..uncertainty.model import UncertainModel
from ..value import LiftedValue, ValueFunction
from . import common
from .common import GridSolve, load_solve, plain_config, values_on
from .turtlebot_calibrated import calibrated_model, coverage_metrics, record_held_out
from .turtlebot_config import TurtleBotDataConfig, TurtleBotEvalConfig, TurtleBotStudyConfig
from .turtlebot_figures import make_figures, pick_spread, vehicle_loop

ENTRIES = ("mean_controller", "ours_controller", "dubins_filter", "ours_filter")
LABELS = {"ours": "ours (neural, certified)", "ours_grid": "ours (4-D grid check)", "mean": "mean dynamics",
          "dubins": "Dubins3D", "truth": "true vehicle (simulation only)", "calibrated": "calibrated (4-D grid)"}


def train_ensemble(data: TransitionDataset, cfg: TurtleBotStudyConfig):
    """Fit the ensemble on ``data`` (80/20 split, ``cfg.trainer``'s devices), quietly; returns (module, trainer)."""
    from ..ensemble.config import SplitConfig
    from ..ensemble.train import train_ensemble as fit

    split = SplitConfig(fractions=[0.8, 0.2, 0.0], batch_size=cfg.batch_size, seed=cfg.seed)
    return fit(data, cfg.ensemble, cfg.trainer, seed=cfg.seed, split=split)


def solve_on_grid(model: UncertainModel, failure: Callable[[Tensor], Tensor], grid: Grid, system: dict,
                  cfg: TurtleBotStudyConfig) -> GridSolve:
    """A grid solve over ``cfg.horizon`` with the convergence check at ``cfg.convergence_check`` (a calibrated
    model's record goes into the value's config: :func:`~robustreach.experiments.common.calibration_entry`)."""
    return common.solve_on_grid(model, failure, grid, system, cfg.accuracy, cfg.horizon, cfg.convergence_check)


def fit_neural(model: UncertainModel, system: ControlAffineSystem, cfg: TurtleBotStudyConfig,
               reference: GridSolve | None = None, grid: Grid | None = None):
    """Our robust value with the neural solver (validated against the grid cross-check when given)."""
    from ..neural.fit import fit_value

    ref = None if reference is None or grid is None else (grid.axes_np(), reference.nodes, grid.periodic)
    return fit_value(model, system, cfg.neural_horizon, cfg.value, reference=ref,
                     trainer_kwargs=common.device_arguments(cfg.trainer), system=system.describe())


def certify_neural(neural, cfg: TurtleBotStudyConfig) -> dict:
    """Set ``neural.level`` to the certified level (on the learned model only) and return the certificate."""
    from ..neural.certify import CertificationConfig, certify

    n = cfg.certify_samples
    result = certify(neural, config=CertificationConfig(tune_samples=n, samples=n, dt=cfg.certify_dt,
                                                        time_varying=False, max_rounds=3, seed=cfg.seed))
    neural.level = result.delta
    return result.to_dict()


def solve_dubins(cfg: TurtleBotStudyConfig) -> GridSolve:
    """The Dubins3D safe set at the nominal speed and turn limit (3-D grid)."""
    dubins = cfg.nominal.build()
    grid = Grid.from_domain(dubins.domain, cfg.dubins_grid_shape)
    return solve_on_grid(system_model(dubins, "dubins"), dubins.failure, grid, dubins.describe(), cfg)


def sample_arena_states(system: ControlAffineSystem, count: int, start_omega: float,
                        generator: torch.Generator) -> Tensor:
    """Uniform states with the position in the arena, any heading, yaw rate in ``[-start_omega, start_omega]``."""
    x = system.domain.sample(count, generator)
    x[:, 0] = system.arena_x / 2 * (2 * torch.rand(count, generator=generator) - 1)
    x[:, 1] = system.arena_y / 2 * (2 * torch.rand(count, generator=generator) - 1)
    x[:, 3] = start_omega * (2 * torch.rand(count, generator=generator) - 1)
    return x


closed_loop = vehicle_loop  # the study's closed loop: u* throughout, or u = 0 filtered


def exit_summary(result: RolloutResult) -> dict:
    """Share of rollouts that left the arena, with counts and the mean time to leave."""
    s = result.summary()
    return {"exit_rate": s["failure_rate"], "starts": s["starts"], "exits": s["failures"],
            "mean_time_to_exit_s": s["mean_time_to_failure"], "intervention_rate": s["intervention_rate"]}


def set_agreement(safe: np.ndarray, reference: np.ndarray) -> dict:
    """IoU, false-safe and missed shares of two masks (:func:`robustreach.evaluate.metrics.compare_sets`)."""
    c = compare_sets(safe, reference)
    return {"iou": c.iou, "false_safe": c.false_safe, "missed": c.missed}


def run_turtlebot_study(cfg: TurtleBotStudyConfig, out: str | Path, log=print, resume: bool = False) -> dict:
    """Run the study; write ``metrics.json``, ``safe_sets.png``, ``rollouts.png``, ``filtering.png``, the
    ensemble (``ensemble.ckpt``) and the value checkpoints (``robust_neural.ckpt`` and the grid values
    ``ours_grid.npz``, ``mean_grid.npz``, ``truth_grid.npz``, ``dubins_grid.npz``, ``calibrated_grid.npz``
    with its calibration record) into ``out``.

    ``resume``: reuse the ensemble, grid values and neural value an interrupted run of the same config
    left in ``out`` (their stage times are then missing from ``wall_times_s``; data are re-recorded,
    which is deterministic and takes seconds).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    times: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        times[name] = time.perf_counter() - since
        return time.perf_counter()

    vehicle = cfg.system.build()
    ev = cfg.evaluation
    t = time.perf_counter()
    data = collect_trajectories(vehicle, cfg.data)
    omega_q = np.quantile(data.states[:, 3], [0.01, 0.5, 0.99]).tolist()
    log(f"data: {len(data)} samples from {data.meta['trajectories']} runs; omega 1/50/99% quantiles "
        f"{np.round(omega_q, 2).tolist()}")
    t = lap("data_s", t)
    if resume and (out / "ensemble.ckpt").exists():
        from ..ensemble import load_ensemble
        ensemble = load_ensemble(out / "ensemble.ckpt")
        log(f"ensemble: resumed from {out / 'ensemble.ckpt'}")
    else:
        ensemble, trainer = train_ensemble(data, cfg)
        trainer.save_checkpoint(out / "ensemble.ckpt")  # Lightning writes through the ensemble's atomic CheckpointIO
        t = lap("ensemble_s", t)
        log(f"ensemble: {cfg.ensemble.num_members} x {cfg.ensemble.hidden} trained in {times['ensemble_s']:.0f} s")

    bounds = dict(ensemble=None, alpha=cfg.alpha, gamma=cfg.gamma)
    ours_model = build_uncertain_model(vehicle, BoundsConfig(kind="ours", **bounds), ensemble)
    mean_model = build_uncertain_model(vehicle, BoundsConfig(kind="mean", **bounds), ensemble)
    models = {"ours_grid": ours_model, "mean": mean_model, "dubins": None}
    if cfg.truth:
        models["truth"] = system_model(vehicle)
    if cfg.calibrated:  # held-out runs like the training runs (other seeds): calibration and coverage
        runs = record_held_out(vehicle, cfg)
        models["calibrated"] = calibrated_model(ensemble, vehicle, runs, data, cfg)
    grid = Grid.from_domain(vehicle.domain, cfg.grid_shape)
    desc = vehicle.describe()
    solves: dict[str, GridSolve] = {}
    for name, model in models.items():
        path = out / f"{name.removesuffix('_grid')}_grid.npz"
        if resume and path.exists():
            solves[name] = load_solve(path)
            log(f"{LABELS[name]}: resumed from {path}")
            continue
        solves[name] = solve_dubins(cfg) if name == "dubins" else solve_on_grid(model, vehicle.failure, grid, desc, cfg)
        solves[name].value.save(path)
        t = lap(f"grid_{name}_s", t)
        log(f"{LABELS[name]}: {json.dumps(solves[name].check)}")

    values: dict[str, ValueFunction] = {"mean": solves["mean"].value, "ours_grid": solves["ours_grid"].value,
                                        "dubins": LiftedValue(solves["dubins"].value, vehicle.domain)}
    values.update({k: solves[k].value for k in ("truth", "calibrated") if k in solves})
    metrics: dict = {"config": plain_config(cfg),
                     "data": {"samples": len(data), "trajectories": data.meta["trajectories"],
                              "omega_quantiles_1_50_99": omega_q},
                     "convergence": {k: s.check for k, s in solves.items()}}
    if cfg.calibrated:  # level, kappa, n and the set's description; coverage of the bounds on held-out runs
        metrics["calibration"] = models["calibrated"].info["calibration"]
        metrics["bounds_coverage"] = coverage_metrics({"ours": ours_model, "calibrated": models["calibrated"]}, runs)
        for where, table in metrics["bounds_coverage"].items():
            shares = {k: {c: round(v["coverage"], 4) for c, v in r["per_component"].items()}
                      for k, r in table["models"].items()}
            log(f"bounds coverage, {where}: {json.dumps(shares)}")
    if cfg.neural:
        path = out / "robust_neural.ckpt"
        if resume and path.exists():
            neural = load_value(path)
            neural.level = 0.0  # the fit is reused; certification is cheap and redone with this config
            log(f"neural value: resumed from {path}")
        else:
            neural = fit_neural(ours_model, vehicle, cfg, solves["ours_grid"], grid)
            t = lap("neural_s", t)
        if cfg.certify:
            neural.info["certification"] = certify_neural(neural, cfg)
            t = lap("certify_s", t)
            log(f"certified level {neural.level:.4f}: {json.dumps(neural.info['certification'])}")
        neural.save(path)
        metrics["neural"] = {k: neural.info.get(k) for k in ("train_time_s", "steps", "certification", "history",
                                                             "edges", "caveats")}
        values["ours"] = neural
        if neural.level != 0.0:  # the network's own set {V > 0}, to show what certification changed
            values["ours_uncertified"] = copy.copy(neural)
            values["ours_uncertified"].level = 0.0
    else:
        values["ours"] = values["ours_grid"]

    # Sets on the 4-D grid nodes: coverage and the neural-vs-grid agreement. Grid sets take their solver's
    # node values: interpolating at a node can turn the (near-)0 of a conservative edge into +1e-16.
    nodes = grid.points()
    exact = {id(s.value): s.nodes.reshape(-1).astype(np.float64) for k, s in solves.items() if k != "dubins"}
    on_nodes = {k: exact[id(values[k])] - float(values[k].level) if id(values[k]) in exact else v
                for k, v in values_on(values, nodes).items()}
    # Off the grid's non-periodic edge planes: the arena walls (failure for every set) and |omega| = 1.2,
    # where conservative edges make every grid set unsafe (the study's neural value leaves the edges out).
    index = np.indices(grid.shape).reshape(len(grid.shape), -1)
    interior = np.all([(index[d] > 0) & (index[d] < n - 1) for d, n in enumerate(grid.shape)
                       if not grid.periodic[d]], axis=0)
    in_arena = (vehicle.failure(nodes) >= 0).numpy()
    metrics["coverage"] = {k: float((v > 0).mean()) for k, v in on_nodes.items()}
    metrics["coverage_of_arena"] = {k: float((v[in_arena] > 0).mean()) for k, v in on_nodes.items()}
    grid_safe = on_nodes["ours_grid"] > 0
    # The solver's own agreement ("uncertified": the network's {V > 0}), then the certified set's.
    certified = "ours_uncertified" in on_nodes
    compared = {"uncertified": "ours_uncertified", "certified": "ours"} if certified else {"uncertified": "ours"}
    metrics["neural_vs_grid"] = {name: set_agreement(on_nodes[key] > 0, grid_safe) for name, key in compared.items()}
    metrics["neural_vs_grid_interior"] = {name: set_agreement(on_nodes[key][interior] > 0, grid_safe[interior])
                                          for name, key in compared.items()}
    if cfg.truth:
        truth_safe = on_nodes["truth"] > 0
        metrics["versus_truth"] = {k: compare_sets(v > 0, truth_safe).to_dict()
                                   for k, v in on_nodes.items() if k != "truth"}
        metrics["versus_truth_interior"] = {k: compare_sets(v[interior] > 0, truth_safe[interior]).to_dict()
                                            for k, v in on_nodes.items() if k != "truth"}
    log(f"coverage {json.dumps(metrics['coverage'])}; neural vs grid {json.dumps(metrics['neural_vs_grid'])}")
    t = lap("set_metrics_s", t)

    # Closed loop from random starts inside each set.
    gen = torch.Generator().manual_seed(ev.seed)
    cand = sample_arena_states(vehicle, ev.candidates, ev.start_omega, gen)
    cand_v = values_on(values, cand)
    inside = {k: np.flatnonzero(v > 0) for k, v in cand_v.items()}
    mean_only = np.flatnonzero((cand_v["mean"] > 0) & (cand_v["ours"] <= 0))
    dubins_only = np.flatnonzero((cand_v["dubins"] > 0) & (cand_v["ours"] <= 0))
    plan = {"mean_controller": ("mean", inside["mean"], False), "ours_controller": ("ours", inside["ours"], False),
            "dubins_filter": ("dubins", inside["dubins"], True), "ours_filter": ("ours", inside["ours"], True),
            "mean_controller_outside_ours": ("mean", mean_only, False),
            "dubins_filter_outside_ours": ("dubins", dubins_only, True),
            "ours_grid_controller": ("ours_grid", inside["ours_grid"], False),
            "ours_grid_filter": ("ours_grid", inside["ours_grid"], True)}
    if "calibrated" in values:
        plan.update({"calibrated_controller": ("calibrated", inside["calibrated"], False),
                     "calibrated_filter": ("calibrated", inside["calibrated"], True)})
    if "ours_uncertified" in values:
        plan.update({"ours_uncertified_controller": ("ours_uncertified", inside["ours_uncertified"], False),
                     "ours_uncertified_filter": ("ours_uncertified", inside["ours_uncertified"], True)})
    tests = {}
    for entry, (key, idx, filtered) in plan.items():
        idx = idx[: ev.starts]
        if idx.size == 0:
            tests[entry] = {"exit_rate": None, "starts": 0, "exits": 0}
            continue
        tests[entry] = exit_summary(vehicle_loop(vehicle, values[key], cand[idx], ev, filtered, ev.seed + 1))
        log(f"{entry}: {json.dumps(tests[entry])}")
    metrics["exit_rate"] = {e: tests[e]["exit_rate"] for e in ENTRIES}
    metrics["starts"] = {e: tests[e]["starts"] for e in ENTRIES}
    metrics["closed_loop"] = tests
    t = lap("closed_loop_s", t)

    metrics["figures"] = make_figures(values, vehicle, cfg, out, log)
    lap("figures_s", t)
    metrics["wall_times_s"] = {**times, "total_s": time.perf_counter() - started}
    write_json(out / "metrics.json", metrics)
    log(f"wrote {out / 'metrics.json'} in {metrics['wall_times_s']['total_s']:.0f} s: exit rates "
        f"{json.dumps(metrics['exit_rate'])}")
    return metrics


__all__ = ["run_turtlebot_study", "TurtleBotStudyConfig", "TurtleBotDataConfig", "TurtleBotEvalConfig", "LiftedValue",
           "collect_trajectories", "train_ensemble", "solve_on_grid", "solve_dubins", "fit_neural", "certify_neural",
           "sample_arena_states", "closed_loop", "exit_summary", "set_agreement", "pick_spread", "GridSolve"]
