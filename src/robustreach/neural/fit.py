"""``fit_value``: train a value network on an uncertain model with a Lightning Trainer, return a NeuralValue."""
from __future__ import annotations

from typing import Any, Callable

import lightning as L
import torch
from lightning.pytorch.callbacks import Timer
from torch import Tensor

from ..systems.edges import EdgeFoldedFailure
from ..uncertainty.model import UncertainModel
from .config import ValueTrainingConfig
from .data import CollocationData
from .fields import table_unsuitable, tabulated_for_training
from .module import ValueModule
from .value import NeuralValue, failure_function, failure_owner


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


EXTRAPOLATE_CAVEAT = ("edges=extrapolate: leaving the domain through a non-periodic edge is not counted as "
                      "failure; the safe set may be optimistic near the edges")


def solved_failure(failure: Any, model: UncertainModel, config: ValueTrainingConfig) -> Callable[[Tensor], Tensor]:
    """The failure function the network fits: ``failure`` (a system or a callable) with the domain's
    conservative edge margin folded in (``config.edges == "conservative"``), its scale ``max l`` over a
    seeded sample of the domain."""
    fn = failure_function(failure)
    if config.edges != "conservative" or isinstance(fn, EdgeFoldedFailure):
        return fn
    owner = failure_owner(failure)
    return EdgeFoldedFailure.of_domain(fn, model.domain, seed=config.seed, band=config.edge_band,
                                       smooth=config.edge_smooth,
                                       failure_np=owner.failure_np if owner is not None else None,
                                       parts=owner.failure_parts if owner is not None else None,
                                       parts_np=owner.failure_parts_np if owner is not None else None)


def build_module(model: UncertainModel, failure: Any, horizon: float, config: ValueTrainingConfig,
                 reference: Any = None) -> ValueModule:
    """The module with a seeded initialisation (identical on every rank), on the failure function with the
    config's edges (:func:`solved_failure`)."""
    torch.manual_seed(config.seed)
    return ValueModule(model, solved_failure(failure, model, config), horizon, config, reference)


def build_data(model: UncertainModel, failure: Any, config: ValueTrainingConfig) -> CollocationData:
    """The collocation data module (each rank seeds its own points in ``setup``), on the failure function
    with the config's edges (:func:`solved_failure`)."""
    return CollocationData(model, solved_failure(failure, model, config), config)


def with_timer(kwargs: dict) -> dict:
    """``kwargs`` with Lightning's ``Timer`` among the callbacks (the clock of ``train_time_s``; its
    elapsed time is saved in training checkpoints, so a resumed fit goes on counting)."""
    callbacks = list(kwargs.get("callbacks") or [])
    if not any(isinstance(c, Timer) for c in callbacks):
        callbacks.append(Timer(interval="step", verbose=False))
    return {**kwargs, "callbacks": callbacks}


def _last_unvalidated(module: ValueModule, step: int) -> bool:
    """No validation row at ``step`` yet, or only one on a subsample (a fit stopped before its ``steps``)."""
    if not module.history or module.history[-1]["step"] != step:
        return True
    first = next(iter(module.references.values()))
    return module.history[-1].get("points", first.points().shape[0]) < first.points().shape[0]


def fit_value(model: UncertainModel, failure: Any, horizon: float, config: ValueTrainingConfig | None = None,
              reference: Any = None, trainer_kwargs: dict | None = None, ckpt_path: str | None = None,
              system: dict | None = None) -> NeuralValue:
    """Fit ``V(x, tau)`` of the robust BRT of ``{failure < 0}`` over ``[0, horizon]`` for ``model``.

    ``failure``: a :class:`~robustreach.systems.ControlAffineSystem` (its ``failure``) or a callable ``l(x)``.
    ``reference``: optional reference for validation every ``config.validation_interval`` steps and at
    the last step: a ValueFunction (e.g. a grid solve from ``robustreach.checkpoints.load_value``), a
    :class:`~robustreach.neural.validation.Reference`, ``(solution, grid)``, or a dict of named ones.
    ``trainer_kwargs`` override the Trainer's arguments (logger, ``strategy="ddp"``, ``devices``,
    ``accelerator``, callbacks...); ``ckpt_path`` resumes a Lightning training checkpoint, which the
    caller must have checked (:func:`robustreach.trusted_load.check_resumable`): it is read with
    ``weights_only=True``. The result carries the validation history in ``info["history"]``.
    """
    config = config or ValueTrainingConfig()
    source = model
    if config.fields_from_table:
        model = tabulated_for_training(model, config.table_resolution, config.seed)
    solved = solved_failure(failure, model, config)  # the failure function with the edges, if folded in
    module = build_module(model, solved, horizon, config, reference)
    data = build_data(model, solved, config)
    kwargs = with_timer({**trainer_defaults(config, reference is not None), **(trainer_kwargs or {})})
    trainer = L.Trainer(**kwargs)
    fit_kwargs = {"ckpt_path": ckpt_path, "weights_only": True} if ckpt_path else {}
    trainer.fit(module, datamodule=data, **fit_kwargs)
    if reference is not None and _last_unvalidated(module, trainer.global_step):
        trainer.validate(module, datamodule=data, verbose=False)  # the last step is always validated on every state
    net = module.net.to("cpu")
    info = {"training": config.to_dict(), "history": module.history, "train_time_s": module.train_time,
            "steps": int(trainer.global_step), "edges": config.edges}
    if config.edges == "extrapolate":
        info["caveats"] = [EXTRAPOLATE_CAVEAT]
    if config.hold > 0:
        info["sample_and_hold"] = {"dt": config.hold, "holds": horizon / config.hold,
                                   "controls_per_axis": config.hold_controls, "substeps": config.hold_substeps,
                                   "meaning": "V(x, k dt) estimates the discrete-time robust value over k holds"}
    edges = solved.describe() if isinstance(solved, EdgeFoldedFailure) else None
    # The checkpoint keeps the table trained on, unless one table is too coarse and the ensemble itself can be
    # kept (above 4 field dims): then the stored fields are the ensemble's, as certification and filters use.
    kept = source if source.origin and table_unsuitable(source, config.table_resolution) else model
    return NeuralValue.from_model(net, kept, failure, system, config.table_resolution, config.seed, info, edges)
