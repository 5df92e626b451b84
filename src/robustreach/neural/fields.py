"""How a neural checkpoint stores the uncertain model's fields: one table, or one table per copy of a product.

A :class:`TabulatedFields` samples ``[f1, f2, D1, D2]`` on a grid over the state dims the fields depend
on (:class:`~robustreach.neural.table.StateTable`), capped at 2,000,000 nodes: fine at 2-D and 3-D, but
only 11 nodes a dim at 6-D. The fields of a product system factor (copy ``i``'s fields depend on copy
``i``'s states only), so :class:`ProductFields` keeps one table per copy (201 x 201 for a 2-D copy,
whatever the number of copies) and assembles them block-diagonally: what scales with the dimension. Fields
that do not factor and would need a table over more than 4 dims, or a coarser one than asked, are kept as
the ensemble's own weights
(:class:`~robustreach.neural.ensemble_fields.EnsembleFields`), when the model came from an ensemble alone.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..systems.product import block_slices
from ..uncertainty.model import ModelFields, UncertainModel
from ..value.product import ProductModel, assemble_fields, product_model
from .ensemble_fields import EnsembleFields
from .table import TABLE_MAX_POINTS, StateTable, detect_dependencies

NumpyFields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _sizes(n: int, m: int) -> list[int]:
    """Widths of ``f1, f2, D1, D2`` in a packed row (the one layout both unpackers read)."""
    return [n, n * m, n, n * m]


def pack_fields(f: ModelFields) -> Tensor:
    b = f.f1.shape[0]
    return torch.cat([f.f1, f.f2.reshape(b, -1), f.D1, f.D2.reshape(b, -1)], dim=-1)


def unpack_fields(c: Tensor, n: int, m: int) -> ModelFields:
    b = c.shape[0]
    f1, f2, D1, D2 = torch.split(c, _sizes(n, m), dim=-1)
    # Interpolated half-widths of non-negative tables stay non-negative; clamp guards round-off only.
    return ModelFields(f1, f2.reshape(b, n, m), D1.clamp_min(0), D2.reshape(b, n, m).clamp_min(0))


def unpack_fields_np(c: np.ndarray, n: int, m: int) -> NumpyFields:
    """:func:`unpack_fields` for a numpy array (no torch round trip on the filter's path)."""
    b, (s1, s2, s3, _) = c.shape[0], _sizes(n, m)
    f1, f2, D1, D2 = c[:, :s1], c[:, s1:s1 + s2], c[:, s1 + s2:s1 + s2 + s3], c[:, s1 + s2 + s3:]
    return f1, f2.reshape(b, n, m), np.maximum(D1, 0.0), np.maximum(D2.reshape(b, n, m), 0.0)


class TabulatedFields:
    """The packed fields ``[f1, f2, D1, D2]`` of an ``n``-state, ``m``-control model in one table."""

    kind = "table"

    def __init__(self, table: StateTable, state_dim: int, control_dim: int) -> None:
        self.table, self.state_dim, self.control_dim = table, int(state_dim), int(control_dim)

    @classmethod
    def tabulate(cls, model: UncertainModel, generator: torch.Generator, resolution: int) -> "TabulatedFields":
        table = StateTable.tabulate(lambda x: pack_fields(model.fields(x)), model.domain, generator, resolution)
        return cls(table, model.state_dim, model.control_dim)

    def fields(self, x: Tensor) -> ModelFields:
        return unpack_fields(self.table(x), self.state_dim, self.control_dim)

    def fields_np(self, x: np.ndarray) -> NumpyFields:
        c = np.ascontiguousarray(self.table.lookup_np(x))
        return unpack_fields_np(c, self.state_dim, self.control_dim)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "table": self.table.state_dict(), "state_dim": self.state_dim,
                "control_dim": self.control_dim}

    def arrays(self) -> dict[str, np.ndarray]:
        """The table's columns, ``D1`` and ``D2`` split out (the loader checks they are non-negative)."""
        flat = self.table.values.reshape(-1, self.table.values.shape[-1]).double().numpy()
        s1, s2, s3, _ = _sizes(self.state_dim, self.control_dim)
        return {"fields f1, f2": flat[:, :s1 + s2], "D1": flat[:, s1 + s2:s1 + s2 + s3], "D2": flat[:, s1 + s2 + s3:]}

    @property
    def nodes(self) -> int:
        return int(np.prod(self.table.values.shape[:-1]))


class ProductFields:
    """One :class:`TabulatedFields` per copy of a product, assembled block-diagonally on every query."""

    kind = "product"

    def __init__(self, parts: list[TabulatedFields]) -> None:
        if not parts:
            raise ValueError("product fields need at least one copy")
        self.parts = list(parts)
        self.state_slices = block_slices([p.state_dim for p in self.parts])
        self.control_slices = block_slices([p.control_dim for p in self.parts])
        self.state_dim, self.control_dim = self.state_slices[-1].stop, self.control_slices[-1].stop

    @classmethod
    def tabulate(cls, model: ProductModel, generator: torch.Generator, resolution: int) -> "ProductFields":
        """One table a copy; copies that share one model object share its table (tabulated once)."""
        tables: dict[int, TabulatedFields] = {}
        for m in model.factors:
            if id(m) not in tables:
                tables[id(m)] = TabulatedFields.tabulate(m, generator, resolution)
        return cls([tables[id(m)] for m in model.factors])

    def fields(self, x: Tensor) -> ModelFields:
        parts = [p.fields(x[:, s]) for p, s in zip(self.parts, self.state_slices)]
        return assemble_fields(parts, self.state_slices, self.control_slices)

    def fields_np(self, x: np.ndarray) -> NumpyFields:
        b, n, m = x.shape[0], self.state_dim, self.control_dim
        f1, D1, f2, D2 = np.zeros((b, n)), np.zeros((b, n)), np.zeros((b, n, m)), np.zeros((b, n, m))
        for p, s, c in zip(self.parts, self.state_slices, self.control_slices):
            f1[:, s], f2[:, s, c], D1[:, s], D2[:, s, c] = p.fields_np(x[:, s])
        return f1, f2, D1, D2

    def to_dict(self) -> dict:
        return {"kind": self.kind, "factors": [p.to_dict() for p in self.parts], "state_dim": self.state_dim,
                "control_dim": self.control_dim}

    def arrays(self) -> dict[str, np.ndarray]:
        return {f"{k} (copy {i + 1})": v for i, p in enumerate(self.parts) for k, v in p.arrays().items()}

    @property
    def nodes(self) -> int:
        return sum(p.nodes for p in self.parts)


FieldStore = Any  # TabulatedFields | ProductFields | EnsembleFields: fields(x), fields_np(x), to_dict(), arrays()


def table_unsuitable(model: UncertainModel, resolution: int) -> bool:
    """Whether one table of ``model``'s fields would be too coarse or too large: over more than 4 dims (a
    5-D table at 18 nodes a dim already holds 1.9 M nodes, 120 MB of fields) or with fewer than
    ``resolution`` nodes a dim under the cap. The dims are found with a generator of their own, so a table
    built afterwards is unchanged."""
    dims = model.input_dims
    if dims is None:
        dims = detect_dependencies(lambda x: pack_fields(model.fields(x)), model.domain, torch.Generator().manual_seed(0))
    return len(dims) > 4 or (len(dims) > 0 and int(TABLE_MAX_POINTS ** (1.0 / len(dims))) < resolution)


def tabulate_fields(model: UncertainModel, generator: torch.Generator, resolution: int) -> FieldStore:
    """Per-copy tables for a product model (what scales); the ensemble itself where one table would be too
    coarse or too large (:func:`table_unsuitable`) and the model carries its ensemble origin; else one
    table over the dims the fields use."""
    if isinstance(model, ProductModel) and model.factors:
        return ProductFields.tabulate(model, generator, resolution)
    if model.origin and table_unsuitable(model, resolution):
        return EnsembleFields.from_model(model)
    return TabulatedFields.tabulate(model, generator, resolution)


def tabulated_model(model: UncertainModel, resolution: int = 201, seed: int = 0) -> UncertainModel:
    """``model`` with its fields read from a table (as a neural checkpoint stores them).

    For an expensive model (an ensemble of networks) used many times, e.g. as several copies of a
    product: the pool of a 6-D fit needs the fields at 600,000 copy states, about 5 minutes of ensemble
    evaluations on a shared 2-core CPU, against seconds of interpolation.
    """
    store = TabulatedFields.tabulate(model, torch.Generator().manual_seed(seed), resolution)
    tabulated = model.with_fields(store.fields, model.name, {**(model.info or {}), "tabulated": resolution})
    return dataclasses.replace(tabulated, dedupe=False)  # a look-up is cheaper than finding repeated keys


def tabulated_for_training(model: UncertainModel, resolution: int, seed: int = 0) -> UncertainModel:
    """``model`` read from the tables a checkpoint stores: one per copy for a product (still a product
    model, so the checkpoint keeps per-copy tables), else :func:`tabulated_model`."""
    if isinstance(model, ProductModel) and model.factors:
        return product_model([tabulated_model(m, resolution, seed) for m in model.factors], model.name)
    return tabulated_model(model, resolution, seed)


def fields_from_dict(d: dict) -> FieldStore:
    """Rebuild what :meth:`to_dict` of either store wrote."""
    if d["kind"] == ProductFields.kind:
        return ProductFields([fields_from_dict(p) for p in d["factors"]])
    if d["kind"] == EnsembleFields.kind:
        return EnsembleFields.from_dict(d)
    if d["kind"] != TabulatedFields.kind:
        raise ValueError(f"unknown fields kind {d['kind']!r}")
    return TabulatedFields(StateTable.from_state_dict(d["table"]), int(d["state_dim"]), int(d["control_dim"]))


__all__ = ["TabulatedFields", "ProductFields", "EnsembleFields", "table_unsuitable", "tabulate_fields", "tabulated_model", "tabulated_for_training", "fields_from_dict", "pack_fields",
           "unpack_fields", "unpack_fields_np"]
