"""Products of independent systems: exact references for solvers in any dimension.

k copies of low-dimensional subsystems, each with its own state block, its own controls and a failure
function of its own block, form one system with ``l(x) = min_i l_i(x_i)``. Its robust value is exactly
``V(x) = min_i V_i(x_i)`` (each copy can be kept safe on its own, and the union of the failure sets is
reached as soon as one copy fails), so the 2-D grid solves of the copies give an exact reference at
6-D, 10-D or more (:class:`robustreach.value.product.ProductValue`).

``describe()`` records the factors' own descriptions (``params.factors``) and this module's import path,
so :func:`robustreach.systems.rebuild_system` rebuilds a product from a checkpoint with no registration.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from .base import HOLD_SUBSTEP, ControlAffineSystem, ControlBox, StateDomain
from .registry import rebuild_system

IMPORT_PATH = "robustreach.systems.product:ProductSystem"


def block_slices(sizes: Sequence[int]) -> list[slice]:
    """Consecutive slices of the given sizes (the copies' blocks of a product state or control)."""
    out, start = [], 0
    for s in sizes:
        out.append(slice(start, start + int(s)))
        start += int(s)
    return out


def product_domain(domains: Sequence[StateDomain]) -> StateDomain:
    """The domains side by side; each state's name gets its copy number (``theta [rad] #2``)."""
    lo, hi, periodic, names = [], [], [], []
    for i, d in enumerate(domains):
        lo += d.lo
        hi += d.hi
        periodic += d.periodic
        names += [f"{name} #{i + 1}" for name in d.names]
    return StateDomain(tuple(lo), tuple(hi), tuple(periodic), tuple(names))


def product_controls(boxes: Sequence[ControlBox]) -> ControlBox:
    """The control boxes side by side (each copy keeps its own controls)."""
    return ControlBox(tuple(v for b in boxes for v in b.lo), tuple(v for b in boxes for v in b.hi))


def product_description(factor_descriptions: Sequence[Mapping]) -> dict:
    """``ProductSystem.describe()`` from the factors' ``describe()`` records alone (no system is built)."""
    descs = [dict(d) for d in factor_descriptions]
    doms = [StateDomain(tuple(d["domain"]["lo"]), tuple(d["domain"]["hi"]), tuple(d["domain"]["periodic"]),
                        tuple(d["domain"]["names"])) for d in descs]
    boxes = [ControlBox(tuple(d["controls"]["lo"]), tuple(d["controls"]["hi"])) for d in descs]
    dom, box = product_domain(doms), product_controls(boxes)
    return {"name": ProductSystem.name, "state_dim": dom.dim, "control_dim": box.dim,
            "controls": {"lo": list(box.lo), "hi": list(box.hi)},
            "domain": {"lo": list(dom.lo), "hi": list(dom.hi), "periodic": list(dom.periodic),
                       "names": list(dom.names)},
            "params": {"factors": descs}, "import": IMPORT_PATH}


def block_diagonal(blocks: Sequence[Tensor], state_slices: Sequence[slice], control_slices: Sequence[slice]) -> Tensor:
    """``(B, n, m)`` with block ``i`` (``(B, n_i, m_i)``) at rows ``state_slices[i]``, columns ``control_slices[i]``."""
    b = blocks[0].shape[0]
    out = blocks[0].new_zeros(b, state_slices[-1].stop, control_slices[-1].stop)
    for blk, s, c in zip(blocks, state_slices, control_slices):
        out[:, s, c] = blk
    return out


def _default_factors() -> list[ControlAffineSystem]:
    from .pendulum import InvertedPendulum
    return [InvertedPendulum(), InvertedPendulum()]


class ProductSystem(ControlAffineSystem):
    """Independent copies of subsystems: ``x = [x_1, ..., x_k]``, ``u = [u_1, ..., u_k]``,
    ``xdot_i = f1_i(x_i) + f2_i(x_i) u_i``, failure ``l(x) = min_i l_i(x_i)``.

    factors: systems (any :class:`ControlAffineSystem`: registered, declared, imported, learned-only) or
    their ``describe()`` records (rebuilt with :func:`robustreach.systems.rebuild_system`). Without
    factors, two inverted pendulums (a registry needs a system that builds without arguments).
    ``failure`` is ``amin`` over the copies; ties share the gradient equally, and ``failure_np`` follows.
    """

    name = "product"

    def __init__(self, factors: Sequence[ControlAffineSystem | Mapping] | None = None) -> None:
        built = [f if isinstance(f, ControlAffineSystem) else rebuild_system(f) for f in (factors or _default_factors())]
        if not built:
            raise ValueError("a product system needs at least one factor")
        self.factors: tuple[ControlAffineSystem, ...] = tuple(built)
        self.state_slices = block_slices([f.state_dim for f in built])
        self.control_slices = block_slices([f.control_dim for f in built])
        self.domain = product_domain([f.domain for f in built])
        self.controls = product_controls([f.controls for f in built])
        self.known_dynamics = all(getattr(f, "known_dynamics", True) for f in built)

    @classmethod
    def copies(cls, system: ControlAffineSystem, count: int) -> "ProductSystem":
        """``count`` copies of one system."""
        return cls([system] * int(count))

    def blocks(self, x: Any) -> list[Any]:
        """The copies' state blocks of a batch ``(..., n)`` (views)."""
        return [x[..., s] for s in self.state_slices]

    def kinematic_rows(self) -> dict[int, int]:
        rows = {}
        for f, s in zip(self.factors, self.state_slices):
            rows.update({s.start + i: s.start + j for i, j in f.kinematic_rows().items()})
        return rows

    def f1(self, x: Tensor) -> Tensor:
        return torch.cat([f.f1(xb) for f, xb in zip(self.factors, self.blocks(x))], dim=-1)

    def f2(self, x: Tensor) -> Tensor:
        blocks = [f.f2(xb) for f, xb in zip(self.factors, self.blocks(x.reshape(-1, self.state_dim)))]
        out = block_diagonal(blocks, self.state_slices, self.control_slices)
        return out.reshape(*x.shape[:-1], self.state_dim, self.control_dim)

    def failure(self, x: Tensor) -> Tensor:
        return torch.stack([f.failure(xb) for f, xb in zip(self.factors, self.blocks(x))], dim=-1).amin(dim=-1)

    def failure_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``min_i l_i`` and its gradient: the active copy's (ties split equally, as ``amin``'s autograd)."""
        x = np.asarray(x, dtype=np.float64)
        parts = [f.failure_np(xb) for f, xb in zip(self.factors, self.blocks(x))]
        values = np.stack([p[0] for p in parts], axis=-1)
        lmin = values.min(axis=-1)
        ties = values == lmin[:, None]
        share = ties / ties.sum(axis=-1, keepdims=True)
        grad = np.concatenate([share[:, i:i + 1] * p[1] for i, p in enumerate(parts)], axis=-1)
        return lmin, grad

    def failure_parts(self, x: Tensor) -> Tensor:
        """The copies' parts side by side, ``(B, sum K_i)``."""
        return torch.cat([f.failure_parts(xb) for f, xb in zip(self.factors, self.blocks(x))], dim=-1)

    def failure_parts_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The copies' parts ``(B, K)`` and their gradients ``(B, K, n)`` (zero outside each copy's block)."""
        x = np.asarray(x, dtype=np.float64)
        values, grads = [], []
        for f, s, xb in zip(self.factors, self.state_slices, self.blocks(x)):
            v, g = f.failure_parts_np(xb)
            full = np.zeros((x.shape[0], v.shape[1], self.state_dim))
            full[:, :, s] = g
            values.append(v)
            grads.append(full)
        return np.concatenate(values, axis=1), np.concatenate(grads, axis=1)

    def step(self, x: Tensor, u: Tensor, dt: float, generator: torch.Generator | None = None) -> Tensor:
        """Each copy's own simulator step (its own noise, lag or payload effects) on its own block."""
        return torch.cat([f.step(xb, u[..., c], dt, generator)
                          for f, xb, c in zip(self.factors, self.blocks(x), self.control_slices)], dim=-1)

    def hold(self, x: Tensor, u: Tensor, dt: float, generator: torch.Generator | None = None,
             max_step: float = HOLD_SUBSTEP) -> Tensor:
        """Each copy's own zero-order hold on its own block (its RK4 or its own simulator, as it would be alone)."""
        return torch.cat([f.hold(xb, u[..., c], dt, generator, max_step)
                          for f, xb, c in zip(self.factors, self.blocks(x), self.control_slices)], dim=-1)

    def params(self) -> dict:
        return {"factors": [f.describe() for f in self.factors]}

    def describe(self) -> dict:
        """The factors' records plus this class's import path (``rebuild_system`` needs no registration)."""
        return product_description([f.describe() for f in self.factors])


__all__ = ["ProductSystem", "block_slices", "product_domain", "product_controls", "product_description", "block_diagonal",
           "IMPORT_PATH"]
