"""The TurtleBot study's three figures: which starts to show, their closed loops, and the drawing."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from torch import Tensor

from ..evaluate.vehicle_plots import SetStyle, draw_trajectory, extend_legend, sets_panel, slice_states
from ..files import save_figure
from ..simulation import RolloutResult
from ..systems import ControlAffineSystem
from ..value import ValueFunction
from .common import closed_loop, values_on
from .turtlebot_config import TurtleBotEvalConfig, TurtleBotStudyConfig

STYLE = SetStyle()


def vehicle_loop(plant: ControlAffineSystem, value: ValueFunction, starts: Tensor, ev: TurtleBotEvalConfig,
                 filtered: bool, seed: int) -> RolloutResult:
    """The true vehicle from ``starts``: the value's safety controller ``u*`` throughout (``filtered=False``)
    or the nominal ``u = 0`` filtered least-restrictively (switch to ``u*`` when ``V <= level + threshold``)."""
    return closed_loop(plant, value, starts, ev.dt, ev.duration, nominal=[0.0] if filtered else None,
                       threshold=ev.filter_threshold, seed=seed)


def pick_spread(candidates: np.ndarray, score: np.ndarray, count: int, spacing: float) -> np.ndarray:
    """Indices of up to ``count`` candidates, best ``score`` first, each ``spacing`` apart (x-y)."""
    chosen: list[int] = []
    for i in np.argsort(-score):
        if all(np.hypot(*(candidates[i, :2] - candidates[j, :2])) >= spacing for j in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return np.asarray(chosen, dtype=int)


def make_figures(values: dict[str, ValueFunction], vehicle: ControlAffineSystem, cfg: TurtleBotStudyConfig,
                 out: Path, log=print) -> dict:
    """``safe_sets.png``, ``rollouts.png`` and ``filtering.png`` on the x-y slice at ``slice_theta``,
    ``slice_omega``; returns what the figures' rollouts did. ``values``: ``ours``, ``mean``, ``dubins``
    (lifted to 4-D), optionally ``ours_grid`` and ``truth``."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    ev = cfg.evaluation
    # Figures on the x-y slice at theta = slice_theta, omega = slice_omega.
    hx, hy = vehicle.arena_x / 2, vehicle.arena_y / 2
    xs, ys = np.linspace(-hx - 0.1, hx + 0.1, 121), np.linspace(-hy - 0.1, hy + 0.1, 121)
    mesh = slice_states(xs, ys, cfg.slice_theta, cfg.slice_omega)
    planes = {k: v.reshape(len(xs), len(ys)) for k, v in values_on(values, mesh).items()}
    where = f"theta = {cfg.slice_theta}, omega = {cfg.slice_omega}"
    # A set with no state on the slice draws no boundary: say so in its legend entry.
    style = replace(STYLE, labels={**STYLE.labels, **{k: f"{STYLE.labels.get(k, k)}: empty on this slice"
                                                     for k, p in planes.items() if k != "truth" and not (p > 0).any()}})
    fig = Figure(figsize=(8.5, 5.5), layout="constrained")
    sets_panel(fig.add_subplot(), xs, ys, planes, vehicle, f"Safe sets projected at {where}", style)
    save_figure(fig, out / "safe_sets.png", dpi=150, bbox_inches="tight")

    pts = mesh.numpy()
    flat = {k: p.reshape(-1) for k, p in planes.items()}
    arena_pts = vehicle.failure(mesh).numpy() >= 0
    mean_not_ours = np.flatnonzero((flat["mean"] > 0) & (flat["ours"] <= 0) & arena_pts)
    ours_pts = np.flatnonzero((flat["ours"] > ev.filter_threshold) & arena_pts)
    fig = Figure(figsize=(8.5, 5.5), layout="constrained")
    ax = fig.add_subplot()
    sets_panel(ax, xs, ys, {k: planes[k] for k in ("ours", "mean") if k in planes}, vehicle,
                f"True vehicle under the safety controllers ({where} at the start)", style)
    figure_runs: dict = {"mean_controller": [], "ours_controller": []}
    if mean_not_ours.size and ours_pts.size:
        # The states the mean-dynamics set barely admits (smallest positive mean value, i.e. nearest its
        # boundary, where a set's claim is tested hardest) among those ours rejects.
        pick = mean_not_ours[pick_spread(pts[mean_not_ours], -flat["mean"][mean_not_ours], ev.figure_starts, 0.3)]
        near = np.array([ours_pts[np.argmin(np.hypot(*(pts[ours_pts, :2] - pts[i, :2]).T))] for i in pick])
        res_m = vehicle_loop(vehicle, values["mean"], mesh[pick], ev, False, ev.seed + 2)
        res_o = vehicle_loop(vehicle, values["ours"], mesh[near], ev, False, ev.seed + 3)
        for r in range(len(pick)):
            draw_trajectory(ax, res_m, r, STYLE.colors["mean"], "o")
            draw_trajectory(ax, res_o, r, STYLE.colors["ours"], "p")
        for key, res, idx in (("mean_controller", res_m, pick), ("ours_controller", res_o, near)):
            figure_runs[key] = [{"start": pts[i].tolist(), "left_arena": bool(res.failed[r])} for r, i in enumerate(idx)]
    else:
        log("rollouts.png: no state of the slice is in the mean-dynamics set but not in ours")
    extend_legend(ax, [Line2D([], [], color=STYLE.colors["mean"], marker="o", mec="k", label="mean-dynamics controller"),
                 Line2D([], [], color=STYLE.colors["ours"], marker="p", mec="k", label="our controller"),
                 Line2D([], [], marker="x", ls="", color="red", mew=3, label="left the arena")])
    save_figure(fig, out / "rollouts.png", dpi=150, bbox_inches="tight")

    fig = Figure(figsize=(8.5, 5.5), layout="constrained")
    ax = fig.add_subplot()
    sets_panel(ax, xs, ys, {k: planes[k] for k in ("ours", "dubins")}, vehicle,
                "Nominal u = 0 filtered by the Dubins3D value and by ours", style)
    both = np.flatnonzero((flat["ours"] > ev.filter_threshold) & (flat["dubins"] > ev.filter_threshold) & arena_pts)
    filter_runs = {}
    if both.size:
        start = both[np.argmin(np.hypot(pts[both, 0], pts[both, 1]))]  # the shared state nearest the centre
        x0 = mesh[start:start + 1]
        for key, marker in (("dubins", "s"), ("ours", "p")):
            res = vehicle_loop(vehicle, values[key], x0, ev, True, ev.seed + 4)
            draw_trajectory(ax, res, 0, STYLE.colors[key], marker, interventions=True)
            filter_runs[key] = {"start": pts[start].tolist(), "left_arena": bool(res.failed[0]),
                                "intervention_rate": res.intervention_rate}
    extend_legend(ax, [Line2D([], [], color=STYLE.colors["dubins"], marker="s", mec="k", label="u = 0 filtered by Dubins3D"),
                 Line2D([], [], color=STYLE.colors["ours"], marker="p", mec="k", label="u = 0 filtered by ours"),
                 Line2D([], [], marker=".", ls="", color="0.35", label="nominal control applied"),
                 Line2D([], [], marker="o", ls="", color="mediumaquamarine", mec="none", label="safety control took over"),
                 Line2D([], [], marker="x", ls="", color="red", mew=3, label="left the arena")])
    save_figure(fig, out / "filtering.png", dpi=150, bbox_inches="tight")
    return {"rollouts": figure_runs, "filtering": filter_runs, "slice": {"theta": cfg.slice_theta, "omega": cfg.slice_omega},
            "rollouts_rule": "mean-dynamics starts: the slice states closest to the mean set's boundary (smallest "
                             "positive mean value) outside ours, 0.3 m apart; ours: the nearest state inside ours"}


__all__ = ["make_figures", "pick_spread", "vehicle_loop"]
