"""Failure sets built from primitives: one formula gives ``l(x)`` and ``grad l(x)``, for torch and numpy.

A :class:`FailureSet` is "leave any keep-in region or enter any keep-out region":
``l(x) = min_k margin_k(x)``, negative exactly on the failure set. Each primitive writes its margin and
its gradient once, in array-namespace form (``xp`` is ``torch`` or ``numpy``, as in
:mod:`robustreach.hamiltonian`), so the solvers' torch failure function and the filter's float64 numpy
fast path cannot drift apart. At kinks the gradients follow torch autograd's conventions:
``d|t|/dt = 0`` at 0, the norm's gradient is 0 at the centre, and ties of the minimum share the
gradient equally (``amin``'s rule; for two margins that is torch.minimum's half each).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..arrays import namespace

Array = Any  # a torch Tensor or a numpy array of shape (..., n)


def _xp(a: Any):
    return np if type(a) is np.ndarray else namespace(a)  # torch only for a tensor (never imported here)


@dataclass(frozen=True)
class Periodicity:
    """The periodic state columns and their ``[lo, hi)`` ranges; wrapping is a shift (derivative 1)."""

    lo: tuple[float, ...]
    width: tuple[float, ...]
    periodic: tuple[bool, ...]

    def column(self, x: Array, i: int) -> Array:
        """State ``i`` of the batch, wrapped into ``[lo, hi)`` where it is periodic."""
        c = x[..., i]
        if not self.periodic[i]:
            return c
        return self.lo[i] + _xp(x).remainder(c - self.lo[i], self.width[i])


class Margin(ABC):
    """One primitive: a margin that is negative exactly where it is violated."""

    @abstractmethod
    def value_and_gradient(self, x: Array, wrap: Periodicity, grad: bool) -> tuple[Array, Array | None]:
        """``(margin (...,), d margin / dx (..., n) or None)`` in ``x``'s namespace and dtype."""

    @abstractmethod
    def spec(self, names: Sequence[str]) -> dict:
        """The declaration entry this primitive came from (state names instead of indices)."""


@dataclass(frozen=True)
class Bound(Margin):
    """A bound on one state: ``abs_le`` (``c - |x_i|``), ``le`` (``c - x_i``) or ``ge`` (``x_i - c``)."""

    index: int
    kind: str
    bound: float

    def __post_init__(self) -> None:
        if self.kind not in ("abs_le", "le", "ge"):
            raise ValueError(f"unknown bound kind {self.kind!r}; expected abs_le, le or ge")

    def value_and_gradient(self, x: Array, wrap: Periodicity, grad: bool) -> tuple[Array, Array | None]:
        xp, t = _xp(x), wrap.column(x, self.index)
        if self.kind == "abs_le":
            value, slope = self.bound - xp.abs(t), -xp.sign(t)
        elif self.kind == "le":
            value, slope = self.bound - t, -xp.ones_like(t)
        else:
            value, slope = t - self.bound, xp.ones_like(t)
        if not grad:
            return value, None
        g = xp.zeros_like(x)
        g[..., self.index] = slope
        return value, g

    def spec(self, names: Sequence[str]) -> dict:
        return {"state": names[self.index], self.kind: self.bound}


@dataclass(frozen=True)
class Ball(Margin):
    """A disc/ball on some states: keep out (``|x_S - c| - r``) or keep in (``r - |x_S - c|``)."""

    indices: tuple[int, ...]
    center: tuple[float, ...]
    radius: float
    keep_out: bool = True

    def __post_init__(self) -> None:
        if len(self.indices) != len(self.center):
            raise ValueError(f"a ball on {len(self.indices)} states needs a centre of that length, got {self.center}")
        if not self.radius > 0:
            raise ValueError(f"a ball's radius must be positive, got {self.radius}")

    def value_and_gradient(self, x: Array, wrap: Periodicity, grad: bool) -> tuple[Array, Array | None]:
        xp = _xp(x)
        d = xp.stack([wrap.column(x, i) - c for i, c in zip(self.indices, self.center)], -1)
        dist = np.linalg.norm(d, axis=-1) if xp is np else xp.linalg.vector_norm(d, dim=-1)
        sign = 1.0 if self.keep_out else -1.0
        value = sign * (dist - self.radius)
        if not grad:
            return value, None
        safe = xp.where(dist > 0, dist, xp.ones_like(dist))  # autograd: the norm's gradient is 0 at 0
        unit = xp.where((dist > 0)[..., None], d / safe[..., None], xp.zeros_like(d))
        g = xp.zeros_like(x)
        g[..., list(self.indices)] = sign * unit
        return value, g

    def spec(self, names: Sequence[str]) -> dict:
        return {"states": [names[i] for i in self.indices], "center": list(self.center), "radius": self.radius}


@dataclass(frozen=True)
class ChainHeight(Margin):
    """Keep the tip of a planar chain of hinged links high: ``sum_k L_k cos(phi_k) - c`` with
    ``phi_k = theta_1 + ... + theta_k`` (each hinge's angle relative to the link below, 0 = upright).

    MuJoCo's double pendulum on a cart terminates when its tip is at height ``<= 1`` m: links of 0.6 m on
    ``theta1, theta2`` with ``c = 1``. The margin is in metres of height, not a distance to the set.
    """

    indices: tuple[int, ...]
    lengths: tuple[float, ...]
    height: float

    def __post_init__(self) -> None:
        if not self.indices or len(self.indices) != len(self.lengths):
            raise ValueError(f"a chain needs one length per hinge angle, got {len(self.indices)} angles and "
                             f"lengths {self.lengths}")
        if not all(length > 0 for length in self.lengths):
            raise ValueError(f"a chain's link lengths must be positive, got {self.lengths}")

    def value_and_gradient(self, x: Array, wrap: Periodicity, grad: bool) -> tuple[Array, Array | None]:
        xp = _xp(x)
        phi = xp.cumsum(xp.stack([wrap.column(x, i) for i in self.indices], -1), -1)
        lengths = xp.asarray(self.lengths, dtype=x.dtype) if xp is np else x.new_tensor(self.lengths)
        value = (lengths * xp.cos(phi)).sum(-1) - self.height
        if not grad:
            return value, None
        # d/d theta_j of sum_k L_k cos(phi_k) = -sum_{k >= j} L_k sin(phi_k): a reversed cumulative sum.
        rise = -(lengths * xp.sin(phi))
        tail = xp.flip(xp.cumsum(xp.flip(rise, -1), -1), -1) if xp is np else rise.flip(-1).cumsum(-1).flip(-1)
        g = xp.zeros_like(x)
        for k, i in enumerate(self.indices):
            g[..., i] = g[..., i] + tail[..., k]
        return value, g

    def spec(self, names: Sequence[str]) -> dict:
        return {"chain": [names[i] for i in self.indices], "lengths": list(self.lengths), "height_ge": self.height}


class FailureSet:
    """``l(x) = min`` over keep-in margins and keep-out margins; ``l < 0`` exactly on the failure set.

    Call it on a torch batch for the solvers (differentiable by autograd), or use
    :meth:`value_and_gradient` on a float64 numpy batch for the closed-form gradient.
    """

    def __init__(self, keep_in: Sequence[Margin], keep_out: Sequence[Margin], lo: Sequence[float],
                 hi: Sequence[float], periodic: Sequence[bool]) -> None:
        self.keep_in, self.keep_out = tuple(keep_in), tuple(keep_out)
        self.margins = self.keep_in + self.keep_out
        if not self.margins:
            raise ValueError("a failure set needs at least one keep-in or keep-out primitive")
        self.wrap = Periodicity(tuple(float(a) for a in lo), tuple(float(b) - float(a) for a, b in zip(lo, hi)),
                                tuple(bool(p) for p in periodic))
        self.dim = len(self.wrap.lo)

    def __call__(self, x: Array) -> Array:
        """``l(x)``, shape ``(...,)``."""
        return self.value_and_gradient(x, grad=False)[0]

    def value_and_gradient(self, x: Array, grad: bool = True) -> tuple[Array, Array | None]:
        """``(l (...,), grad l (..., n))``; ties of the minimum share the gradient equally."""
        if len(self.margins) == 1:
            return self.margins[0].value_and_gradient(x, self.wrap, grad)
        xp = _xp(x)
        values, grads = self.parts(x, grad)
        value = values.min(-1) if xp is np else values.amin(-1)
        if not grad:
            return value, None
        tied = (values == value[..., None]) * xp.ones_like(values)  # as floats of the batch's dtype
        weight = tied / tied.sum(-1)[..., None]
        return value, (grads * weight[..., :, None]).sum(-2)  # grads (..., k, n)

    def parts(self, x: Array, grad: bool = False) -> tuple[Array, Array | None]:
        """Each primitive's margin ``(..., K)`` (their minimum is ``l``) and, with ``grad``, their
        gradients ``(..., K, n)``, in ``x``'s namespace."""
        parts = [m.value_and_gradient(x, self.wrap, grad) for m in self.margins]
        xp = _xp(x)
        values = xp.stack([v for v, _ in parts], -1)
        return values, (xp.stack([g for _, g in parts], -2) if grad else None)

    def numpy(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``failure_np``: value and gradient of a float64 numpy batch."""
        value, g = self.value_and_gradient(np.asarray(x, dtype=np.float64), grad=True)
        return value, g

    def spec(self, names: Sequence[str]) -> dict:
        """``{"keep_in": [...], "keep_out": [...]}`` as a declaration writes them."""
        return {"keep_in": [m.spec(names) for m in self.keep_in], "keep_out": [m.spec(names) for m in self.keep_out]}


__all__ = ["FailureSet", "Margin", "Bound", "Ball", "ChainHeight", "Periodicity"]
