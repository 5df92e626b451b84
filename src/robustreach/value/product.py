"""The exact value of a product system, ``V(x) = min_i V_i(x_i)``, and the product's uncertain model.

For independent copies (own states, own controls, bounds of their own states only) and
``l(x) = min_i l_i(x_i)``, the robust BRT value is the minimum of the copies' values (DESIGN.md 7).
:class:`ProductValue` builds it from the copies' solved values (e.g. the 2-D grid solves) as a
:class:`~robustreach.value.ValueFunction` like any other: the filter and the metrics take it, and it
has its own checkpoint (``robustreach-product-v1``: a ``torch.save`` dict holding each copy's own
checkpoint payload). :func:`product_model` assembles the copies' uncertain models into the product's
(bounds per copy, fields block-diagonal), for solvers that run on the whole product.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from ..files import torch_save
from ..systems.product import block_slices, block_diagonal, product_controls, product_description, product_domain
from ..uncertainty.model import ModelFields, UncertainModel
from .base import PointQuery, ValueFunction

FORMAT = "robustreach-product-v1"


# ---- the product's uncertain model ------------------------------------------------------------------
def assemble_fields(parts: Sequence[ModelFields], state_slices: list[slice], control_slices: list[slice]) -> ModelFields:
    """Per-copy fields side by side: ``f1, D1`` concatenated, ``f2, D2`` block-diagonal."""
    def diag(key: str) -> Tensor:
        return block_diagonal([getattr(p, key) for p in parts], state_slices, control_slices)

    return ModelFields(torch.cat([p.f1 for p in parts], -1), diag("f2"), torch.cat([p.D1 for p in parts], -1), diag("D2"))


def _distinct_fields(model: UncertainModel, x: Tensor) -> ModelFields:
    """``model.fields`` once per distinct row of ``x`` (a product grid repeats every copy's node many times).

    Rows are told apart by one float64 projection each (a 1-D sort: ``torch.unique(x, dim=0)`` sorted rows
    lexicographically and took 40% of a 4-D rollout on random states, which repeat none); the grouping is
    used only if the representatives reproduce ``x`` exactly, so a projection collision cannot mix rows. Not
    under ``torch.compile``: its data-dependent sizes would break the graph where a compiled caller (the
    saddle rollouts' step) passes distinct states anyway.
    """
    n = x.shape[0]
    if n > 1 and not torch.compiler.is_compiling():
        weights = torch.arange(1, x.shape[1] + 1, dtype=torch.float64, device=x.device).add_(1).sqrt_()
        keys, inverse = torch.unique(x.double() @ weights, return_inverse=True)
        if keys.shape[0] < n // 2:
            first = torch.empty(keys.shape[0], dtype=torch.long, device=x.device)
            first.scatter_(0, inverse, torch.arange(n, device=x.device))
            rows = x[first]
            if torch.equal(rows[inverse], x):
                return model.fields(rows).map(lambda t: t[inverse])
    return model.fields(x)


@dataclass
class ProductModel(UncertainModel):
    """An :class:`UncertainModel` of a product system that remembers its copies' models (``factors``).

    Consumers that can use the block structure (per-copy field tables in a neural checkpoint) read
    ``factors``, ``state_slices`` and ``control_slices``; to everyone else it is an ordinary model.
    """

    factors: tuple[UncertainModel, ...] = ()

    @property
    def state_slices(self) -> list[slice]:
        return block_slices([m.state_dim for m in self.factors])

    @property
    def control_slices(self) -> list[slice]:
        return block_slices([m.control_dim for m in self.factors])


def product_model(models: Sequence[UncertainModel], name: str | None = None) -> ProductModel:
    """The product's uncertain model from the copies' models: copy ``i``'s bounds act on its own block only."""
    models = tuple(models)
    if not models:
        raise ValueError("a product model needs at least one factor model")
    states, controls = block_slices([m.state_dim for m in models]), block_slices([m.control_dim for m in models])

    def fields(x: Tensor) -> ModelFields:
        return assemble_fields([_distinct_fields(m, x[:, s]) for m, s in zip(models, states)], states, controls)

    names = sorted({m.name for m in models})
    info = {"factors": [{"name": m.name, **(m.info or {})} for m in models]}
    return ProductModel(fields, product_controls([m.controls for m in models]),
                        product_domain([m.domain for m in models]), name or "+".join(names), info, None, factors=models)


# ---- the exact product value --------------------------------------------------------------------------
def _payload_of(value: ValueFunction) -> dict:
    """A factor's own checkpoint payload (GridValue: ``to_payload``; NeuralValue: ``to_dict``)."""
    for attr in ("to_payload", "to_dict"):
        method = getattr(value, attr, None)
        if callable(method):
            return method()
    raise TypeError(f"{type(value).__name__} has no checkpoint payload (to_payload) to store in a product")


def _to_storable(payload: dict) -> tuple[str, dict]:
    """An ``.npz``-style payload (numpy arrays) as tensors and strings, which ``weights_only`` loads read."""
    if not any(isinstance(v, np.ndarray) for v in payload.values()):
        return "torch", payload
    out: dict[str, Any] = {}
    for k, v in payload.items():
        a = np.asarray(v)
        out[k] = (str(a) if a.ndim == 0 else [str(s) for s in a.reshape(-1)]) if a.dtype.kind in "US" \
            else torch.from_numpy(np.array(a, copy=True))  # keeps 0-d arrays 0-d
    return "npz", out


def _from_storable(container: str, stored: dict) -> dict:
    """Undo :func:`_to_storable` (tensors back to numpy arrays, strings to 0-d string arrays)."""
    if container == "torch":
        return stored
    out: dict[str, Any] = {}
    for k, v in stored.items():
        if isinstance(v, Tensor):
            out[k] = v.numpy()
        elif isinstance(v, str):
            out[k] = np.array(v)
        elif isinstance(v, list) and all(isinstance(s, str) for s in v):
            out[k] = np.array(v)
        else:
            raise TypeError(f"unexpected entry {k!r} of type {type(v).__name__} in a stored factor")
    return out


def _value_class(tag: Any) -> type[ValueFunction]:
    """The loaded :class:`ValueFunction` class whose ``format`` is ``tag`` (the checkpoint registry lives a
    layer up and imports every solver's class before any product is read)."""
    pending, seen = list(ValueFunction.__subclasses__()), set()
    while pending:
        cls = pending.pop()
        if cls in seen:
            continue
        seen.add(cls)
        if getattr(cls, "format", None) == tag and cls is not ProductValue:
            return cls
        pending += cls.__subclasses__()
    raise ValueError(f"a product factor has format {tag!r}, which no loaded value class reads")


class ProductValue(ValueFunction):
    """``V(x) = min_i (V_i(x_i) - level_i)`` over the copies' values, safe set ``{V > level}``.

    factors: the copies' solved values (any :class:`ValueFunction`), in state order; their horizons must
    agree. The gradient is the active copy's (the first minimiser on ties) in its block and zero
    elsewhere, and the fields are the copies' fields side by side (block-diagonal ``f2, D2``), so the
    safety controller plays each copy's own game on the copy that is closest to failing.
    """

    format = FORMAT

    def __init__(self, factors: Sequence[ValueFunction], level: float = 0.0, info: dict | None = None) -> None:
        self.factors = tuple(factors)
        if not self.factors or not all(isinstance(f, ValueFunction) for f in self.factors):
            raise TypeError("a product value needs one or more ValueFunction factors")
        horizons = {None if f.horizon is None else round(float(f.horizon), 9) for f in self.factors}
        if len(horizons) != 1:
            raise ValueError(f"the factors' horizons differ ({sorted(map(str, horizons))}); min_i V_i needs one horizon")
        self.horizon = self.factors[0].horizon
        self.state_slices = block_slices([f.state_dim for f in self.factors])
        self.control_slices = block_slices([f.controls.dim for f in self.factors])
        self.domain = product_domain([f.domain for f in self.factors])
        self.controls = product_controls([f.controls for f in self.factors])
        self.system = product_description([f.system for f in self.factors])
        self.level = float(level)
        self.info = dict(info or {})

    def _levels(self) -> list[float]:
        return [float(f.level) for f in self.factors]

    def factor_values(self, x: Tensor) -> Tensor:
        """Every copy's ``V_i(x_i) - level_i``, ``(B, k)``; the product's value is their minimum."""
        x = torch.as_tensor(x, dtype=torch.float32)
        return torch.stack([f.value(x[:, s]).to(x) - lv
                            for f, s, lv in zip(self.factors, self.state_slices, self._levels())], dim=-1)

    def value(self, x: Tensor) -> Tensor:
        return self.factor_values(x).amin(dim=-1)

    def active(self, x: Tensor) -> Tensor:
        """Index ``(B,)`` of the copy closest to failing (the minimiser of ``V_i - level_i``)."""
        return self.factor_values(x).argmin(dim=-1)

    def gradient(self, x: Tensor) -> Tensor:
        x = torch.as_tensor(x, dtype=torch.float32)
        which = self.active(x)
        out = x.new_zeros(x.shape)
        for i, (f, s) in enumerate(zip(self.factors, self.state_slices)):
            rows = which == i
            if rows.any():
                out[rows, s] = f.gradient(x[rows][:, s]).to(x)
        return out

    def fields(self, x: Tensor) -> ModelFields:
        x = torch.as_tensor(x, dtype=torch.float32)
        parts = [f.fields(x[:, s]).map(lambda t: t.to(x)) for f, s in zip(self.factors, self.state_slices)]
        return assemble_fields(parts, self.state_slices, self.control_slices)

    def query_np(self, x: np.ndarray) -> PointQuery:
        """Every copy's own one-pass query on its block, assembled (the filter's hot path)."""
        xs = np.asarray(x, dtype=np.float64)
        qs = [f.query_np(xs[:, s]) for f, s in zip(self.factors, self.state_slices)]
        values = np.stack([q.value - lv for q, lv in zip(qs, self._levels())], axis=-1)
        which = values.argmin(axis=-1)
        b, n, m = xs.shape[0], self.domain.dim, self.controls.dim
        grad, f1, D1 = np.zeros((b, n)), np.zeros((b, n)), np.zeros((b, n))
        f2, D2 = np.zeros((b, n, m)), np.zeros((b, n, m))
        for i, (q, s, c) in enumerate(zip(qs, self.state_slices, self.control_slices)):
            rows = which == i
            grad[rows, s] = q.gradient[rows]
            f1[:, s], D1[:, s], f2[:, s, c], D2[:, s, c] = q.f1, q.D1, q.f2, q.D2
        return PointQuery(values[np.arange(b), which], grad, f1, f2, D1, D2)

    @torch.no_grad()
    def sample_band(self, count: int, band: float, generator: torch.Generator, batch: int = 200_000) -> Tensor:
        """``count`` states uniform on ``{|V| < band}`` (near the boundary), ``(count, n)``.

        Exactly uniform without any high-dimensional rejection: ``|min_i W_i| < band`` (``W_i = V_i -
        level_i``) implies every ``W_i > -band``, so each copy is drawn uniformly from its own
        ``{W_i > -band}`` (rejection in 2-D) and the product draws are kept where ``|min_i W_i| < band``.
        """
        def copy_states(i: int, want: int) -> Tensor:
            f, lv = self.factors[i], self._levels()[i]
            lo, hi = (torch.as_tensor(a, dtype=torch.float32) for a in f.solved_box())
            got, have = [], 0
            for _ in range(1000):
                x = lo + (hi - lo) * torch.rand(batch, len(lo), generator=generator)
                x = x[f.value(x) - lv > -band]
                got.append(x)
                have += x.shape[0]
                if have >= want:
                    return torch.cat(got)[:want]
            raise ValueError(f"copy {i + 1} has (almost) no states with V > level - {band}")

        out, have = [], 0
        while have < count:
            x = torch.cat([copy_states(i, batch) for i in range(len(self.factors))], dim=1)
            x = x[self.value(x).abs() < band]
            out.append(x)
            have += x.shape[0]
        return torch.cat(out)[:count]

    def solved_box(self) -> tuple[np.ndarray, np.ndarray]:
        boxes = [f.solved_box() for f in self.factors]
        return np.concatenate([b[0] for b in boxes]), np.concatenate([b[1] for b in boxes])

    def stored_arrays(self) -> dict[str, np.ndarray]:
        """The copies' arrays, named ``<name> (copy i)`` so the loader's D1/D2 sign check still applies."""
        return {f"{k} (copy {i + 1})": v for i, f in enumerate(self.factors) for k, v in f.stored_arrays().items()}

    # ---- checkpoint -----------------------------------------------------------------------------------
    def to_payload(self) -> dict:
        """``format``, ``level``, ``info`` and, per copy, its own checkpoint payload and container kind."""
        factors = []
        for f in self.factors:
            container, stored = _to_storable(_payload_of(f))
            factors.append({"format": f.format, "container": container, "payload": stored})
        return {"format": FORMAT, "level": self.level, "info": self.info, "system": self.system, "factors": factors}

    def save(self, path: str | Path) -> Path:
        """``torch.save`` of :meth:`to_payload`, atomically (a ``.ckpt``; read with ``weights_only=True``)."""
        path = Path(path)
        return torch_save(self.to_payload(), path if path.suffix in (".ckpt", ".pt", ".pth") else path.with_suffix(".ckpt"))

    @classmethod
    def from_payload(cls, payload: dict) -> "ProductValue":
        factors = []
        for i, entry in enumerate(payload["factors"]):
            fcls = _value_class(entry["format"])
            try:
                factors.append(fcls.from_payload(_from_storable(entry["container"], entry["payload"])))
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"copy {i + 1} ({entry['format']}): {err}") from err
        level = float(payload["level"])
        if not math.isfinite(level):
            raise ValueError(f"level is {level!r}")
        return cls(factors, level, payload.get("info"))


__all__ = ["ProductValue", "ProductModel", "product_model", "assemble_fields", "FORMAT"]
