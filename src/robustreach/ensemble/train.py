"""One call that trains an ensemble on a dataset: what the ``fit-ensemble`` command needs."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from ..data.datamodule import TransitionDataModule
from ..data.dataset import TransitionDataset
from .module import EnsembleModule


def fit_ensemble(data: TransitionDataset | TransitionDataModule | str | Path,
                 module_kwargs: dict[str, Any] | None = None, trainer_kwargs: dict[str, Any] | None = None,
                 datamodule_kwargs: dict[str, Any] | None = None,
                 ckpt_path: str | Path | None = None) -> tuple[EnsembleModule, pl.Trainer]:
    """Train an :class:`EnsembleModule` on ``data`` and return it with its trainer.

    Args:
        data: a dataset, its path, or a ready :class:`TransitionDataModule`.
        module_kwargs: :class:`EnsembleModule` arguments; ``state_dim``, ``control_dim`` and ``system``
            default to the data's.
        trainer_kwargs: ``lightning.pytorch.Trainer`` arguments (loggers, callbacks, ``max_epochs``...).
        datamodule_kwargs: :class:`TransitionDataModule` arguments when ``data`` is not one already.
        ckpt_path: resume from this checkpoint.
    """
    if isinstance(data, TransitionDataModule):
        if datamodule_kwargs:
            raise ValueError("datamodule_kwargs given together with a ready TransitionDataModule")
        datamodule = data
    else:
        datamodule = TransitionDataModule(data, **(datamodule_kwargs or {}))
    dataset = datamodule.dataset
    kwargs = {"state_dim": dataset.state_dim, "control_dim": dataset.control_dim,
              "system": dataset.meta.get("system")}
    kwargs.update(module_kwargs or {})
    model = EnsembleModule(**kwargs)
    trainer = pl.Trainer(**(trainer_kwargs or {}))
    trainer.fit(model, datamodule=datamodule, ckpt_path=None if ckpt_path is None else str(ckpt_path))
    return model, trainer
