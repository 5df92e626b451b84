"""The gymnasium study's figures: a slice of the sets, and one filtered episode against the same unfiltered one."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..files import save_figure
from ..grid import Grid
from ..systems import ControlAffineSystem
from ..value import ValueFunction

COLORS = {"ours_grid": "tab:blue", "ours_neural": "tab:purple", "ours_continuous": "tab:cyan",
          "mean_grid": "tab:orange", "calibrated_grid": "tab:green", "mean_neural": "tab:orange"}
LABELS = {"ours_grid": "ours, discrete time (grid)", "ours_neural": "ours, neural (level certified for the hold)",
          "ours_continuous": "ours, continuous time (grid)", "mean_grid": "mean dynamics, discrete time",
          "calibrated_grid": "calibrated, discrete time", "mean_neural": "mean dynamics, neural (level certified)"}


def plot_set_slice(values: dict[str, ValueFunction], grid: Grid | None, system: ControlAffineSystem, path: Path,
                   dims: tuple[int, int] = (0, 1), labels: dict[str, str] | None = None) -> Path:
    """Each set's boundary ``{V = level}`` on the plane of ``dims`` with the other states at 0
    (``labels`` override the legend's :data:`LABELS`)."""
    labels = {**LABELS, **(labels or {})}
    import warnings

    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    lo, hi = system.domain.lo, system.domain.hi
    a = np.linspace(lo[dims[0]], hi[dims[0]], 161)
    b = np.linspace(lo[dims[1]], hi[dims[1]], 161)
    A, B = np.meshgrid(a, b, indexing="ij")
    pts = np.zeros((A.size, system.state_dim))
    pts[:, dims[0]], pts[:, dims[1]] = A.ravel(), B.ravel()
    fig = Figure(figsize=(8, 5), layout="constrained")
    ax = fig.add_subplot()
    fail = system.failure_np(pts)[0].reshape(A.shape)
    ax.contourf(A, B, (fail < 0).astype(float), levels=[0.5, 1.5], colors=["0.85"])
    handles = [Line2D([], [], color="0.85", lw=6, label="failure set")]
    import torch

    xt = torch.as_tensor(pts, dtype=torch.float32)
    for key, value in values.items():
        plane = (value.value(xt).numpy() - float(value.level)).reshape(A.shape)
        with warnings.catch_warnings():  # a set that misses the slice has no boundary
            warnings.simplefilter("ignore")
            ax.contour(A, B, plane, levels=[0.0], colors=[COLORS.get(key, "k")], linewidths=1.8)
        handles.append(Line2D([], [], color=COLORS.get(key, "k"), lw=1.8, label=labels.get(key, key)))
    names = system.domain.names
    others = ", ".join(f"{n} = 0" for i, n in enumerate(names) if i not in dims)
    ax.set_xlabel(names[dims[0]])
    ax.set_ylabel(names[dims[1]])
    ax.set_title(f"Safe sets at {others}", fontsize=10)
    ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return save_figure(fig, path, dpi=150, bbox_inches="tight")


def plot_episode_pair(plant: Any, safety_filter: Any, system: ControlAffineSystem, failure: Callable, cfg: Any,
                      x0: np.ndarray, path: Path, policy: str = "push") -> dict:
    """From the start ``x0`` (inside ours), under ``policy``, unfiltered and filtered: each state over time."""
    from matplotlib.figure import Figure

    from .gym_episodes import BatchPolicy

    traces = {}
    for mode, filt in (("unfiltered", None), ("filtered", safety_filter)):
        pol = BatchPolicy(policy, safety_filter.value_function, [[cfg.seed, 0]])  # the study's own policies
        x = plant.reset(x0, cfg.seed)
        xs, acted, failed = [x], [], False
        for _ in range(cfg.steps):
            u = pol(np.zeros(1, int), x[None])[0]
            if filt is not None:
                d = filt.decide(x, u)
                u = np.asarray(d.control, np.float64)
                acted.append(bool(d.intervened))
            x, terminated, _ = plant.step(u)
            xs.append(x)
            if terminated or failure(x[None])[0] < 0:
                failed = True
                break
        traces[mode] = (np.array(xs), np.array(acted), failed)
    fig = Figure(figsize=(9, 2.2 * system.state_dim), layout="constrained")
    axes = fig.subplots(system.state_dim, 1, sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        for mode, color in (("unfiltered", "tab:red"), ("filtered", "tab:blue")):
            xs, acted, _ = traces[mode]
            t = plant.dt * np.arange(len(xs))
            ax.plot(t, xs[:, i], color=color, label=mode)
            if mode == "filtered" and acted.any():
                ax.plot(t[:-1][acted], xs[:-1][acted, i], ".", color="mediumaquamarine", ms=3, label="filter acted")
        ax.set_ylabel(system.domain.names[i])
    np.atleast_1d(axes)[0].legend(fontsize="small", loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.suptitle(f"{policy} policy from the same start, unfiltered and filtered", fontsize=10)
    save_figure(fig, path, dpi=150, bbox_inches="tight")
    return {mode: {"start": np.asarray(x0).tolist(), "steps": len(xs) - 1, "failed": failed}
            for mode, (xs, _, failed) in traces.items()}


__all__ = ["plot_set_slice", "plot_episode_pair"]
