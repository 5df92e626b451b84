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
