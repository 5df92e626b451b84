"""Comparison of a learnt value function with a reference solution: reference states and their values.

A :class:`Reference` is a set of states with the reference value at each. It is built from any
:class:`~robustreach.value.ValueFunction` (a grid solve, the exact product reference; loaded with
:func:`robustreach.checkpoints.load_value` by the caller) by sampling states uniformly over its solved
box, or from arrays on a tensor-product grid (:class:`GridReference`). Several named references can be
validated at once (e.g. uniform states and states near the boundary).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from ..value import ValueFunction


@dataclass
class Reference:
    """Reference values ``value[k]`` at states ``states[k]`` (float64 arrays ``(N,)`` and ``(N, n)``).

    ``function``: the reference value function, when there is one (used to draw level-set pictures).
    """

    states: np.ndarray
    value: np.ndarray
    function: ValueFunction | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, dtype=np.float64)
        self.value = np.asarray(self.value, dtype=np.float64).reshape(-1)
        if self.states.ndim != 2 or self.states.shape[0] != self.value.shape[0]:
            raise ValueError(f"reference states {self.states.shape} and values {self.value.shape} disagree")

    @property
    def dim(self) -> int:
        return int(self.states.shape[1])

    def points(self) -> np.ndarray:
        return self.states

    @classmethod
    def sample(cls, function: ValueFunction, count: int = 40_000, seed: int = 0) -> "Reference":
        """``count`` states uniform over ``function``'s solved box, with its values there."""
        lo, hi = function.solved_box()
        g = torch.Generator().manual_seed(seed)
        x = torch.as_tensor(lo, dtype=torch.float32) + torch.rand(count, len(lo), generator=g) * torch.as_tensor(
            hi - lo, dtype=torch.float32)
        return cls(x.double().numpy(), _to_np(function.value(x)), function)


class GridReference(Reference):
    """A reference on a tensor-product grid: ``value[i0, i1, ...]`` at ``(axes[0][i0], axes[1][i1], ...)``.

    ``value`` holds the flattened values (C order, matching :meth:`points`); ``grid_value`` the grid-shaped.
    """

    def __init__(self, axes: Sequence[Any], value: Any, periodic: Sequence[bool] | None = None) -> None:
        self.axes = [np.asarray(_to_np(a), dtype=np.float64).reshape(-1) for a in axes]
        self.grid_value = np.asarray(_to_np(value), dtype=np.float64)
        shape = tuple(len(a) for a in self.axes)
        if self.grid_value.shape != shape:
            raise ValueError(f"reference value has shape {self.grid_value.shape}, axes give {shape}")
        self.periodic = tuple(bool(p) for p in periodic) if periodic is not None else (False,) * len(shape)
        mesh = np.meshgrid(*self.axes, indexing="ij")
        super().__init__(np.stack([m.reshape(-1) for m in mesh], axis=-1), self.grid_value.reshape(-1), None)


def _to_np(a: Any) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a)


def as_reference(ref: Any) -> Reference:
    """A :class:`Reference` from itself, a :class:`ValueFunction` (states sampled uniformly over its solved
    box), ``(axes, value[, periodic])`` arrays, or ``(solution, grid)`` of a grid solve.

    Files are read by the caller (``robustreach.checkpoints.load_value``), never here.
    """
    if isinstance(ref, Reference):
        return ref
    if isinstance(ref, ValueFunction):
        return Reference.sample(ref)
    if isinstance(ref, (tuple, list)) and len(ref) == 2 and hasattr(ref[1], "axes_np"):
        solution, grid = ref
        return GridReference(grid.axes_np(), getattr(solution, "value", solution), grid.periodic)
    if isinstance(ref, (tuple, list)) and len(ref) in (2, 3):
        return GridReference(*ref)
    raise TypeError(f"cannot use {type(ref).__name__} as a reference; give a ValueFunction (load a checkpoint "
                    "with robustreach.checkpoints.load_value), a Reference, (axes, value) or (solution, grid)")


def as_references(ref: Any) -> dict[str, Reference]:
    """Named references: a mapping ``{name: reference}``, or one reference named ``reference``."""
    if isinstance(ref, dict):
        return {str(k): as_reference(v) for k, v in ref.items()}
    return {"reference": as_reference(ref)}


def safe_set_metrics(net_value: np.ndarray, ref_value: np.ndarray, level: float = 0.0) -> dict[str, float]:
    """Compare ``{V_net > level}`` with ``{V_ref > 0}`` on the same points.

    ``iou``, ``false_safe`` (network safe, reference unsafe, as a share of the network's set) and
    ``recovered`` are :mod:`robustreach.evaluate.metrics`' (its one empty-set rule); ``value_mse`` is the
    mean squared value difference over all points.
    """
    from ..evaluate.metrics import false_safe, iou, safe_set_recovered

    net_value, ref_value = np.asarray(net_value, np.float64).reshape(-1), np.asarray(ref_value, np.float64).reshape(-1)
    if net_value.shape != ref_value.shape:
        raise ValueError(f"value arrays differ in size: {net_value.shape} vs {ref_value.shape}")
    n, g = net_value > level, ref_value > 0
    return {"iou": iou(n, g), "false_safe": false_safe(n, g), "recovered": safe_set_recovered(n, g),
            "value_mse": float(np.mean((net_value - ref_value) ** 2))}


def slice_states(ref: Reference, resolution: int = 121, dims: tuple[int, int] = (0, 1)) -> tuple[np.ndarray, ...]:
    """A ``resolution^2`` mesh over two state dims (the others at the middle of the reference's box)."""
    lo, hi = ref.states.min(axis=0), ref.states.max(axis=0)
    a0, a1 = (np.linspace(lo[d], hi[d], resolution) for d in dims)
    mesh = np.meshgrid(a0, a1, indexing="ij")
    x = np.tile((lo + hi) / 2, (resolution * resolution, 1))
    x[:, dims[0]], x[:, dims[1]] = mesh[0].reshape(-1), mesh[1].reshape(-1)
    return a0, a1, x


def zero_level_figure(ref: Reference, net_value_fn: Any, level: float = 0.0, names: Sequence[str] | None = None,
                      title: str = ""):
    """Both zero level sets on a slice through the first two state dims (others at the box's middle).

    ``net_value_fn`` maps states ``(N, n)`` (float64 numpy) to the network's values. The reference is
    evaluated on the slice through its ``function`` (or, for a 2-D grid reference, its own grid).
    """
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if ref.dim < 2:
        raise ValueError("the level-set picture needs at least two state dimensions")
    if isinstance(ref, GridReference) and ref.dim == 2:
        a0, a1, x = ref.axes[0], ref.axes[1], ref.states
        g = ref.grid_value
    elif ref.function is not None:
        a0, a1, x = slice_states(ref)
        g = _to_np(ref.function.value(torch.as_tensor(x, dtype=torch.float32))).reshape(len(a0), len(a1))
    else:
        raise ValueError("this reference has no function or 2-D grid to draw a slice from")
    n = np.asarray(net_value_fn(x)).reshape(len(a0), len(a1))
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.contourf(a0, a1, (g > 0).T.astype(float), levels=[0.5, 1.5], colors=["#cfe8cf"])
    ax.contour(a0, a1, g.T, levels=[0.0], colors=["green"], linewidths=1.5)
    ax.contour(a0, a1, n.T, levels=[level], colors=["red"], linewidths=1.2, linestyles="--")
    names = list(names) if names else ["x0", "x1"]
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title or "safe set: reference (green, shaded) vs network (red, dashed)", fontsize=9)
    fig.tight_layout()
    return fig


__all__ = ["Reference", "GridReference", "as_reference", "as_references", "safe_set_metrics", "zero_level_figure"]
