"""DeepReach-style neural value functions of the robust BRT (the solver for dimensions a grid cannot reach).

``fit_value(model, failure, horizon, config)`` trains ``V(x, tau) = l(x) + (tau / T) NN(x, tau)`` on the
HJI-VI residual of the uncertain model (points from the :class:`CollocationData` data module) with a
Lightning Trainer and returns a :class:`NeuralValue`
(one self-contained ``.ckpt``); :func:`certify` raises the safe level until worst-case rollouts of
sampled safe states succeed and reports the scenario bound.

Several GPUs or nodes: pass the Trainer's own arguments through ``trainer_kwargs``, e.g.
``{"strategy": "ddp", "accelerator": "gpu", "devices": 4, "num_nodes": 2}`` (start the processes with
``torchrun`` or a cluster launcher as Lightning documents); each rank draws its own points (seed + rank)
and DDP averages the gradients, so the effective batch is ``devices * num_nodes * batch_points``.
"""
from __future__ import annotations

import importlib

# Lazy exports: loading a checkpoint (``robustreach.neural.value``) must not import Lightning.
_EXPORTS = {
    "fit_value": "fit", "build_module": "fit", "build_data": "fit", "trainer_defaults": "fit",
    "CollocationData": "data",
    "ValueTrainingConfig": "config", "ValueModule": "module",
    "NeuralValue": "value", "FORMAT": "value",
    "NetworkConfig": "networks", "ValueNetwork": "networks",
    "Reference": "validation", "GridReference": "validation", "as_reference": "validation",
    "safe_set_metrics": "validation",
    "zero_level_figure": "validation", "synthetic_robust_model": "synthetic",
}


# Eager: the function ``certify`` shares its module's name, and a lazily imported submodule would
# shadow it as a package attribute.
from .certify import CertificationConfig, CertificationResult, certify, violation_bound  # noqa: E402,F401
from .rollouts import rollout_failures  # noqa: E402,F401


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'robustreach.neural' has no attribute {name!r}")


__all__ = sorted([*_EXPORTS, "certify", "CertificationConfig", "CertificationResult", "rollout_failures",
                  "violation_bound"])
