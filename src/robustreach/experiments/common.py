"""What every study does the same way: a grid value with a convergence check, values on sample points,
and the least-restrictive filter in closed loop. Study files compose these and only orchestrate."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..checkpoints import load_value
from ..config import TrainerConfig
from ..evaluate.rollouts import rollout
from ..filter import SafetyFilter
from ..grid import Grid, GridSolution, SolverSettings, solve_brt
from ..grid.value import GridValue
from ..simulation import RolloutResult
from ..systems import ControlAffineSystem
from ..uncertainty.model import UncertainModel
from ..value import ValueFunction


@dataclass
class GridSolve:
    """One grid solve: the value, ``V`` on the nodes, and how much the safe set still changed at the end."""

    value: ValueFunction
    nodes: np.ndarray
    check: dict


def calibration_entry(model: UncertainModel) -> dict:
    """``{"calibration": record}`` for calibrated bounds (level, kappa, n, the calibration set; issue 17), else
    ``{}``: what a value solved for ``model`` keeps in its config."""
    record = (model.info or {}).get("calibration")
    return {"calibration": record} if record else {}


def solve_on_grid(model: UncertainModel, failure: Callable[[Tensor], Tensor], grid: Grid, system: dict,
                  accuracy: str, horizon: float, check_fraction: float | None = 0.8,
                  config: dict | None = None, snapshots: int = 0) -> GridSolve:
    """``V`` over ``horizon`` seconds and, with ``check_fraction``, the convergence check.

    ``set_change``: the share of nodes whose sign flipped between ``check_fraction * horizon`` and the
    horizon, relative to the final safe set (0: the set had stopped changing). A tolerance on ``max |dV|``
    does not serve here: outside the safe set ``V`` keeps falling for ever. ``snapshots``: also keep that
    many evenly spaced ``V(., tau)`` in the value (for the time-varying safety controller). The value's config
    keeps ``config`` and, for calibrated bounds, their record (:func:`calibration_entry`).
    """
    settings = SolverSettings.preset(accuracy)
    times = sorted(set(np.linspace(0.0, horizon, snapshots).tolist()) if snapshots > 1 else set())
    if check_fraction is not None:
        times = sorted(set(times) | {check_fraction * horizon, horizon})
    sol: GridSolution = solve_brt(model, failure, grid, settings, horizon, save_times=times or None, device="cpu",
                                  progress=False)
    check = {"horizon_s": horizon, "safe_share": float((sol.value > 0).float().mean()), "steps": sol.steps,
             "wall_time_s": sol.wall_time, "compile_time_s": sol.compile_time, "grid_shape": list(grid.shape)}
    if check_fraction is not None:
        early = int(np.argmin(np.abs(sol.times.cpu().numpy() - check_fraction * horizon)))
        before, after = sol.values[early] > 0, sol.values[-1] > 0
        check.update(compared_at_s=check_fraction * horizon, safe_share_before=float(before.float().mean()),
                     set_change=float((before != after).sum()) / max(1, int(after.sum())))
    keep = snapshots > 1
    value = GridValue(sol.value, grid, sol.fields, system, model.controls, model.domain,
                      {**calibration_entry(model), **(config or {}), "model": model.name, "accuracy": accuracy,
                       "check": check}, horizon=horizon,
                      values=sol.values if keep else None, times=sol.times if keep else None)
    return GridSolve(value, sol.value.cpu().numpy(), check)


def load_solve(path: str | Path) -> GridSolve:
    """A grid solve written by a study (its convergence check rides in the checkpoint's config)."""
    value = load_value(path)
    return GridSolve(value, value.value_grid, dict(value.config.get("check", {}), resumed=True))


def device_arguments(trainer: TrainerConfig | None) -> dict:
    """The Trainer's device arguments from a study's ``trainer`` section (``{}``: the solver's defaults)."""
    if trainer is None:
        return {}
    return dict(accelerator=trainer.accelerator, devices=trainer.devices, strategy=trainer.strategy,
                num_nodes=trainer.num_nodes, precision=trainer.precision)


def values_on(values: dict[str, ValueFunction], x: Tensor) -> dict[str, np.ndarray]:
    """Each value function at states ``x`` less its level (numpy): positive exactly inside its safe set."""
    return {k: v.value(x).detach().cpu().numpy().astype(np.float64) - float(v.level) for k, v in values.items()}


def starts_inside(value: ValueFunction, candidates: Tensor, count: int) -> Tensor:
    """Up to ``count`` of ``candidates`` inside ``value``'s safe set ``{V > level}``, in order."""
    inside = value.value(candidates).detach().cpu().numpy() > float(value.level)
    return candidates[torch.as_tensor(inside)][:count]


def closed_loop(plant: ControlAffineSystem, value: ValueFunction, starts: Tensor, dt: float, duration: float,
                nominal=None, threshold: float = 0.0, seed: int = 0, integrator: str = "euler") -> RolloutResult:
    """``plant`` from ``starts``: the value's safety controller ``u*`` throughout (``nominal=None``), or
    ``nominal`` filtered least-restrictively (``u*`` when ``V <= level + threshold``)."""
    filt = SafetyFilter(value, threshold=threshold if nominal is not None else 0.0, mode="switch")
    gen = torch.Generator().manual_seed(seed)
    return rollout(plant, filt, starts, dt, duration, nominal=nominal, integrator=integrator, generator=gen)


__all__ = ["GridSolve", "solve_on_grid", "load_solve", "device_arguments", "values_on", "starts_inside", "closed_loop",
           "plain_config"]


def plain_config(cfg) -> dict:
    """A study config dataclass as plain JSON values (paths and other objects as strings), for metrics.json."""
    return json.loads(json.dumps(asdict(cfg), default=str))
