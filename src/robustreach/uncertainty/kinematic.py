"""Known kinematic rows: ``xdot_i = x_j`` exactly, not learned, with zero uncertainty.

A declared system says which rows are kinematics (``derivative_of``) through an optional
``kinematic_rows() -> {i: j}`` method; systems without it have none. Every learned bound kind passes
through :func:`with_kinematic_rows`, so the rule lives in one place.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..arrays import is_tensor
from .model import ModelFields, UncertainModel


def kinematic_rows(system: Any) -> dict[int, int]:
    """``{i: j}`` for the rows ``xdot_i = x_j`` the system declares exact (``{}`` when it declares none)."""
    method = getattr(system, "kinematic_rows", None)
    rows = {} if method is None else dict(method())
    n = int(system.state_dim)
    for i, j in rows.items():
        if not (0 <= int(i) < n and 0 <= int(j) < n):
            raise ValueError(f"system {getattr(system, 'name', system)!r}: kinematic row {i} -> state {j} "
                             f"is outside its {n} states")
    return {int(i): int(j) for i, j in rows.items()}


def has_known_dynamics(system: Any) -> bool:
    """False for declared systems (dynamics unknown: only learned bounds apply); True by default."""
    return bool(getattr(system, "known_dynamics", True))


def with_kinematic_rows(model: UncertainModel, system: Any) -> UncertainModel:
    """``model`` with rows ``i`` of the system's kinematic rows set to ``f1 = x_j``, ``f2 = D1 = D2 = 0``.

    Returns ``model`` itself when the system declares no such rows. The fields then also depend on
    the ``x_j``, so they join the model's ``input_dims``.
    """
    rows = kinematic_rows(system)
    if not rows:
        return model
    rows_i = torch.tensor(list(rows), dtype=torch.long)
    rows_j = torch.tensor(list(rows.values()), dtype=torch.long)
    inner = model.fields_fn

    def fields(x: Tensor) -> ModelFields:
        f = inner(x)
        if not is_tensor(f.f1):  # a numpy model's fields (EnsembleFields' one-state path)
            i, j = list(rows), list(rows.values())
            f1, f2, D1, D2 = f.f1.copy(), f.f2.copy(), f.D1.copy(), f.D2.copy()
            f1[:, i] = x[:, j]
        else:
            i, j = rows_i.to(x.device), rows_j.to(x.device)
            f1, f2, D1, D2 = f.f1.clone(), f.f2.clone(), f.D1.clone(), f.D2.clone()
            f1[:, i] = x[:, j].to(f1)
        for t in (f2, D1, D2):
            t[:, i] = 0
        return ModelFields(f1, f2, D1, D2)

    dims = model.input_dims
    if dims is not None:
        dims = tuple(sorted(set(dims) | set(rows.values())))
    info = {**(model.info or {}), "kinematic_rows": {str(i): j for i, j in rows.items()}}
    return UncertainModel(fields, model.controls, model.domain, model.name, info, dims)
