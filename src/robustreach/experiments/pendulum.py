"""The paper's pendulum study: ground truth, ours, the three baselines, the neural solver, the ablation over M."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..config import SystemConfig, TrainerConfig
from ..runtime import quiet_lightning
from ..data import RolloutConfig, collect_rollouts
from ..ensemble.config import EnsembleConfig
from ..evaluate.metrics import compare_sets, iou
from ..evaluate.rollouts import rollout
from ..filter import SafetyFilter, TimeVaryingSafetyController
from ..files import save_figure, write_json
from ..grid import Grid, GridValue
from ..neural.config import ValueTrainingConfig
from ..systems import ControlAffineSystem
from ..uncertainty import BoundsConfig, build_uncertain_model, coverage_report
from ..uncertainty.coverage import coverage_table
from ..uncertainty.model import UncertainModel
from .common import device_arguments, plain_config, solve_on_grid, starts_inside

METHODS = ("ours", "mean", "conformal", "partial", "calibrated")
LABELS = {"truth": "ground truth", "ours": "ours", "mean": "B1 mean dynamics", "conformal": "B2 conformal",
          "partial": "B3 partial game", "calibrated": "calibrated (split conformal on the spread)",
          "ours_neural": "ours (neural)"}
CLOSED_LOOP = ("ours", "mean", "calibrated")  # the ablation's closed-loop rows
COVERED = ("ours", "calibrated", "conformal")  # the ablation's rows with held-out coverage
IN_DISTRIBUTION = "rollouts like training (in distribution)"


def pendulum_value() -> ValueTrainingConfig:
    """The pendulum's neural recipe: 500 steps with the network's own rollout outcomes as targets.

    Measured (``scripts/bench_neural.py``, one thread, quiet, against the 201^2 grid): IoU 0.992 in 19.7 s of
    fitting (seeds 1 / 2: 0.989 / 0.989), where the residual alone reached 0.962 after 500 steps and 0.985 after
    1,200 (30.6 s) in the same sitting. The fields are tabulated first (the table the checkpoint stores), so
    the ensemble is evaluated on its 201^2 nodes only. ``compile="auto"`` runs these 500 steps eagerly: 35.1 s
    of fitting against 34.0 s compiled with a warm inductor cache and 64.2 s with a cold one (session 26, IoU
    0.9893 / 0.9905 / 0.9905), since compiling costs more than 500 steps save (``COMPILE_STEPS_FROM``).
    """
    return ValueTrainingConfig(steps=500, compile="auto", fields_from_table=True, rollout_weight=2.0,
                               rollout_every=100)


@dataclass
class PendulumStudyConfig:
    """Everything the pendulum reproduction runs (defaults: the paper's setting).

    Args:
        system: the plant (the authors' constants by default).
        train_samples: M, the ensemble's training samples; a further quarter of M is collected for validation.
        collection: how rollouts are collected (``num_samples`` is set from ``train_samples``).
        ensemble: the 5-member control-affine ensemble.
        alpha, gamma: bound multiples of the ensemble std.
        horizon: seconds.
        grid_shape: grid of every grid solve (ground truth included).
        accuracy: grid solver preset (``very_high`` = WENO5 + TVD-RK3).
        conformal_samples, coverage: baseline 2's calibration states and level.
        calibration_samples, calibration_level: the calibrated bounds' held-out rollout samples (drawn
            like the training data, another seed) and level ``1 - epsilon``.
        neural: also solve ours with the neural solver.
        value: the neural solver's training config.
        ablation_sizes, ablation_seeds: the ablation over M (each size trained with every seed).
        seed: the main run's seed.
        snapshots: ``V(., tau)`` snapshots kept per grid solve, for the time-varying safety controller of
            the closed-loop check (0: the stationary ``grad V(x, T)``).
        trainer: how Lightning trains the ensembles and the value network (accelerator, devices,
            strategy; default: one CPU device, the setting of the recorded results).
    """

    system: SystemConfig = field(default_factory=SystemConfig)
    train_samples: int = 300
    collection: RolloutConfig = field(default_factory=RolloutConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    alpha: float = 3.0
    gamma: float = 3.0
    horizon: float = 0.7
    grid_shape: list[int] = field(default_factory=lambda: [201, 201])
    accuracy: str = "very_high"
    conformal_samples: int = 5000
    coverage: float = 0.95
    calibration_samples: int = 5000
    calibration_level: float = 0.99
    neural: bool = True
    value: ValueTrainingConfig = field(default_factory=pendulum_value)
    ablation_sizes: list[int] = field(default_factory=lambda: [100, 200, 300, 500, 1000, 2000])
    ablation_seeds: int = 3
    seed: int = 0
    trainer: TrainerConfig | None = None
    snapshots: int = 71

    def quick(self) -> "PendulumStudyConfig":
        """The reduced run (`--quick`): coarser grid, fewer M, one seed, a short neural fit."""
        return replace(self, grid_shape=[101, 101], ablation_sizes=[100, 300, 1000], ablation_seeds=1,
                       value=replace(self.value, steps=min(self.value.steps, 1000), batch_points=4096,
                                     pool_size=100_000, table_resolution=101, validation_interval=500))


def train_ensemble(system: ControlAffineSystem, cfg: PendulumStudyConfig, samples: int, seed: int):
    """Collect ``samples`` training (+25% validation) transitions and fit the ensemble, quietly."""
    from ..ensemble.train import train_ensemble as fit

    collection = replace(cfg.collection, num_samples=int(round(samples * 1.25)), seed=seed)
    data = collect_rollouts(system, collection)
    module, _ = fit(data, cfg.ensemble, cfg.trainer, seed=seed)
    return module, data


def method_model(system: ControlAffineSystem, kind: str, ensemble, cfg: PendulumStudyConfig, seed: int,
                 training=None) -> UncertainModel:
    """The uncertain model of one method; ``calibrated`` draws its own held-out calibration rollouts."""
    if kind == "calibrated":
        from ..uncertainty.calibrated import calibrated_bounds

        calibration = collect_rollouts(system, replace(cfg.collection, num_samples=cfg.calibration_samples,
                                                       seed=seed + 20_000))
        return calibrated_bounds(ensemble, system, calibration, cfg.calibration_level, training=training,
                                 description=f"{cfg.calibration_samples} rollout samples, seed {seed + 20_000}")
    bounds = BoundsConfig(kind=kind, ensemble=None, alpha=cfg.alpha, gamma=cfg.gamma, coverage=cfg.coverage,
                          calibration_samples=cfg.conformal_samples, seed=seed)
    return build_uncertain_model(system, bounds, ensemble)


def grid_value(model: UncertainModel, system: ControlAffineSystem, grid: Grid, cfg: PendulumStudyConfig,
               progress: bool = False) -> GridValue:
    """The grid value function (``V(x, 0)`` and the model's fields) for one uncertain model, with the
    convergence check over the last 20% of the horizon in its config."""
    return solve_on_grid(model, system.failure, grid, system.describe(), cfg.accuracy, cfg.horizon, 0.8,
                         {"bounds": model.name, "horizon": cfg.horizon},
                         snapshots=cfg.snapshots).value


def closed_loop_failures(value: GridValue, system: ControlAffineSystem, cfg: PendulumStudyConfig,
                         starts: int = 2000, seed: int = 0) -> dict:
    """The true plant under the method's own finite-horizon safety controller ``u*(x, t)`` (from
    ``grad V(x, T - t)``, the controller the BRT's promise is about) from ``starts`` states inside its set."""
    safe = value.value_grid > 0
    if not safe.any():
        return {"starts": 0, "failures": 0, "failure_rate": None}
    x = starts_inside(value, system.domain.sample(50 * starts, torch.Generator().manual_seed(seed)), starts)
    controller = TimeVaryingSafetyController(value) if value.times is not None else SafetyFilter(value)
    result = rollout(system, controller, x, dt=0.005, horizon=cfg.horizon, integrator="rk4")
    return {"starts": int(len(x)), "failures": int(result.failed.sum()), "failure_rate": result.failure_rate,
            "controller": "time-varying" if value.times is not None else "stationary"}


def set_metrics(value: np.ndarray, truth_safe: np.ndarray) -> dict:
    """:func:`~robustreach.evaluate.metrics.compare_sets` of ``{value > 0}`` against the ground truth."""
    return compare_sets(value > 0, truth_safe).to_dict()


def heldout_rollouts(system: ControlAffineSystem, cfg: PendulumStudyConfig, seed: int):
    """5,000 held-out transitions drawn like the training data (seed ``seed + 10_000``)."""
    return collect_rollouts(system, replace(cfg.collection, num_samples=5000, seed=seed + 10_000))


def ablation_row(system: ControlAffineSystem, grid: Grid, truth_safe: np.ndarray, cfg: PendulumStudyConfig,
                 samples: int, seed: int, trained=None) -> dict:
    """One (M, seed) row of the ablation: every method's set against the ground truth, held-out coverage
    (with Clopper-Pearson intervals) of the bounds in ``COVERED``, the calibration record's multipliers and
    closed-loop failures from 500 starts for ``CLOSED_LOOP``. ``trained``: ``(ensemble, data)`` to reuse."""
    ens, data = trained if trained is not None else train_ensemble(system, cfg, samples, seed)
    heldout = heldout_rollouts(system, cfg, seed)
    row: dict = {"M": samples, "seed": seed}
    for kind in METHODS:
        model = method_model(system, kind, ens, cfg, seed, training=data)
        solved = grid_value(model, system, grid, cfg)
        row[kind] = set_metrics(solved.value_grid, truth_safe)
        if kind in COVERED:
            row[kind]["coverage"] = coverage_report(model, heldout).to_dict()
        if "calibration" in model.info:
            row[kind]["calibration"] = {k: model.info["calibration"][k] for k in ("kappa", "floor", "samples")}
        if kind in CLOSED_LOOP:
            row[kind]["closed_loop"] = closed_loop_failures(solved, system, cfg, starts=500, seed=seed)
    return row


def run_pendulum_study(cfg: PendulumStudyConfig, out: str | Path, log=print) -> dict:
    """Run the study; write ``metrics.json``, ``safe_sets.png``, ``ablation.png``, the main run's grid
    values (``truth_grid.npz``, ``<method>_grid.npz``) and ``robust_neural.ckpt`` into ``out``."""
    from ..evaluate.plots import plot_ablation, plot_safe_sets

    quiet_lightning()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    system = cfg.system.build()
    grid = Grid.from_domain(system.domain, cfg.grid_shape)
    truth = build_uncertain_model(system, BoundsConfig(kind="truth"))
    truth_value = grid_value(truth, system, grid, cfg)
    truth_value.save(out / "truth_grid.npz")
    values = {"truth": truth_value.value_grid}
    truth_safe = values["truth"] > 0
    log(f"ground truth: {truth_safe.mean():.1%} of the grid is safe")

    ensemble, data = train_ensemble(system, cfg, cfg.train_samples, cfg.seed)
    metrics: dict = {"config": plain_config(cfg), "methods": {}}
    solved_values: dict[str, GridValue] = {}
    heldout = heldout_rollouts(system, cfg, cfg.seed)
    # Off the training distribution: long rollouts from near upright (coverage is promised only on the
    # calibration distribution; this shows what happens off it).
    off = collect_rollouts(system, replace(cfg.collection, num_samples=5000, seed=cfg.seed + 30_000, max_steps=300,
                                           start_box_lo=[-0.3, -1.0], start_box_hi=[0.3, 1.0]))
    models: dict[str, UncertainModel] = {}
    for kind in METHODS:
        model = models[kind] = method_model(system, kind, ensemble, cfg, cfg.seed, training=data)
        solved = grid_value(model, system, grid, cfg)
        solved.save(out / f"{kind}_grid.npz")
        solved_values[kind] = solved
        values[kind] = solved.value_grid
        metrics["methods"][kind] = set_metrics(values[kind], truth_safe)
        metrics["methods"][kind]["bounds_coverage"] = coverage_report(model, heldout).per_component
        if "calibration" in model.info:
            metrics["methods"][kind]["calibration"] = model.info["calibration"]
        metrics["methods"][kind]["closed_loop"] = closed_loop_failures(solved, system, cfg, seed=cfg.seed)
        log(f"{LABELS[kind]:>20}: {json.dumps(metrics['methods'][kind])}")
    metrics["coverage"] = coverage_table(models, {IN_DISTRIBUTION: heldout,
                                                  "long rollouts from near upright (off distribution)": off})
    if cfg.neural:
        from ..neural.fit import fit_value
        model = method_model(system, "ours", ensemble, cfg, cfg.seed)
        neural = fit_value(model, system, cfg.horizon, cfg.value, reference=solved_values["ours"],
                           trainer_kwargs=device_arguments(cfg.trainer), system=system.describe())
        neural.save(out / "robust_neural.ckpt")
        points = grid.points()
        values["ours_neural"] = neural.value(points).detach().numpy().reshape(grid.shape)
        m = set_metrics(values["ours_neural"], truth_safe)
        m["iou_vs_grid"] = iou(values["ours_neural"] > 0, values["ours"] > 0)
        m["train_time_s"] = neural.info.get("train_time_s")
        metrics["methods"]["ours_neural"] = m
        log(f"{LABELS['ours_neural']:>20}: {json.dumps(m)}")
    fig = plot_safe_sets(grid.axes_np(), {LABELS[k]: v for k, v in values.items() if k != "truth"},
                         truth=values["truth"], names=system.domain.names,
                         title=f"Pendulum safe sets, M = {cfg.train_samples}, {cfg.horizon} s")
    save_figure(fig, out / "safe_sets.png", dpi=150, bbox_inches="tight")

    rows = []
    for samples in cfg.ablation_sizes:
        for seed in range(cfg.ablation_seeds):
            if samples == cfg.train_samples and seed == cfg.seed:
                row = {"M": samples, "seed": seed}
                for kind in METHODS:  # the main run is this row: reuse it
                    row[kind] = {k: metrics["methods"][kind][k] for k in ("recovered", "false_safe", "contained",
                                                                           "safe_share", "closed_loop")}
                    if kind in COVERED:
                        row[kind]["coverage"] = metrics["coverage"][IN_DISTRIBUTION]["models"][kind]
                    if "calibration" in metrics["methods"][kind]:
                        row[kind]["calibration"] = {k: metrics["methods"][kind]["calibration"][k]
                                                    for k in ("kappa", "floor", "samples")}
            else:
                row = ablation_row(system, grid, truth_safe, cfg, samples, seed)
            rows.append(row)
            log(f"ablation M={samples} seed={seed}: " + ", ".join(
                f"{k} {row[k]['recovered']:.3f}/{row[k]['false_safe']:.3f}" for k in METHODS))
    metrics["ablation"] = rows
    fig = plot_ablation(rows, METHODS, LABELS)
    save_figure(fig, out / "ablation.png", dpi=150, bbox_inches="tight")
    metrics["wall_time_s"] = time.perf_counter() - started
    write_json(out / "metrics.json", metrics)
    log(f"wrote {out / 'metrics.json'} in {metrics['wall_time_s']:.0f} s")
    return metrics
