"""``robustreach fit-ensemble``: train the control-affine ensemble."""
from __future__ import annotations

import json
from pathlib import Path

from ..config import LoggerConfig, TrainerConfig, trainer_kwargs
from ..ensemble.config import EnsembleConfig, SplitConfig
from .registry import command, write_config


@command("fit-ensemble", "Train the control-affine ensemble on a dataset and write a Lightning checkpoint.",
         {"model": EnsembleConfig, "split": SplitConfig, "trainer": TrainerConfig, "logger": LoggerConfig},
         {"data": (str, "results/pendulum/data.npz", "dataset written by `collect`"),
          "out": (str, "checkpoints/pendulum/ensemble.ckpt", "checkpoint to write"),
          "resume": (str | None, None, "checkpoint to resume training from")})
def fit_ensemble_command(model: EnsembleConfig, split: SplitConfig, trainer: TrainerConfig, logger: LoggerConfig,
                         data: str, out: str, resume: str | None, resolved_config: dict) -> None:
    from ..ensemble import fit_ensemble

    kwargs = trainer_kwargs(trainer, logger, "ensemble")
    kwargs.update(max_epochs=model.max_epochs, enable_checkpointing=False)
    module, fitted = fit_ensemble(data, model.module_kwargs(), kwargs,
                                  {"fractions": split.fractions, "batch_size": split.batch_size, "seed": split.seed},
                                  ckpt_path=resume)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fitted.save_checkpoint(path)
    write_config(path, resolved_config)
    metrics = {k: float(v) for k, v in fitted.callback_metrics.items()}
    print(f"wrote ensemble checkpoint {path}; final metrics: {json.dumps(metrics)}")
