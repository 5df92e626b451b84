"""Training an ensemble on a dataset: :func:`fit_ensemble` (any Trainer arguments, safe resume) and
:func:`train_ensemble` (configs in, quiet defaults for loops of many small fits, as the studies run)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import lightning.pytorch as pl
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.fabric.utilities.exceptions import MisconfigurationException

from ..config import TrainerConfig, quiet_lightning
from ..data.datamodule import TransitionDataModule
from ..data.dataset import TransitionDataset
from ..errors import ConfigError
from ..trusted_load import CheckpointReadError, check_resumable
from .checkpointing import SafeCheckpointIO
from .config import EnsembleConfig, SplitConfig
from .module import EnsembleModule

# Data-module settings that change which samples each step sees: a resume must keep them.
_SPLIT_KEYS = ("fractions", "seed", "batch_size")


def _plain(value: Any) -> Any:
    """Tuples as lists, so hyper-parameters from a config compare equal to those in a checkpoint."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def check_resume_matches(path: str | Path, model: EnsembleModule, datamodule: TransitionDataModule) -> None:
    """Refuse a resume whose checkpoint was trained with another architecture or data split.

    Loads the checkpoint with ``weights_only=True`` (:func:`robustreach.trusted_load.check_resumable`),
    so a crafted file is refused before Lightning reads it; raises ``CheckpointReadError`` (a ValueError).
    """
    ckpt = check_resumable(path)
    stored = ckpt.get("hyper_parameters") or {}
    if not isinstance(stored, dict):
        raise CheckpointReadError(f"{path}: cannot resume from it: its hyper_parameters are not a dict")
    kind = (ckpt.get("robustreach") or {}).get("kind") if isinstance(ckpt.get("robustreach"), dict) else None
    if kind is not None and kind != "robustreach-ensemble-v1":
        raise CheckpointReadError(f"{path}: cannot resume an ensemble fit from a {kind!r} checkpoint")
    differ = [f"{k}: checkpoint {_plain(stored[k])!r}, now {_plain(v)!r}" for k, v in model.hparams.items()
              if k in stored and k != "system" and _plain(stored[k]) != _plain(v)]
    dm_stored = ckpt.get("datamodule_hyper_parameters") or {}
    if isinstance(dm_stored, dict):
        differ += [f"split {k}: checkpoint {_plain(dm_stored[k])!r}, now {_plain(datamodule.hparams[k])!r}"
                   for k in _SPLIT_KEYS if k in dm_stored and k in datamodule.hparams
                   and _plain(dm_stored[k]) != _plain(datamodule.hparams[k])]
    if differ:
        raise CheckpointReadError(f"{path}: cannot resume: the checkpoint was trained with other settings ("
                                  + "; ".join(differ) + ")")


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
            Unless a ``CheckpointIO`` plugin is given, :class:`SafeCheckpointIO` is added (atomic writes,
            ``weights_only=True`` reads).
        datamodule_kwargs: :class:`TransitionDataModule` arguments when ``data`` is not one already.
        ckpt_path: resume from this Lightning training checkpoint. It is loaded with ``weights_only=True``
            and checked (resumable, same architecture and split) before Lightning sees it, and Lightning
            reads it with ``weights_only=True`` too.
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
    if ckpt_path is not None:
        check_resume_matches(ckpt_path, model, datamodule)
    tkw = dict(trainer_kwargs or {})
    plugins = list(tkw.pop("plugins", None) or [])
    if not any(isinstance(p, CheckpointIO) for p in plugins):
        plugins.append(SafeCheckpointIO())
    try:
        trainer = pl.Trainer(**tkw, plugins=plugins)
    except (MisconfigurationException, ValueError, TypeError) as exc:
        # Lightning's own checks of accelerator, devices, precision, max_epochs...: a config error.
        msg = " ".join(str(exc).split())[:300]
        raise ConfigError(f"invalid trainer settings: {msg}") from None
    trainer.fit(model, datamodule=datamodule, ckpt_path=None if ckpt_path is None else str(ckpt_path),
                weights_only=True)
    return model, trainer


def trainer_arguments(trainer: TrainerConfig | None, max_epochs: int, quiet: bool = True) -> dict[str, Any]:
    """``lightning.pytorch.Trainer`` arguments from a :class:`TrainerConfig`.

    ``None`` gives one CPU device (what the studies always used, so their numbers do not move). ``quiet``
    turns off the logger, progress bar, model summary and Lightning's checkpointing, for loops of many
    small fits; otherwise the config's ``progress_bar`` applies and the caller adds a logger.
    """
    if trainer is None:
        kw: dict[str, Any] = dict(accelerator="cpu", devices=1)
    else:
        kw = dict(accelerator=trainer.accelerator, devices=trainer.devices, strategy=trainer.strategy,
                  num_nodes=trainer.num_nodes, precision=trainer.precision, deterministic=trainer.deterministic,
                  default_root_dir=trainer.default_root_dir)
    progress = False if quiet or trainer is None else trainer.progress_bar
    kw.update(max_epochs=int(max_epochs), enable_progress_bar=progress, enable_model_summary=False)
    if quiet:
        kw.update(logger=False, enable_checkpointing=False)
    return kw


def train_ensemble(data: TransitionDataset | str | Path, ensemble: EnsembleConfig,
                   trainer: TrainerConfig | None = None, seed: int = 0, quiet: bool = True,
                   split: SplitConfig | None = None, callbacks: Sequence[pl.Callback] = (),
                   ckpt_path: str | Path | None = None) -> tuple[EnsembleModule, pl.Trainer]:
    """Fit the ensemble described by ``ensemble`` on ``data``; returns the module (eval mode) and trainer.

    Args:
        data: the transitions (or the path of a saved dataset).
        ensemble: architecture, optimiser and ``max_epochs``; its ``seed`` is replaced by ``seed``.
        trainer: accelerator, devices, strategy, precision... (``None``: one CPU device).
        seed: seeds the member initialisations and, unless ``split`` is given, the split and shuffling.
        quiet: no logger, progress bar, summary or Lightning banners (loops of many small fits).
        split: fractions, batch size and seed of the split (default: 80/20 train/validation, batch
            256, seed ``seed``).
        callbacks: extra Lightning callbacks (e.g. :class:`~robustreach.ensemble.TrainingCheckpoints`).
        ckpt_path: resume from this training checkpoint (see :func:`fit_ensemble`).
    """
    if quiet:
        quiet_lightning()
    split = split or SplitConfig(fractions=[0.8, 0.2, 0.0], batch_size=256, seed=seed)
    kwargs = trainer_arguments(trainer, ensemble.max_epochs, quiet)
    if callbacks:
        kwargs["callbacks"] = list(callbacks)
    module, fitted = fit_ensemble(data, {**ensemble.module_kwargs(), "seed": seed}, kwargs,
                                  {"fractions": split.fractions, "batch_size": split.batch_size,
                                   "seed": split.seed}, ckpt_path=ckpt_path)
    return module.eval(), fitted
