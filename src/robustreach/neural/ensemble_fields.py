"""A neural checkpoint's fields as the ensemble itself: its weights and bounds, not a table.

A table over the state dims the fields depend on is capped at 2,000,000 nodes (:mod:`.fields`): 11 nodes a
dim at 6-D, too coarse for a filter's ``u*`` or a hold's next state. A learned model that
:func:`~robustreach.uncertainty.build_uncertain_model` made from an ensemble (bounds ``ours``, ``mean`` or
``partial``) carries its ``origin``; :class:`EnsembleFields` stores the ensemble's hyper-parameters and
``state_dict``, the bounds config and the system's description, and rebuilds the very same model on load,
with robustreach's own code only (the checkpoint stays self-contained and ``weights_only``-loadable). Its
size is the ensemble's (about 4 MB for 5 members of 3 x 256), whatever the dimension.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..ensemble.numpy_mirror import NumpyEnsemble
from ..uncertainty.model import ModelFields, UncertainModel

# Batches up to this size take the numpy mirror; torch wins from about 64 states (measured on the 6-D
# double pendulum: 260 against 670 us at 1 state, 1.1 against 1.7 ms at 16, 6.4 against 4.1 ms at 64).
NUMPY_MAX_STATES = 16
NumpyFields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class EnsembleFields:
    """The fields of an ensemble's uncertain model, evaluated by the ensemble on every query."""

    kind = "ensemble"

    def __init__(self, hparams: dict, state_dict: dict[str, Tensor], bounds: dict, system: dict) -> None:
        from ..ensemble.module import ensemble_from_payload
        from ..systems import rebuild_system
        from ..uncertainty import BoundsConfig, build_uncertain_model

        self.hparams, self.state_dict, self.bounds, self.system = dict(hparams), dict(state_dict), dict(bounds), system
        ensemble = ensemble_from_payload(self.hparams, self.state_dict, "the neural checkpoint's ensemble")
        plant, cfg = rebuild_system(system), BoundsConfig(**{**self.bounds, "ensemble": None})
        self.model: UncertainModel = build_uncertain_model(plant, cfg, ensemble)
        # The same builders on the ensemble's numpy mirror: the filter's few-state queries skip torch.
        mirror = NumpyEnsemble.from_module(ensemble)
        self.numpy_model = None if mirror is None else build_uncertain_model(plant, cfg, mirror)
        self.state_dim, self.control_dim = self.model.state_dim, self.model.control_dim

    @classmethod
    def from_model(cls, model: UncertainModel) -> "EnsembleFields":
        """The store of a model that carries its ``origin``; a ``ValueError`` for any other."""
        origin = model.origin
        if not origin:
            raise ValueError(f"model {model.name!r} has no ensemble origin to store (only bounds built from an "
                             "ensemble alone do: ours, mean, partial)")
        ens = origin["ensemble"]
        state = {k: v.detach().cpu().clone() for k, v in ens.state_dict().items()}
        return cls(_plain(dict(ens.hparams)), state, origin["bounds"], origin["system"])

    def fields(self, x: Tensor) -> ModelFields:
        return self.model.fields(torch.as_tensor(x, dtype=torch.float32))

    def fields_np(self, x: np.ndarray) -> NumpyFields:
        """Float64 fields at ``x`` ``(B, n)``: up to :data:`NUMPY_MAX_STATES` states through the ensemble's
        numpy mirror, larger batches through torch; both run the members in float32 and agree to its rounding."""
        x = np.asarray(x, dtype=np.float64)
        if self.numpy_model is not None and x.shape[0] <= NUMPY_MAX_STATES:
            f = self.numpy_model.fields_fn(x)
            return f.f1, f.f2, f.D1, f.D2
        f = self.fields(torch.as_tensor(x, dtype=torch.float32))
        return tuple(t.double().numpy() for t in (f.f1, f.f2, f.D1, f.D2))  # type: ignore[return-value]

    def to_dict(self) -> dict:
        return {"kind": self.kind, "hparams": self.hparams, "state_dict": self.state_dict, "bounds": self.bounds,
                "system": self.system, "state_dim": self.state_dim, "control_dim": self.control_dim}

    @classmethod
    def from_dict(cls, d: dict) -> "EnsembleFields":
        store = cls(d["hparams"], d["state_dict"], d["bounds"], d["system"])
        if (store.state_dim, store.control_dim) != (int(d["state_dim"]), int(d["control_dim"])):
            raise ValueError("the stored ensemble's dims disagree with the checkpoint's")
        return store

    def arrays(self) -> dict[str, np.ndarray]:
        """The ensemble's weights and statistics (the loader checks they are finite)."""
        return {f"ensemble {k}": v.detach().double().numpy() for k, v in self.state_dict.items()
                if v.is_floating_point()}

    @property
    def nodes(self) -> int:
        return 0  # no table


def _plain(value: Any) -> Any:
    """Hyper-parameters as plain containers (``weights_only`` loading reads no tuples of custom types)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


__all__ = ["EnsembleFields"]
