"""What each ``robustreach`` subcommand does; the parser in :mod:`robustreach.cli` is built from ``REGISTRY``."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .config import LoggerConfig, SystemConfig, TrainerConfig, trainer_kwargs
from .data.rollouts import RolloutConfig
from .data.trajectories import TrajectoryFileConfig
from .ensemble.config import EnsembleConfig, SplitConfig
from .uncertainty.build import BoundsConfig

REGISTRY: dict[str, tuple[str, dict[str, type], dict[str, tuple[Any, Any, str]], Callable]] = {}


def command(name: str, help_text: str, sections: dict[str, type], flags: dict[str, tuple[Any, Any, str]] | None = None):
    """Register a subcommand: its config sections (dataclasses) and plain flags."""
    def register(fn: Callable) -> Callable:
        REGISTRY[name] = (help_text, sections, flags or {}, fn)
        return fn
    return register


def _write_config(path: Path, resolved: dict) -> None:
    path.with_suffix(path.suffix + ".config.json").write_text(json.dumps(resolved, indent=2))


# ----------------------------------------------------------------------------------------------- collect
@command("collect", "Collect a transition dataset: simulated rollouts, or a user's trajectory file.",
         {"system": SystemConfig, "data": RolloutConfig, "trajectories": TrajectoryFileConfig},
         {"out": (str, "results/pendulum/data.npz", "where to write the dataset (.npz)")})
def collect(system: SystemConfig, data: RolloutConfig, trajectories: TrajectoryFileConfig, out: str,
            resolved_config: dict) -> None:
    from .data import collect_rollouts, load_trajectories

    plant = system.build()
    if trajectories.path:
        dataset = load_trajectories(trajectories, plant.domain)
        dataset.meta["system"] = plant.describe()
    else:
        dataset = collect_rollouts(plant, data)
    path = dataset.save(out)
    print(f"wrote {len(dataset)} transitions of {plant.name} to {path}")


# ------------------------------------------------------------------------------------------ fit-ensemble
@command("fit-ensemble", "Train the control-affine ensemble on a dataset and write a Lightning checkpoint.",
         {"model": EnsembleConfig, "split": SplitConfig, "trainer": TrainerConfig, "logger": LoggerConfig},
         {"data": (str, "results/pendulum/data.npz", "dataset written by `collect`"),
          "out": (str, "checkpoints/pendulum/ensemble.ckpt", "checkpoint to write"),
          "resume": (str | None, None, "checkpoint to resume training from")})
def fit_ensemble_command(model: EnsembleConfig, split: SplitConfig, trainer: TrainerConfig, logger: LoggerConfig,
                         data: str, out: str, resume: str | None, resolved_config: dict) -> None:
    from .ensemble import fit_ensemble

    kwargs = trainer_kwargs(trainer, logger, "ensemble")
    kwargs.update(max_epochs=model.max_epochs, enable_checkpointing=False)
    module, fitted = fit_ensemble(data, model.module_kwargs(), kwargs,
                                  {"fractions": split.fractions, "batch_size": split.batch_size, "seed": split.seed},
                                  ckpt_path=resume)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fitted.save_checkpoint(path)
    _write_config(path, resolved_config)
    metrics = {k: float(v) for k, v in fitted.callback_metrics.items()}
    print(f"wrote ensemble checkpoint {path}; final metrics: {json.dumps(metrics)}")


# ---------------------------------------------------------------------------------------------- coverage
@command("coverage", "Report how often the realised model error lies inside the uncertainty bounds.",
         {"system": SystemConfig, "model": BoundsConfig},
         {"data": (str, "results/pendulum/heldout.npz", "held-out dataset")})
def coverage(system: SystemConfig, model: BoundsConfig, data: str, resolved_config: dict) -> None:
    from .data import TransitionDataset
    from .uncertainty import build_uncertain_model, coverage_report

    print(coverage_report(build_uncertain_model(system.build(), model), TransitionDataset.load(data)))


# -------------------------------------------------------------------------------------------- solve-grid
@dataclass
class GridConfig:
    """The grid solve: nodes per dimension, horizon (None: until convergence), saved snapshots, device.

    ``accuracy`` (``low | medium | high | very_high``), when set, picks ``solver.upwind`` and
    ``solver.integrator`` from the preset of that name."""

    shape: list[int] = field(default_factory=lambda: [201, 201])
    accuracy: str | None = None
    horizon: float | None = 0.7
    save_times: int | None = None
    device: str = "cpu"
    progress: bool = True


def _solver_settings_type():
    from .grid.settings import SolverSettings
    return SolverSettings


@command("solve-grid", "Solve the robust reachability problem on a grid and write a value-function .npz.",
         {"system": SystemConfig, "model": BoundsConfig, "grid": GridConfig, "solver": _solver_settings_type()},
         {"out": (str, "results/pendulum/truth_grid.npz", "value-function checkpoint to write (.npz)")})
def solve_grid(system: SystemConfig, model: BoundsConfig, grid: GridConfig, solver, out: str,
               resolved_config: dict) -> None:
    from .grid import Grid, GridValue, solve_brt
    from .uncertainty import build_uncertain_model

    plant = system.build()
    uncertain = build_uncertain_model(plant, model)
    g = Grid.from_domain(plant.domain, grid.shape)
    if grid.accuracy:
        from .grid.settings import PRESETS
        if grid.accuracy not in PRESETS:
            raise ValueError(f"grid.accuracy: unknown preset {grid.accuracy!r}; known: {list(PRESETS)}")
        solver = solver.replace(**PRESETS[grid.accuracy])
    solution = solve_brt(uncertain, plant.failure, g, solver, grid.horizon, save_times=grid.save_times,
                         device=grid.device, progress=grid.progress)
    value = GridValue.from_solution(solution, g, plant.describe(), plant.controls, plant.domain, resolved_config)
    path = value.save(out)
    stop = "converged" if solution.converged else ("did not converge" if solution.converged is False else "horizon reached")
    print(f"{uncertain.name}: {solution.steps} steps to time-to-go {solution.stop_time:.3f} s ({stop}), "
          f"{solution.wall_time:.2f} s; safe share {(solution.value > 0).float().mean():.1%}; wrote {path}")


# --------------------------------------------------------------------------------------------- fit-value
def _value_config_type():
    from .neural.config import ValueTrainingConfig
    return ValueTrainingConfig


@command("fit-value", "Train the DeepReach-style neural value function and write a .ckpt checkpoint.",
         {"system": SystemConfig, "model": BoundsConfig, "value": _value_config_type(), "trainer": TrainerConfig,
          "logger": LoggerConfig},
         {"horizon": (float, 0.7, "time horizon [s]"),
          "reference": (str | None, None, "grid .npz of the same problem, for validation metrics"),
          "out": (str, "results/pendulum/robust_neural.ckpt", "value-function checkpoint to write"),
          "resume": (str | None, None, "Lightning training checkpoint to resume from"),
          "certify": (int, 0, "after training, certify with this many sampled safe states (0: skip)")})
def fit_value_command(system: SystemConfig, model: BoundsConfig, value, trainer: TrainerConfig,
                      logger: LoggerConfig, horizon: float, reference: str | None, out: str, resume: str | None,
                      certify: int, resolved_config: dict) -> None:
    from .neural.fit import fit_value
    from .uncertainty import build_uncertain_model

    plant = system.build()
    uncertain = build_uncertain_model(plant, model)
    kwargs = trainer_kwargs(trainer, logger, "value")
    # The step-driven loader never ends an epoch, so training checkpoints are written every N steps
    # (into trainer.default_root_dir/checkpoints); `--resume` takes one of them.
    from lightning.pytorch.callbacks import ModelCheckpoint
    every = max(1, min(value.validation_interval, value.steps))
    kwargs.update(enable_checkpointing=True, callbacks=[ModelCheckpoint(
        dirpath=Path(trainer.default_root_dir) / "checkpoints", every_n_train_steps=every, save_last=True)])
    neural = fit_value(uncertain, plant, horizon, value, reference=reference, trainer_kwargs=kwargs,
                       ckpt_path=resume, system=plant.describe())
    if certify:
        from .neural.certify import CertificationConfig, certify as certify_value
        result = certify_value(neural, plant=plant if model.kind != "truth" else None,
                               config=CertificationConfig(samples=certify, tune_samples=certify))
        neural.level = result.delta
        print(result)
    neural.info["config"] = resolved_config
    path = neural.save(out)
    history = neural.info.get("history") or []
    print(f"wrote {path}" + (f"; last validation: {history[-1]}" if history else ""))


# --------------------------------------------------------------------------------------------- reproduce
def _pendulum_study_type():
    from .experiments.pendulum import PendulumStudyConfig
    return PendulumStudyConfig


@command("reproduce pendulum", "Reproduce the paper's pendulum study: safe sets, baselines, ablation over M.",
         {"study": _pendulum_study_type()},
         {"out": (str, "results/pendulum", "output directory"),
          "quick": (bool, False, "reduced run: coarser grid, M in {100, 300, 1000}, one seed")})
def reproduce_pendulum(study, out: str, quick: bool, resolved_config: dict) -> None:
    from .experiments.pendulum import run_pendulum_study

    run_pendulum_study(study.quick() if quick else study, out)


def _turtlebot_study_type():
    from .experiments.turtlebot import TurtleBotStudyConfig
    return TurtleBotStudyConfig


@command("reproduce turtlebot", "Reproduce the paper's TurtleBot study on the simulated payload vehicle.",
         {"study": _turtlebot_study_type()},
         {"out": (str, "results/turtlebot", "output directory"),
          "quick": (bool, False, "reduced run: smaller nets, fewer steps, coarser grids")})
def reproduce_turtlebot(study, out: str, quick: bool, resolved_config: dict) -> None:
    from .experiments.turtlebot import run_turtlebot_study

    run_turtlebot_study(study.quick() if quick else study, out)
