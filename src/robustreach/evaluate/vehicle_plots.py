"""Figures of planar vehicles in an arena: safe-set boundaries on an x-y slice, trajectories, interventions.

The TurtleBot study draws its three figures with these; any vehicle with ``arena_x``/``arena_y`` works.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..simulation import RolloutResult
from ..systems import ControlAffineSystem


@dataclass(frozen=True)
class SetStyle:
    """Colour, line style and legend label of each named set (``truth`` is shaded, not outlined)."""

    colors: dict = field(default_factory=lambda: {
        "ours": "tab:blue", "ours_uncertified": "tab:purple", "ours_grid": "tab:cyan", "calibrated": "tab:green",
        "mean": "tab:orange", "dubins": "tab:red"})
    lines: dict = field(default_factory=lambda: {"ours_grid": "--", "ours_uncertified": ":"})
    labels: dict = field(default_factory=lambda: {
        "ours": "ours (neural, certified)", "ours_uncertified": "ours (neural, before certification)",
        "ours_grid": "ours (4-D grid check)", "calibrated": "calibrated (grid)", "mean": "mean dynamics",
        "dubins": "Dubins3D", "truth": "true vehicle (simulation only)"})


def slice_states(xs: np.ndarray, ys: np.ndarray, theta: float, omega: float):
    """The x-y mesh at fixed heading and yaw rate, ``(len(xs) * len(ys), 4)`` float32 tensor (x major)."""
    import torch

    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, theta), np.full(X.size, omega)], -1)
    return torch.as_tensor(pts, dtype=torch.float32)


def draw_arena(ax, system: ControlAffineSystem) -> None:
    from matplotlib.patches import Rectangle

    hx, hy = system.arena_x / 2, system.arena_y / 2
    ax.add_patch(Rectangle((-hx, -hy), 2 * hx, 2 * hy, fill=False, color="k", lw=1.5, ls="--"))
    ax.set_aspect("equal")


def sets_panel(ax, xs, ys, planes: dict[str, np.ndarray], system: ControlAffineSystem, title: str,
               style: "SetStyle | None" = None) -> None:
    """Each set's boundary ``{V = 0}`` on the x-y slice in its own colour; the true set (if given) shaded."""
    import warnings

    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    style = style or SetStyle()
    COLORS, STYLES, LABELS = style.colors, style.lines, style.labels
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    handles = []
    if "truth" in planes:
        ax.contourf(X, Y, (planes["truth"] > 0).astype(float), levels=[0.5, 1.5], colors=["0.88"])
        handles.append(Patch(facecolor="0.88", label=LABELS["truth"]))
    for key in sorted((k for k in planes if k != "truth"), key=lambda k: list(COLORS).index(k) if k in COLORS else 99):
        plane = planes[key]
        with warnings.catch_warnings():  # a set that fills or misses the slice has no boundary
            warnings.simplefilter("ignore")
            ax.contour(X, Y, plane, levels=[0.0], colors=[COLORS.get(key, "k")], linewidths=1.8,
                       linestyles=STYLES.get(key, "-"))
        handles.append(Line2D([], [], color=COLORS.get(key, "k"), lw=1.8, ls=STYLES.get(key, "-"), label=LABELS.get(key, key)))
    draw_arena(ax, system)
    handles.append(Line2D([], [], color="k", ls="--", lw=1.5, label="arena walls"))
    ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.set_xlabel("px [m]")
    ax.set_ylabel("py [m]")
    ax.set_title(title, fontsize=10)


def draw_trajectory(ax, result: RolloutResult, row: int, color: str, start_marker: str,
                interventions: bool = False) -> None:
    """One rollout in the x-y plane: start marker, path, where the filter acted, a cross where it left."""
    steps = int(result.active[row].sum()) + 1
    xy = result.states[row, :steps, :2].numpy()
    ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.2)
    ax.plot(xy[0, 0], xy[0, 1], start_marker, color=color, ms=9, mec="k")
    if interventions and result.interventions is not None:
        iv = result.interventions[row, : steps - 1].numpy()
        ax.plot(xy[:-1][~iv, 0], xy[:-1][~iv, 1], ".", ms=2.5, color="0.35")
        ax.plot(xy[:-1][iv, 0], xy[:-1][iv, 1], "o", ms=4, color="mediumaquamarine", mec="none")
    if bool(result.failed[row]):
        ax.plot(xy[-1, 0], xy[-1, 1], "x", ms=11, mew=3, color="red")


def extend_legend(ax, extra: list) -> None:
    """The safe-set entries plot_safe_sets made, plus ``extra`` handles, outside the axes."""
    old = ax.get_legend()
    handles = (list(old.legend_handles) if old is not None else []) + extra
    ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))


__all__ = ["SetStyle", "slice_states", "draw_arena", "sets_panel", "draw_trajectory", "extend_legend"]
