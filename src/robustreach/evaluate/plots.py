"""Safe-set and trajectory figures (matplotlib, no pyplot: works headless and in any backend).

Every function draws on ``ax`` if given (else on a new Figure) and returns the Figure; save it with
``fig.savefig(path)``.
"""
from __future__ import annotations

import warnings
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..systems.base import StateDomain
from .metrics import as_mask
from .rollouts import RolloutResult

_COLORS = ("tab:blue", "tab:orange", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def _np(a: Any) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def _axes_of(grid: Any) -> list[np.ndarray]:
    """Node coordinates per dimension from a :class:`~robustreach.grid.Grid` or a list of 1-D arrays."""
    if hasattr(grid, "axes_np"):
        return [np.asarray(a, np.float64) for a in grid.axes_np()]
    return [np.asarray(a, np.float64).ravel() for a in grid]


def _new_ax(ax: Axes | None) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=(5.5, 4.5), layout="constrained")
    return fig, fig.add_subplot()


def _labels(names: Sequence[str] | None, domain: StateDomain | None, ndim: int) -> list[str]:
    if names is not None:
        return list(names)
    if domain is not None:
        return list(domain.names)
    return [f"x{i}" for i in range(ndim)]


def slice_index(axes: list[np.ndarray], dims: tuple[int, int], slice_at: Mapping[int, float] | None) -> tuple:
    """Index that keeps ``dims`` whole and fixes every other dimension at the node nearest ``slice_at[d]``
    (default: the middle of that axis)."""
    slice_at = dict(slice_at or {})
    unknown = set(slice_at) - set(range(len(axes)))
    if unknown or set(slice_at) & set(dims):
        raise ValueError(f"slice_at must name dimensions other than the plotted {dims}, got {sorted(slice_at)}")
    index: list[Any] = []
    for d, a in enumerate(axes):
        if d in dims:
            index.append(slice(None))
        else:
            target = slice_at.get(d, 0.5 * (a[0] + a[-1]))
            index.append(int(np.argmin(np.abs(a - target))))
    return tuple(index)


def _plane(array: Any, shape: tuple[int, ...], index: tuple, dims: tuple[int, int], what: str) -> np.ndarray:
    a = _np(array)
    if a.shape != shape:
        raise ValueError(f"{what} has shape {a.shape}, the grid {shape}")
    plane = a[index]
    return plane if dims[0] < dims[1] else plane.T  # rows follow dims[0]


def plot_safe_sets(grid: Any, values: Mapping[str, Any], truth: Any = None, ax: Axes | None = None,
                   dims: tuple[int, int] = (0, 1), slice_at: Mapping[int, float] | None = None,
                   level: float | Mapping[str, float] = 0.0, truth_level: float = 0.0,
                   domain: StateDomain | None = None, names: Sequence[str] | None = None,
                   title: str | None = None) -> Figure:
    """Each method's safe-set boundary ``{V = level}`` over the shaded ground-truth safe set.

    grid: a :class:`~robustreach.grid.Grid` (or node coordinates per dimension); values: method name ->
    value array of the grid's shape; truth: a boolean mask or value array (safe where ``> truth_level``).
    For more than two dimensions, ``dims`` are drawn and the others are fixed at the nodes nearest
    ``slice_at`` (default: the middle). Axis labels come from ``names`` or ``domain.names``.
    """
    axes = _axes_of(grid)
    shape = tuple(len(a) for a in axes)
    if len(set(dims)) != 2 or not all(0 <= d < len(axes) for d in dims):
        raise ValueError(f"dims must be two distinct dimensions of the {len(axes)}-D grid, got {dims}")
    index = slice_index(axes, dims, slice_at)
    fig, ax = _new_ax(ax)
    X, Y = np.meshgrid(axes[dims[0]], axes[dims[1]], indexing="ij")
    handles: list[Any] = []
    if truth is not None:
        t = _np(truth)
        mask = as_mask(t) if t.dtype == bool else as_mask(t, truth_level)
        plane = _plane(mask, shape, index, dims, "truth").astype(float)
        ax.contourf(X, Y, plane, levels=[0.5, 1.5], colors=["0.85"])
        handles.append(Patch(facecolor="0.85", label="ground truth safe set"))
    for k, (name, v) in enumerate(values.items()):
        lv = level[name] if isinstance(level, Mapping) else level
        plane = _plane(v, shape, index, dims, f"values[{name!r}]")
        color = _COLORS[k % len(_COLORS)]
        with warnings.catch_warnings():  # a set that fills or misses the slice has no boundary to draw
            warnings.simplefilter("ignore")
            ax.contour(X, Y, plane, levels=[lv], colors=[color], linewidths=1.6)
        handles.append(Line2D([], [], color=color, lw=1.6, label=name))
    labels = _labels(names, domain, len(axes))
    ax.set_xlabel(labels[dims[0]])
    ax.set_ylabel(labels[dims[1]])
    ax.set_xlim(axes[dims[0]][0], axes[dims[0]][-1])
    ax.set_ylim(axes[dims[1]][0], axes[dims[1]][-1])
    if len(axes) > 2:
        fixed = ", ".join(f"{labels[d]} = {axes[d][i]:.3g}" for d, i in enumerate(index) if isinstance(i, int))
        title = f"{title + ' ' if title else ''}({fixed})"
    if title:
        ax.set_title(title)
    if handles:
        ax.legend(handles=handles, loc="best", fontsize="small")
    return fig


def _break_wraps(xy: np.ndarray, periods: tuple[float | None, float | None]) -> np.ndarray:
    """Insert NaN rows where a periodic coordinate wraps, so the line does not cross the whole plot."""
    jump = np.zeros(len(xy) - 1, bool)
    for c, period in enumerate(periods):
        if period is not None:
            jump |= np.abs(np.diff(xy[:, c])) > 0.5 * period
    if not jump.any():
        return xy
    return np.insert(xy, np.flatnonzero(jump) + 1, np.nan, axis=0)


def plot_rollouts(result: RolloutResult, ax: Axes | None = None, dims: tuple[int, int] = (0, 1),
                  grid: Any = None, values: Mapping[str, Any] | None = None, truth: Any = None,
                  domain: StateDomain | None = None, names: Sequence[str] | None = None,
                  max_trajectories: int = 200, slice_at: Mapping[int, float] | None = None,
                  title: str | None = None) -> Figure:
    """Trajectories (projected on ``dims``) over the safe sets, failures as red crosses, interventions as dots.

    With ``grid`` and ``values`` / ``truth`` the safe sets are drawn first (:func:`plot_safe_sets`).
    ``domain`` gives labels and breaks lines where a periodic coordinate wraps.
    """
    fig, ax = _new_ax(ax)
    if grid is not None and (values or truth is not None):
        plot_safe_sets(grid, values or {}, truth, ax=ax, dims=dims, slice_at=slice_at, domain=domain, names=names)
    states = _np(result.states)
    lengths = _np(result.active).sum(1) + 1  # states up to where integration stopped
    periods = tuple((domain.hi[d] - domain.lo[d]) if domain is not None and domain.periodic[d] else None for d in dims)
    shown = np.arange(min(max_trajectories, len(states)))
    failed = _np(result.failed)
    for i in shown:
        xy = _break_wraps(states[i, : lengths[i]][:, list(dims)], periods)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:red" if failed[i] else "tab:green", lw=0.8, alpha=0.7)
    ax.plot(states[shown, 0, dims[0]], states[shown, 0, dims[1]], "o", ms=2.5, color="k", label="start")
    handles = [Line2D([], [], color="tab:green", lw=0.8, label="safe trajectory"),
               Line2D([], [], color="tab:red", lw=0.8, label="failed trajectory"),
               Line2D([], [], marker="o", ls="", ms=2.5, color="k", label="start")]
    if failed[shown].any():
        rows = shown[failed[shown]]
        at = np.minimum(lengths[rows] - 1, states.shape[1] - 1)
        ax.plot(states[rows, at, dims[0]], states[rows, at, dims[1]], "x", ms=7, mew=2, color="tab:red")
        handles.append(Line2D([], [], marker="x", ls="", ms=7, mew=2, color="tab:red", label="failure"))
    if result.interventions is not None:
        iv = _np(result.interventions)[shown]
        r, k = np.nonzero(iv)
        if r.size:
            ax.plot(states[shown[r], k, dims[0]], states[shown[r], k, dims[1]], ".", ms=3, color="tab:orange")
            handles.append(Line2D([], [], marker=".", ls="", ms=5, color="tab:orange", label="filter intervened"))
    labels = _labels(names, domain, states.shape[-1])
    ax.set_xlabel(labels[dims[0]])
    ax.set_ylabel(labels[dims[1]])
    if title:
        ax.set_title(title)
    old = ax.get_legend()
    extra = list(old.legend_handles) if old is not None else []
    ax.legend(handles=extra + handles, loc="best", fontsize="small")
    return fig


__all__ = ["plot_safe_sets", "plot_rollouts", "slice_index"]


def plot_ablation(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], labels: Mapping[str, str] | None = None,
                  recovered_for: Sequence[str] | None = None, false_safe_for: Sequence[str] = ("mean",)) -> Figure:
    """Percent safe set recovered over the number of training samples M (mean and min-max band over seeds),
    beside the false-safe share of the methods in ``false_safe_for``.

    rows: one mapping per (M, seed) with ``"M"`` and, per method, ``{"recovered": r, "false_safe": f}``.
    """
    labels = labels or {}
    recovered_for = list(recovered_for or [m for m in methods if m not in false_safe_for])
    sizes = sorted({int(r["M"]) for r in rows})
    fig = Figure(figsize=(10, 4))
    ax_r, ax_f = fig.subplots(1, 2)

    def band(ax: Axes, method: str, key: str, color: str) -> None:
        per_m = [np.array([r[method][key] for r in rows if int(r["M"]) == m]) * 100 for m in sizes]
        mean = np.array([v.mean() for v in per_m])
        ax.plot(sizes, mean, "o-", color=color, label=labels.get(method, method))
        ax.fill_between(sizes, [v.min() for v in per_m], [v.max() for v in per_m], color=color, alpha=0.2)

    for i, m in enumerate(recovered_for):
        band(ax_r, m, "recovered", _COLORS[i % len(_COLORS)])
    for i, m in enumerate(false_safe_for):
        band(ax_f, m, "false_safe", _COLORS[(i + len(recovered_for)) % len(_COLORS)])
    seeds = max(sum(1 for r in rows if int(r["M"]) == m) for m in sizes)
    for ax, what in ((ax_r, "safe set recovered [%]"), (ax_f, "false-safe share of the set [%]")):
        ax.set_xscale("log")
        ax.set_xticks(sizes, [str(s) for s in sizes])
        ax.set_xlabel("training samples M")
        ax.set_ylabel(what)
        ax.grid(alpha=0.3)
        ax.legend()
    ax_r.set_title(f"recovered (mean, min-max over {seeds} seed{'s' if seeds > 1 else ''})")
    ax_f.set_title("false safe (outside the ground truth)")
    fig.tight_layout()
    return fig
