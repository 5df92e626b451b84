"""``fit_value``: train a value network on an uncertain model with a Lightning Trainer, return a NeuralValue."""
from __future__ import annotations

from typing import Any

import lightning as L
import torch

from ..uncertainty.model import UncertainModel
from .config import ValueTrainingConfig
from .module import ValueModule
from .value import NeuralValue, failure_function


def trainer_defaults(config: ValueTrainingConfig, with_reference: bool) -> dict:
    """Trainer arguments for an iteration-based fit (quiet; validation every ``validation_interval`` steps)."""
    kwargs: dict[str, Any] = {"max_steps": config.steps, "logger": False, "enable_checkpointing": False,
                              "enable_progress_bar": False, "enable_model_summary": False,
                              "num_sanity_val_steps": 0}
    if with_reference:
        kwargs.update(val_check_interval=min(config.validation_interval, config.steps), check_val_every_n_epoch=None)
    else:
        kwargs.update(limit_val_batches=0)
    return kwargs


def build_module(model: UncertainModel, failure: Any, horizon: float, config: ValueTrainingConfig,
                 reference: Any = None) -> ValueModule:
    """The module with a seeded initialisation (identical on every rank)."""
    torch.manual_seed(config.seed)
    return ValueModule(model, failure_function(failure), horizon, config, reference)


def fit_value(model: UncertainModel, failure: Any, horizon: float, config: ValueTrainingConfig | None = None,
              reference: Any = None, trainer_kwargs: dict | None = None, ckpt_path: str | None = None,
              system: dict | None = None) -> NeuralValue:
    """Fit ``V(x, tau)`` of the robust BRT of ``{failure < 0}`` over ``[0, horizon]`` for ``model``.

    ``failure``: a :class:`~robustreach.systems.ControlAffineSystem` (its ``failure``) or a callable ``l(x)``.
    ``reference``: optional grid solution (arrays, ``.npz`` path, GridValue) for validation every
    ``config.validation_interval`` steps. ``trainer_kwargs`` override the Trainer's arguments (logger,
    ``strategy="ddp"``, ``devices``, ``accelerator``, callbacks...); ``ckpt_path`` resumes a Lightning
    training checkpoint. The result carries the validation history in ``info["history"]``.
    """
    config = config or ValueTrainingConfig()
    module = build_module(model, failure, horizon, config, reference)
    kwargs = trainer_defaults(config, reference is not None)
    kwargs.update(trainer_kwargs or {})
    trainer = L.Trainer(**kwargs)
    trainer.fit(module, ckpt_path=ckpt_path)
    net = module.net.to("cpu")
    info = {"training": config.to_dict(), "history": module.history, "train_time_s": module.train_time,
            "steps": int(trainer.global_step)}
    return NeuralValue.from_model(net, model, failure, system, config.table_resolution, config.seed, info)
