"""``NeuralValue``: a trained value network as a :class:`~robustreach.value.ValueFunction`, in one ``.ckpt`` file.

The file is ``torch.save`` of a plain dict (tensors, numbers, strings; readable with
``torch.load(weights_only=True)``) tagged ``format: robustreach-neural-v1``. It holds the network config
and weights, the system description, controls, domain, horizon, certified level, and the uncertain
model's fields as tables (:mod:`robustreach.neural.fields`: multilinear interpolation on a grid over the
dims the fields depend on, 201 nodes a dim by default; one 2-D table per copy for a product system), so a
filter needs nothing else. The failure function is stored as the system that defines it (rebuilt with
:func:`robustreach.systems.rebuild_system` and checked at save time) or, failing that, as a table too,
with the conservative edge margin the network was fitted with (:mod:`robustreach.systems.edges`: its
scale, band and smoothing), so the stored ``l`` is the one the network's ``V <= l`` holds for.

:meth:`NeuralValue.query_np`, the filter's hot path, runs in numpy (float64): the network through
:class:`~robustreach.neural.numpy_forward.NumpyValueNetwork` and the failure through the system's
``failure_np``; torch's per-op dispatch would otherwise dominate a one-state query.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from ..files import torch_save
from ..systems.base import ControlAffineSystem, ControlBox, StateDomain
from ..systems.edges import EDGE_BAND, EdgeFoldedFailure, part_count, parts_function
from ..uncertainty.model import ModelFields, UncertainModel
from ..value import PointQuery, ValueFunction
from .networks import NetworkConfig, ValueNetwork, failure_with_gradient, floored, parts_with_gradient, smallest_part
from .numpy_forward import NumpyValueNetwork
from .fields import FieldStore, fields_from_dict, tabulate_fields
from .table import StateTable

FORMAT = "robustreach-neural-v1"

# query_np's numpy path takes batches up to this size. Below it torch's per-op dispatch dominates; above
# it numpy's float64 sin/cos (about 10x slower an element than float32 SIMD) do, and torch is faster
# (measured on the pendulum's 3 x 128 SIREN, one thread: 0.11x torch's time at 1 state, 0.7x at 32, 1.8x
# at 128). Large batches therefore keep the torch path and its results.
NUMPY_MAX_BATCH = 32
# Large queries run in chunks of this many states, so peak memory stays flat in the batch size (the
# network's activations are chunk x width floats a layer, the fields a few dozen floats a state).
QUERY_CHUNK = 32768


def failure_owner(failure: Any) -> ControlAffineSystem | None:
    """The system whose ``failure`` this is (a system, or its bound ``failure`` method), else ``None``."""
    if isinstance(failure, ControlAffineSystem):
        return failure
    owner = getattr(failure, "__self__", None)
    return owner if isinstance(owner, ControlAffineSystem) else None


def failure_function(failure: Any) -> Callable[[Tensor], Tensor]:
    """Accept a system or a callable ``l(x)``; return the callable."""
    return failure.failure if isinstance(failure, ControlAffineSystem) else failure


def _rebuild_system(desc: dict) -> ControlAffineSystem:
    from ..systems import rebuild_system  # registered, declared, imported or product systems
    return rebuild_system(desc)


def _failure_spec(failure: Any, domain: StateDomain, generator: torch.Generator, resolution: int,
                  edges: dict | None = None, parts: bool = False) -> dict:
    """How the checkpoint stores ``l``: as the registered system (if it rebuilds identically) or as a table
    (of its parts, one column each, when ``parts``: a network with heads), plus the conservative edge margin
    folded into it (``edges``: :meth:`EdgeFoldedFailure.describe`)."""
    fn = failure_function(failure)
    owner = failure_owner(failure)
    if isinstance(fn, EdgeFoldedFailure):  # store the base; its edges are folded in again on load
        edges = edges or fn.describe()
        fn = fn.base
        owner = failure_owner(fn)
    extra = {"edges": dict(edges)} if edges else {}
    if owner is not None:
        desc = owner.describe()
        try:
            rebuilt = _rebuild_system(desc).failure
            x = domain.sample(2048, generator=generator)
            if torch.allclose(rebuilt(x), fn(x), atol=1e-6, rtol=0):
                return {"kind": "system", "system": desc, **extra}
        except (ValueError, TypeError, KeyError):
            pass
    columns = parts_function(fn if owner is None else owner.failure) if parts else (lambda x: fn(x).unsqueeze(-1))
    table = StateTable.tabulate(columns, domain, generator, resolution)
    return {"kind": "table", "table": table.state_dict(), **extra}


NumpyFailure = Callable[[np.ndarray], "tuple[np.ndarray, np.ndarray]"]


class StoredFailure:
    """The stored failure function: ``l`` (torch), its graph-free numpy twin, and its parts (torch, numpy)
    for a network with heads; a numpy twin is ``None`` where there is no closed form (a table)."""

    def __init__(self, spec: dict, domain: StateDomain) -> None:
        base_np: NumpyFailure | None = None
        base_parts_np: Callable | None = None
        if spec["kind"] == "system":
            owner = _rebuild_system(spec["system"])
            base: Callable[[Tensor], Tensor] = owner.failure
            base_np, base_parts, base_parts_np = owner.failure_np, owner.failure_parts, owner.failure_parts_np
        else:
            table = StateTable.from_state_dict(spec["table"])  # one column, or one a part
            base = lambda x: table(x).amin(-1)  # noqa: E731
            base_parts = table
        edges = spec.get("edges")
        if not edges:  # a value fitted with edges="extrapolate" (or saved before edges were folded in)
            self.failure, self.failure_np, self.parts = base, base_np, base_parts
            self.parts_np = base_parts_np
            return
        folded = EdgeFoldedFailure(base, domain, edges["scale"], base_np, edges.get("band", EDGE_BAND),
                                   edges.get("smooth", 0.0), base_parts, base_parts_np)
        self.failure, self.parts = folded, folded.parts
        self.failure_np = folded.failure_np if base_np is not None else None
        self.parts_np = folded.parts_np if base_np is not None and folded.smooth == 0 else None


class NeuralValue(ValueFunction):
    """``V(x) = V_net(x, tau = T)``, its autograd gradient, and the tabulated uncertain model's fields.

    ``value(x, tau)`` and ``gradient(x, tau)`` also accept a time-to-go (default: the full horizon ``T``,
    the start of the horizon, where the safe set is defined). Inputs are batched ``(B, n)``.

    ``net`` is frozen: it is put in eval mode without gradients, and :meth:`query_np` evaluates a numpy
    snapshot of its weights, taken on first use. The snapshot is retaken if ``net`` is replaced or its
    parameters are modified in place (``load_state_dict``, ``copy_``: their version counters move); a
    parameter swapped for a new tensor object inside ``net`` is not noticed, so build a new
    ``NeuralValue`` for new weights.
    """

    format = FORMAT

    def __init__(self, net: ValueNetwork, failure_spec: dict, field_store: FieldStore, controls: ControlBox,
                 domain: StateDomain, system: dict, level: float = 0.0, info: dict | None = None) -> None:
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.failure_spec = failure_spec
        # A rebuilt system has a graph-free l and grad l; a table has not.
        stored = StoredFailure(failure_spec, domain)
        self.failure, self._failure_np = stored.failure, stored.failure_np
        self._parts, self._parts_np = stored.parts, stored.parts_np
        if net.heads > 1:
            k = part_count(self._parts, domain)
            if k != net.heads:
                raise ValueError(f"the stored failure function has {k} parts, the network {net.heads} heads")
        self._np_cache: tuple[ValueNetwork, Any, list[Tensor], list[int], NumpyValueNetwork | None] | None = None
        self.field_store = field_store  # TabulatedFields, or ProductFields (one table per copy)
        self.controls, self.domain, self.system = controls, domain, dict(system)
        self.level = float(level)
        self.info = dict(info or {})

    @property
    def horizon(self) -> float:
        return self.net.horizon

    # ---- construction ----------------------------------------------------------------------------
    @classmethod
    def from_model(cls, net: ValueNetwork, model: UncertainModel, failure: Any, system: dict | None = None,
                   table_resolution: int = 201, seed: int = 0, info: dict | None = None,
                   edges: dict | None = None) -> "NeuralValue":
        """Package a trained network with the uncertain model's fields (tabulated) and the failure function
        (``failure`` without edges; ``edges``: the margin the network was fitted with, if any)."""
        gen = torch.Generator().manual_seed(seed)
        store = tabulate_fields(model, gen, table_resolution)
        spec = _failure_spec(failure, model.domain, gen, table_resolution, edges, parts=net.heads > 1)
        owner = failure_owner(failure)
        if system is None:
            system = owner.describe() if owner is not None else dict((model.info or {}).get("system", {}))
        info = {"model_name": model.name, **(info or {})}
        return cls(net, spec, store, model.controls, model.domain, system, 0.0, info)

    # ---- ValueFunction ---------------------------------------------------------------------------
    def _prepare(self, x: Tensor, tau: float | Tensor | None) -> tuple[Tensor, Tensor]:
        x = torch.as_tensor(x, dtype=torch.float32)
        if x.ndim != 2 or x.shape[-1] != self.state_dim:
            raise ValueError(f"states must have shape (B, {self.state_dim}), got {tuple(x.shape)}")
        t = torch.as_tensor(self.horizon if tau is None else tau, dtype=torch.float32)
        return x, torch.broadcast_to(t, x.shape[:1]).contiguous()

    def failure_values(self, x: Tensor) -> Tensor:
        """What the network takes as ``l``: ``l(x)`` ``(B,)``, or its parts ``(B, K)`` for a network with heads."""
        return self._parts(x) if self.net.heads > 1 else self.failure(x)

    def _failure_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``l`` and ``grad l`` at ``x`` (float32, by autograd), or the parts and theirs for a network with heads."""
        return parts_with_gradient(self._parts, x) if self.net.heads > 1 else failure_with_gradient(self.failure, x)

    def _value(self, x: Tensor, tau: Tensor) -> Tensor:
        return self.net.value(x, tau, self.failure_values(x))

    def value(self, x: Tensor, tau: float | Tensor | None = None, chunk: int = 65536) -> Tensor:
        x, t = self._prepare(x, tau)
        with torch.no_grad():
            return torch.cat([self._value(x[i:i + chunk], t[i:i + chunk]) for i in range(0, x.shape[0], chunk)]) \
                if x.shape[0] else x.new_zeros(0)

    def value_and_gradient(self, x: Tensor, tau: float | Tensor | None = None,
                           chunk: int = QUERY_CHUNK) -> tuple[Tensor, Tensor]:
        """``V`` ``(B,)`` and ``grad_x V`` ``(B, n)`` by autograd, ``chunk`` states at a time."""
        x, t = self._prepare(x, tau)
        v, g = x.new_empty(x.shape[0]), torch.empty_like(x)
        for i in range(0, x.shape[0], chunk):
            with torch.enable_grad():
                xg = x[i:i + chunk].detach().requires_grad_(True)
                vi = self._value(xg, t[i:i + chunk])
                (gi,) = torch.autograd.grad(vi.sum(), xg)
            v[i:i + chunk], g[i:i + chunk] = vi.detach(), gi
        return v, g

    def gradient(self, x: Tensor, tau: float | Tensor | None = None) -> Tensor:
        return self.value_and_gradient(x, tau)[1]

    def numpy_network(self) -> NumpyValueNetwork | None:
        """The numpy mirror of :attr:`net` (``None`` if it has none), taken on first use and retaken
        whenever ``net`` was replaced, its parameters changed in place or its hidden dtype was set since."""
        net, cache = self.net, self._np_cache
        hidden_dtype = net.layers.hidden_dtype
        if (cache is not None and cache[0] is net and cache[1] is hidden_dtype
                and [p._version for p in cache[2]] == cache[3]):
            return cache[4]
        params = list(net.parameters())
        mirror = NumpyValueNetwork.from_network(net)
        self._np_cache = (net, hidden_dtype, params, [p._version for p in params], mirror)
        return mirror

    def query_np(self, x: np.ndarray) -> PointQuery:
        """Value, gradient and fields at states ``x`` ``(B, n)`` in one pass, for the filter's hot path.

        Batches of up to :data:`NUMPY_MAX_BATCH` states go through numpy in float64
        (:meth:`query_np_numpy`) when the network has a numpy mirror; others through torch
        (:meth:`query_np_torch`, float32). Both return ``min(V, l)`` and its gradient at ``tau = T``;
        they agree to float32 rounding.
        """
        xs = self._states_np(x)
        if xs.shape[0] <= NUMPY_MAX_BATCH and self.numpy_network() is not None:
            return self.query_np_numpy(xs)
        return self.query_np_torch(xs)

    def _chunked(self, xs: np.ndarray, query: Callable[[np.ndarray], PointQuery], chunk: int) -> PointQuery:
        """``query`` on ``chunk`` states at a time into preallocated outputs: memory flat in the batch size."""
        if xs.shape[0] <= chunk:
            return query(xs)
        b, n, m = xs.shape[0], self.state_dim, self.controls.dim
        out = PointQuery(np.empty(b), np.empty((b, n)), np.empty((b, n)), np.empty((b, n, m)), np.empty((b, n)),
                         np.empty((b, n, m)))
        for i in range(0, b, chunk):
            for dst, src in zip(out, query(xs[i:i + chunk])):
                dst[i:i + chunk] = src
        return out

    def query_np_numpy(self, x: np.ndarray) -> PointQuery:
        """:meth:`query_np` in numpy float64 at any batch size: the network's numpy mirror and the system's
        closed-form ``failure_np`` (a tabulated failure goes through autograd, as in :meth:`query_np_torch`).

        Raises ``ValueError`` if the network has no numpy mirror (:meth:`numpy_network` is ``None``).
        """
        xs = self._states_np(x)
        mirror = self.numpy_network()
        if mirror is None:
            raise ValueError("this network has no numpy mirror (e.g. bfloat16 hidden layers); use query_np_torch")
        return self._chunked(xs, lambda c: self._numpy_chunk(mirror, c), QUERY_CHUNK)

    def _numpy_chunk(self, mirror: NumpyValueNetwork, xs: np.ndarray) -> PointQuery:
        closed = self._parts_np if self.net.heads > 1 else self._failure_np
        found = closed(xs) if closed is not None else None
        if found is not None:
            l, grad_l = found
        else:
            lt, gt = self._failure_and_gradient(torch.as_tensor(xs, dtype=torch.float32))
            l, grad_l = lt.double().numpy(), gt.double().numpy()
        v, g = mirror.value_and_gradient(xs, np.full(xs.shape[0], self.horizon), l, grad_l)
        return PointQuery(v, g, *self._fields_np(xs))

    def query_np_torch(self, x: np.ndarray) -> PointQuery:
        """:meth:`query_np` through the torch network's own forward tangents and the autograd failure
        (float32, no autograd graph of the network): the path for large batches and unmirrored networks,
        :data:`QUERY_CHUNK` states at a time."""
        return self._chunked(self._states_np(x), self._torch_chunk, QUERY_CHUNK)

    def _torch_chunk(self, xs: np.ndarray) -> PointQuery:
        xt, t = self._prepare(torch.as_tensor(xs, dtype=torch.float32), None)
        l, grad_l = self._failure_and_gradient(xt)
        with torch.no_grad():
            v, g, _ = self.net.value_and_derivatives(xt, t, l, grad_l)
            l, grad_l = floored(l, grad_l, self.net.floor)  # min(V, l) of the function the network holds
            if l.ndim == 2:  # parts: l is their minimum, grad l the smallest part's
                l, grad_l = smallest_part(l, grad_l)
            clamped = v > l
            v, g = torch.where(clamped, l, v), torch.where(clamped[:, None], grad_l, g)
        return PointQuery(v.numpy().astype(np.float64), g.numpy().astype(np.float64), *self._fields_np(xs))

    def _states_np(self, x: np.ndarray) -> np.ndarray:
        xs = np.asarray(x, dtype=np.float64)
        if xs.ndim != 2 or xs.shape[-1] != self.state_dim:
            raise ValueError(f"states must have shape (B, {self.state_dim}), got {tuple(xs.shape)}")
        return xs

    def _fields_np(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.field_store.fields_np(xs)

    def fields(self, x: Tensor, chunk: int = QUERY_CHUNK) -> ModelFields:
        x = torch.as_tensor(x, dtype=torch.float32)
        if x.shape[0] <= chunk:
            return self.field_store.fields(x)
        parts = [self.field_store.fields(x[i:i + chunk]) for i in range(0, x.shape[0], chunk)]
        return ModelFields(*(torch.cat([getattr(p, k) for p in parts]) for k in ("f1", "f2", "D1", "D2")))

    def as_uncertain_model(self) -> UncertainModel:
        """The stored (tabulated) uncertain model, for rollouts and certification."""
        return UncertainModel(self.fields, self.controls, self.domain, self.info.get("model_name", "tabulated"),
                              {"system": self.system})

    # ---- checkpoint ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The checkpoint payload (plain data and tensors; ``torch.load(weights_only=True)`` reads it)."""
        return {
            "format": FORMAT,
            "network": {"config": self.net.config.to_dict(), "state_dict": self.net.state_dict(),
                        "horizon": self.net.horizon, "scale": self.net.scale, "floor": self.net.floor},
            "system": self.system,
            "controls": {"lo": list(self.controls.lo), "hi": list(self.controls.hi)},
            "domain": {"lo": list(self.domain.lo), "hi": list(self.domain.hi),
                       "periodic": list(self.domain.periodic), "names": list(self.domain.names)},
            "horizon": self.horizon,
            "level": self.level,
            "failure": self.failure_spec,
            "fields": self.field_store.to_dict(),
            "info": self.info,
        }

    to_payload = to_dict  # the name GridValue and ProductValue use

    def save(self, path: str | Path) -> Path:
        """``torch.save`` of :meth:`to_dict`, atomically (never a half-written file under the real name)."""
        return torch_save(self.to_dict(), path)

    def stored_arrays(self) -> dict[str, np.ndarray]:
        """The network's weights and the field tables' columns (``D1``, ``D2`` split out)."""
        arrays = {f"network {k}": v.detach().double().numpy() for k, v in self.net.state_dict().items()}
        return {**arrays, **self.field_store.arrays()}

    @classmethod
    def from_payload(cls, payload: dict) -> "NeuralValue":
        return cls.from_dict(payload)

    @classmethod
    def from_dict(cls, d: dict) -> "NeuralValue":
        dom = d["domain"]
        domain = StateDomain(tuple(dom["lo"]), tuple(dom["hi"]), tuple(dom["periodic"]), tuple(dom["names"]))
        controls = ControlBox(tuple(d["controls"]["lo"]), tuple(d["controls"]["hi"]))
        netd = d["network"]
        cfg = NetworkConfig(**{**netd["config"], "hidden": tuple(netd["config"]["hidden"])})
        net = ValueNetwork(cfg, domain, netd["horizon"], netd["scale"], netd.get("floor"))
        net.load_state_dict(netd["state_dict"])
        if not math.isclose(float(d["horizon"]), net.horizon):
            raise ValueError("horizon disagrees with the network's")
        store = fields_from_dict(d["fields"])
        if (store.state_dim, store.control_dim) != (domain.dim, controls.dim):
            raise ValueError(f"fields are for {store.state_dim} states / {store.control_dim} controls")
        return cls(net, d["failure"], store, controls, domain, d["system"], float(d["level"]), d.get("info"))
