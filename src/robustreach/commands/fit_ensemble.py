"""``robustreach fit-ensemble``: train the control-affine ensemble, resumably.

Training checkpoints go to ``<out>_training/`` (``last.ckpt`` and kept ``epoch-NNNN.ckpt``); SIGINT
finishes the epoch in progress, saves ``last.ckpt`` and exits with status 130; ``--resume last`` (or a
checkpoint's path) continues from the epoch it reached, and ends with the same final checkpoint as an
uninterrupted run.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from ..config import LoggerConfig, TrainerConfig, trainer_kwargs
from ..ensemble.config import CheckpointConfig, EnsembleConfig, SplitConfig
from ..errors import UserError
from ..files import write_json
from .registry import command

DEFAULT_OUT = "results/ensemble/ensemble.ckpt"  # never inside checkpoints/: shipped files stay untouched


def _check_writable(folder: Path, what: str) -> None:
    """Fail before the work starts when ``folder`` cannot take a file."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserError(f"{what} folder {folder} is not writable ({exc.strerror or exc})") from None


def training_dir(out: Path, checkpoints: CheckpointConfig) -> Path:
    """Where the training checkpoints of a fit writing ``out`` go."""
    return Path(checkpoints.dir) if checkpoints.dir else out.parent / f"{out.stem}_training"


@command("fit-ensemble", "Train the control-affine ensemble on a dataset and write a Lightning checkpoint.",
         {"model": EnsembleConfig, "split": SplitConfig, "trainer": TrainerConfig, "logger": LoggerConfig,
          "checkpoints": CheckpointConfig},
         {"data": (str, "results/pendulum/data.npz", "dataset written by `collect`"),
          "out": (str, DEFAULT_OUT, "checkpoint to write"),
          "resume": (str | None, None, "training checkpoint to resume from, or `last` (<out>_training/last.ckpt)"),
          "overwrite": (bool, False, "replace an existing --out")})
def fit_ensemble_command(model: EnsembleConfig, split: SplitConfig, trainer: TrainerConfig, logger: LoggerConfig,
                         checkpoints: CheckpointConfig, data: str, out: str, resume: str | None,
                         overwrite: bool, resolved_config: dict) -> None:
    from ..data.dataset import TransitionDataset
    from ..ensemble import TrainingCheckpoints, fit_ensemble

    path = Path(out)
    if path.is_dir():
        raise UserError(f"--out {path} is a folder; give the checkpoint's file name")
    if path.exists() and not overwrite:
        raise UserError(f"--out {path} exists; pass --overwrite to replace it, or choose another --out")
    ckpt_dir = training_dir(path, checkpoints)
    _check_writable(path.parent, "--out")
    _check_writable(ckpt_dir, "training checkpoint")
    if resume == "last":
        resume = str(ckpt_dir / TrainingCheckpoints.LAST)
        if not Path(resume).is_file():
            raise UserError(f"--resume last: no {resume} (no training checkpoint of this --out was saved)")
    dataset = TransitionDataset.load(data)  # one clear DataError before Lightning starts
    saver = TrainingCheckpoints(ckpt_dir, checkpoints.every_n_epochs, checkpoints.last_every_n_epochs)
    kwargs = trainer_kwargs(trainer, logger, "ensemble")
    kwargs.update(max_epochs=model.max_epochs, enable_checkpointing=False, callbacks=[saver])
    _, fitted = fit_ensemble(dataset, model.module_kwargs(), kwargs,
                             {"fractions": split.fractions, "batch_size": split.batch_size, "seed": split.seed},
                             ckpt_path=resume)
    if saver.interrupted:
        print(f"interrupted after epoch {fitted.current_epoch}: training checkpoint {saver.last_path}; "
              f"continue with `--resume last` (or --resume {saver.last_path})")
        raise SystemExit(130)
    fitted.save_checkpoint(path, weights_only=False)  # the full training state, atomically (SafeCheckpointIO)
    write_json(path.with_suffix(path.suffix + ".config.json"), resolved_config)
    metrics = {k: float(v) for k, v in fitted.callback_metrics.items()}
    print(f"wrote ensemble checkpoint {path} after {fitted.current_epoch} epochs; final metrics: {json.dumps(metrics)}")
