"""Comparison of a learnt value function with a grid solution, from plain arrays.

The reference is a value array on a tensor-product grid (``axes``, one 1-D array a dimension) at the
start of the horizon. It can be handed over as arrays, as a :class:`GridReference`, as a grid value
function object exposing ``axes``/``value`` (duck-typed, so this module does not depend on the grid
package's internals) or as the path of a grid ``.npz`` checkpoint with arrays ``value``, ``axis_0``...
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from torch import Tensor


@dataclass
class GridReference:
    """A reference value ``value[i0, i1, ...]`` at the grid points ``(axes[0][i0], axes[1][i1], ...)``."""

    axes: list[np.ndarray]
    value: np.ndarray
    periodic: tuple[bool, ...] | None = None

    def __post_init__(self) -> None:
        self.axes = [np.asarray(a, dtype=np.float64).reshape(-1) for a in self.axes]
        self.value = np.asarray(self.value, dtype=np.float64)
        shape = tuple(len(a) for a in self.axes)
        if self.value.shape != shape:
            raise ValueError(f"reference value has shape {self.value.shape}, axes give {shape}")
        if self.periodic is None:
            self.periodic = (False,) * len(self.axes)
        self.periodic = tuple(bool(p) for p in self.periodic)

    @property
    def dim(self) -> int:
        return len(self.axes)

    def points(self) -> np.ndarray:
        """All grid states, shape ``(N, n)`` in C order (matching ``value.reshape(-1)``)."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.reshape(-1) for m in mesh], axis=-1)

    @classmethod
    def from_npz(cls, path: str | Path) -> "GridReference":
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)
        except Exception as err:  # noqa: BLE001 - any unreadable file is the same user error
            raise ValueError(f"{path}: not a readable grid .npz ({err})") from err
        if "value" not in data:
            raise ValueError(f"{path}: no 'value' array; not a grid value checkpoint")
        value = data["value"]
        axes = [data[f"axis_{i}"] for i in range(value.ndim) if f"axis_{i}" in data]
        if len(axes) != value.ndim:
            raise ValueError(f"{path}: expected arrays axis_0..axis_{value.ndim - 1}")
        periodic = tuple(bool(p) for p in data["periodic"]) if "periodic" in data else None
        return cls(axes, value, periodic)


def _to_np(a: Any) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a)


def _grid_axes(grid: Any) -> list[np.ndarray] | None:
    """Node coordinates of a grid-like object (``axes_np()`` as :class:`robustreach.grid.Grid`, or ``axes``)."""
    if hasattr(grid, "axes_np"):
        return list(grid.axes_np())
    axes = getattr(grid, "axes", None)
    axes = axes() if callable(axes) else axes
    return None if axes is None else [_to_np(a) for a in axes]


def as_reference(ref: Any) -> GridReference:
    """Accept a :class:`GridReference`, a grid ``.npz`` path, ``(axes, value[, periodic])``,
    ``(GridSolution or value array, Grid)`` or a grid value object (``.grid`` and ``.value_grid``)."""
    if isinstance(ref, GridReference):
        return ref
    if isinstance(ref, (str, Path)):
        return GridReference.from_npz(ref)
    if isinstance(ref, (tuple, list)) and len(ref) == 2 and _grid_axes(ref[1]) is not None and not isinstance(ref[1], (list, np.ndarray)):
        solution, grid = ref
        value = getattr(solution, "value", solution)
        return GridReference(_grid_axes(grid), _to_np(value), getattr(grid, "periodic", None))
    if isinstance(ref, (tuple, list)) and len(ref) in (2, 3):
        return GridReference(*ref)
    grid = getattr(ref, "grid", None)
    value = getattr(ref, "value_grid", None)
    if grid is not None and value is not None and _grid_axes(grid) is not None:
        return GridReference(_grid_axes(grid), _to_np(value), getattr(grid, "periodic", None))
    raise TypeError(f"cannot use {type(ref).__name__} as a grid reference; give arrays, a GridReference, "
                    "(solution, grid), a GridValue or a .npz path")


def safe_set_metrics(net_value: np.ndarray, ref_value: np.ndarray, level: float = 0.0) -> dict[str, float]:
    """Compare ``{V_net > level}`` with ``{V_ref > 0}`` on the same points.

    ``iou``: |N & G| / |N | G|; ``false_safe``: |N \\ G| / |N| (network safe, grid unsafe);
    ``recovered``: |N & G| / |G|; ``value_mse``: mean squared value difference over all points.
    Empty sets give 0 shares (and IoU 1 when both are empty).
    """
    from ..evaluate.metrics import false_safe, iou

    net_value, ref_value = np.asarray(net_value, np.float64).reshape(-1), np.asarray(ref_value, np.float64).reshape(-1)
    if net_value.shape != ref_value.shape:
        raise ValueError(f"value arrays differ in size: {net_value.shape} vs {ref_value.shape}")
    n, g = net_value > level, ref_value > 0
    return {
        "iou": iou(n, g),
        "false_safe": false_safe(n, g),
        "recovered": float(np.sum(n & g)) / float(np.sum(g)) if g.any() else 0.0,
        "value_mse": float(np.mean((net_value - ref_value) ** 2)),
    }


def slice_for_plot(ref: GridReference, net_value: np.ndarray, slice_index: Sequence[int] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The first two axes and 2-D slices of the reference and network values (other dims at their middle)."""
    net = np.asarray(net_value).reshape(ref.value.shape)
    idx: list[Any] = [slice(None), slice(None)]
    rest = list(slice_index) if slice_index is not None else [len(a) // 2 for a in ref.axes[2:]]
    idx += rest
    return ref.axes[0], ref.axes[1], ref.value[tuple(idx)], net[tuple(idx)]


def zero_level_figure(ref: GridReference, net_value: np.ndarray, level: float = 0.0, names: Sequence[str] | None = None,
                      title: str = ""):
    """A matplotlib figure with the grid's and the network's zero level sets (a 2-D slice for n > 2)."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if ref.dim < 2:
        raise ValueError("the level-set picture needs at least two state dimensions")
    a0, a1, g, n = slice_for_plot(ref, net_value)
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.contourf(a0, a1, (g > 0).T.astype(float), levels=[0.5, 1.5], colors=["#cfe8cf"])
    ax.contour(a0, a1, g.T, levels=[0.0], colors=["green"], linewidths=1.5)
    ax.contour(a0, a1, n.T, levels=[level], colors=["red"], linewidths=1.2, linestyles="--")
    names = list(names) if names else ["x0", "x1"]
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title or "safe set: grid (green, shaded) vs network (red, dashed)", fontsize=9)
    fig.tight_layout()
    return fig
