"""The paper's TurtleBot study in simulation: a learned 4-D model of a payload-carrying vehicle.

The simulated :class:`~robustreach.systems.PayloadTurtleBot` stands in for the real robot; the learning
code sees it only through recorded trajectories. Pipeline:

1. record 120 runs of about 5 s under random angular-velocity set points (finite differences of noisy
   poses) and fit the 5-member ensemble over ``(theta, omega)``: the vehicle's dynamics do not depend on
   where it is, so the nets drop ``px, py`` (``input_dims=[2, 3]``);
2. our robust safe set (alpha = gamma = 3) with the neural solver, its level certified by worst-case
   rollouts on the learned model, cross-checked by a coarse 4-D grid; the mean-dynamics set (grid); the
   Dubins3D set at the nominal speed and turn limit (3-D grid); and, since this is a simulation, the
   true vehicle's set (grid, noise-free) as a diagnostic;
3. closed-loop tests on the true vehicle: safety controllers from inside each set, and the nominal
   ``u = 0`` filtered least-restrictively by the Dubins3D value and by ours.

The Dubins value lives on ``[px, py, theta]``; :class:`LiftedValue` lets a filter of the 4-D vehicle use it
(the Dubins model has no yaw-rate state: exactly the mismatch the study is about).
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..checkpoints import load_value
from ..config import SystemConfig
from ..data import TransitionDataset, finite_difference_transitions
from ..ensemble.config import EnsembleConfig
from ..evaluate.metrics import false_safe, iou
from ..evaluate.rollouts import RolloutResult, rollout
from ..filter import SafetyFilter
from ..grid import Grid, GridSolution, SolverSettings, solve_brt
from ..neural.config import ValueTrainingConfig
from ..systems import ControlAffineSystem
from ..systems.base import StateDomain
from ..uncertainty import BoundsConfig, build_uncertain_model, system_model
from ..uncertainty.model import ModelFields, UncertainModel
from ..value import LiftedValue, PointQuery, ValueFunction

ENTRIES = ("mean_controller", "ours_controller", "dubins_filter", "ours_filter")
COLORS = {"ours": "tab:blue", "ours_uncertified": "tab:purple", "ours_grid": "tab:cyan", "mean": "tab:orange",
          "dubins": "tab:red"}
STYLES = {"ours_grid": "--", "ours_uncertified": ":"}
LABELS = {"ours": "ours (neural, certified)", "ours_uncertified": "ours (neural, before certification)",
          "ours_grid": "ours (4-D grid check)", "mean": "mean dynamics", "dubins": "Dubins3D",
          "truth": "true vehicle (simulation only)"}


# ------------------------------------------------------------------------------------------ configs
@dataclass
class TurtleBotDataConfig:
    """How the vehicle's data is recorded (the paper: 120 random-control runs of about 5 s, ~100 samples each).

    Args:
        trajectories: recorded runs.
        duration: seconds per run (a run ends early if the vehicle reaches a wall).
        dt: pose sampling period [s] (100 samples in 5 s at 0.05 s).
        hold_steps: samples a random set point is held for (1: a new set point every sample). The
            payload's 0.35 s yaw-rate lag low-passes set points that change every 0.05 s to
            ``|omega| < 0.3``, far below the ~0.75 rad/s at which the vehicle turns under a full set point
            (and at which every safety controller drives it), so by default each set point is held
            for 0.5 s. With ``hold_steps = 1`` the ensemble never sees hard turns and our robust set
            shrinks to nothing (measured, 3 x 128 ensemble: 0% of a 25 x 25 x 20 x 9 grid safe by 20 s
            time-to-go, still 19% at 8 s; with the 0.5 s hold it converges at 37% by 8 s).
        state_noise_std: std of the pose measurement noise [m, rad, rad/s]; labels are finite
            differences of the noisy samples, as on hardware.
        start_box: runs start with ``|px|, |py| <= start_box`` [m] (near the middle of the 2 m arena,
            so that few runs reach a wall early: 83 samples a run on average), any heading.
        start_omega: initial yaw rates uniform in ``[-start_omega, start_omega]`` (0: at rest).
        seed: random seed.
    """

    trajectories: int = 120
    duration: float = 5.0
    dt: float = 0.05
    hold_steps: int = 10
    state_noise_std: float = 0.002
    start_box: float = 0.3
    start_omega: float = 0.0
    seed: int = 0


@dataclass
class TurtleBotEvalConfig:
    """Closed-loop tests on the true vehicle.

    Args:
        starts: random starts per entry (inside the entry's set).
        candidates: uniform random states drawn to find them (arena positions, any heading, yaw rates
            in ``[-start_omega, start_omega]``).
        start_omega: yaw-rate range of the random starts [rad/s].
        duration: seconds per rollout; dt: control period [s] (20 Hz).
        filter_threshold: the least-restrictive filter takes over when ``V <= level + threshold``.
        figure_starts: trajectories per controller in ``rollouts.png``.
        seed: seeds the starts and the vehicle's process noise.
    """

    starts: int = 200
    candidates: int = 50_000
    start_omega: float = 0.5
    duration: float = 20.0
    dt: float = 0.05
    filter_threshold: float = 0.03
    figure_starts: int = 2
    seed: int = 1


def _default_ensemble() -> EnsembleConfig:
    return EnsembleConfig(hidden=[512, 512, 512], lr=1e-3, input_dims=[2, 3], periodic_inputs=[2], max_epochs=40)


def _default_value() -> ValueTrainingConfig:
    # The slow curriculum matters: with the time-to-go range opened over the first 20% of the steps the
    # network settled on V ~ l (IoU 0.69 with the grid); over 80% it reached IoU 0.95 in 3000 steps.
    return ValueTrainingConfig(network="siren", hidden=(128, 128, 128), first_omega=10.0, hidden_omega=30.0,
                               steps=8000, batch_points=8192, lr=1e-3, lr_final_ratio=0.05, lr_decay_fraction=0.5,
                               curriculum_fraction=0.8, pool_size=200_000, validation_interval=1000,
                               table_resolution=121)


@dataclass
class TurtleBotStudyConfig:
    """Everything the TurtleBot reproduction runs (defaults: the paper's setting where it gives one).

    Args:
        system: the simulated real vehicle (payload effects: lag, turn gain, yaw bias, speed, noise).
        nominal: the Dubins3D model a roboticist would write down (nominal speed and turn limit).
        data: how the training runs are recorded.
        ensemble: the 5-member ensemble (3 x 512 hidden, ``px, py`` dropped, heading as sin/cos).
        batch_size: ensemble training batch.
        alpha, gamma: bound multiples of the ensemble std.
        horizon: time-to-go [s] of every grid solve, long enough for the sets to stop changing (each
            solve reports the change since ``convergence_check * horizon``).
        neural_horizon: time-to-go [s] of the neural solve. Shorter than ``horizon`` because the set has
            nearly converged by then (4-D grid, quick ensemble: IoU 0.983 between the 6 s and the 12 s
            sets) while a PINN fitted over a longer time range is less accurate for the same steps
            (quick config, IoU with the 10 s grid set after 4000 steps: 0.965 at 6 s, 0.955 at 8 s, 0.956
            at 10 s, also 0.956 after 8000 steps at 10 s; worst-case rollouts on the learned model under
            the network's own controller failed from 2.1% of its safe set at 6 s against 12.5% at 10 s).
            The cross-check compares it with the grid's converged set, so the truncation is part of the
            reported disagreement.
        convergence_check: fraction of the horizon at which the set is compared with the final one.
        grid_shape: the 4-D grid of the cross-check, the mean-dynamics and the true-vehicle sets.
        dubins_grid_shape: the 3-D Dubins3D grid.
        accuracy: grid solver preset.
        neural: solve ours with the neural solver (the main path); otherwise the 4-D grid stands in.
        value: the neural solver's training config.
        certify: raise the neural set's level until worst-case rollouts on the learned model (our
            controller against the worst uncertainty within the bounds, stationary ``grad V(x, T)`` as
            deployed) from ``certify_samples`` sampled safe states all stay in the arena over the horizon
            (:func:`robustreach.neural.certify`, steps of ``certify_dt``). Uses the learned model only.
        truth: also solve the true vehicle's set (a simulation-only diagnostic).
        evaluation: the closed-loop tests.
        slice_theta, slice_omega: the x-y projection shown in the figures (the paper's theta = 0.7, omega = 0).
        seed: ensemble initialisation and data split.
    """

    system: SystemConfig = field(default_factory=lambda: SystemConfig(name="payload_turtlebot"))
    nominal: SystemConfig = field(default_factory=lambda: SystemConfig(
        name="dubins3d", params={"speed": 0.25, "max_turn_rate": 1.0}))
    data: TurtleBotDataConfig = field(default_factory=TurtleBotDataConfig)
    ensemble: EnsembleConfig = field(default_factory=_default_ensemble)
    batch_size: int = 256
    alpha: float = 3.0
    gamma: float = 3.0
    horizon: float = 10.0
    neural_horizon: float = 6.0
    convergence_check: float = 0.8
    grid_shape: list[int] = field(default_factory=lambda: [51, 51, 40, 17])
    dubins_grid_shape: list[int] = field(default_factory=lambda: [81, 81, 64])
    accuracy: str = "very_high"
    neural: bool = True
    value: ValueTrainingConfig = field(default_factory=_default_value)
    certify: bool = True
    certify_samples: int = 2000
    certify_dt: float = 0.01
    truth: bool = True
    evaluation: TurtleBotEvalConfig = field(default_factory=TurtleBotEvalConfig)
    slice_theta: float = 0.7
    slice_omega: float = 0.0
    seed: int = 0

    def quick(self) -> "TurtleBotStudyConfig":
        """The reduced run (``--quick``): a 3 x 128 ensemble for 20 epochs, half the neural steps at half the
        points, coarser grids (41 x 41 x 32 x 15 is as coarse as the 4-D cross-check can go: at 31 x 31 x
        24 x 11 the grid's own set is eroded, IoU 0.958 with the 41 one, so it would be no check)."""
        return replace(self, ensemble=replace(self.ensemble, hidden=[128, 128, 128], max_epochs=20),
                       grid_shape=[41, 41, 32, 15], dubins_grid_shape=[61, 61, 48],
                       value=replace(self.value, steps=min(self.value.steps, 4000), batch_points=4096,
                                     pool_size=100_000, validation_interval=500, table_resolution=61))


# --------------------------------------------------------------------------------------------- data
def collect_trajectories(system: ControlAffineSystem, cfg: TurtleBotDataConfig) -> TransitionDataset:
    """Record ``cfg.trajectories`` runs under random held set points; finite-difference labels of noisy poses.

    Unlike :func:`robustreach.data.collect_rollouts` (which keeps a random subset of samples of many
    rollouts) this keeps whole runs, so the dataset is what ``trajectories`` recordings give. A run is
    cut where the vehicle leaves the arena (the failure set), as an operator would stop it there.
    """
    if cfg.trajectories < 1 or cfg.hold_steps < 1 or cfg.dt <= 0 or cfg.duration <= 0:
        raise ValueError("trajectories, hold_steps, dt and duration must be positive")
    gen = torch.Generator().manual_seed(cfg.seed)
    steps = int(round(cfg.duration / cfg.dt))
    B = cfg.trajectories
    x = system.domain.sample(B, gen)
    x[:, :2] = cfg.start_box * (2 * torch.rand(B, 2, generator=gen) - 1)
    x[:, 3] = cfg.start_omega * (2 * torch.rand(B, generator=gen) - 1)
    states, controls = [x], []
    alive = torch.ones(B, steps + 1, dtype=torch.bool)
    u = system.controls.sample(B, gen)
    for k in range(steps):
        if k % cfg.hold_steps == 0:
            u = system.controls.sample(B, gen)
        x = system.step(x, u, cfg.dt, gen)
        states.append(x)
        controls.append(u)
        alive[:, k + 1] = alive[:, k] & (system.failure(x) >= 0)
    S = torch.stack(states, 1).double()
    U = torch.stack(controls, 1).double().numpy()
    S = (S + cfg.state_noise_std * torch.randn(S.shape, generator=gen, dtype=torch.float64)).numpy()
    times = cfg.dt * np.arange(steps + 1)
    parts = []
    for b in range(B):
        keep = int(alive[b].sum())  # alive is a prefix of the run
        if keep >= 3:
            parts.append(finite_difference_transitions(times[:keep], S[b, :keep], U[b, :keep - 1],
                                                       periodic=system.domain.periodic, domain=system.domain))
    if not parts:
        raise RuntimeError("no run stayed inside the arena for 3 samples; shorten dt or start further inside")
    data = TransitionDataset.concatenate(parts)
    data.meta.update({"system": system.describe(), "source": "simulation", "trajectories": len(parts),
                      "collection": asdict(cfg)})
    return data


def train_ensemble(data: TransitionDataset, cfg: TurtleBotStudyConfig):
    """Fit the ensemble on ``data`` (80/20 train/validation split), quietly on the CPU; returns (module, trainer)."""
    from ..ensemble import fit_ensemble

    module_kwargs = {**cfg.ensemble.module_kwargs(), "seed": cfg.seed}
    trainer = dict(max_epochs=cfg.ensemble.max_epochs, logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, accelerator="cpu", devices=1)
    module, trainer = fit_ensemble(data, module_kwargs, trainer,
                                   {"fractions": [0.8, 0.2, 0.0], "seed": cfg.seed, "batch_size": cfg.batch_size})
    return module.eval(), trainer


# ------------------------------------------------------------------------------------ value functions
@dataclass
class GridSolve:
    """One grid solve with its convergence check."""

    value: "ValueFunction"
    nodes: np.ndarray  # V on the grid nodes
    check: dict


def solve_on_grid(model: UncertainModel, failure: Callable[[Tensor], Tensor], grid: Grid, system: dict,
                  cfg: TurtleBotStudyConfig) -> GridSolve:
    """``V`` over ``cfg.horizon`` and how much the safe set still changed over its last part.

    ``set_change`` is the share of nodes whose sign flipped between ``convergence_check * horizon`` and the
    horizon, relative to the final safe set: 0 means the set had stopped changing (converged). A solve to
    a tolerance on ``max |dV|`` does not serve here: outside the arena ``V`` keeps falling forever.
    """
    from ..grid.value import GridValue

    early = cfg.convergence_check * cfg.horizon
    sol: GridSolution = solve_brt(model, failure, grid, SolverSettings.preset(cfg.accuracy), cfg.horizon,
                                  save_times=[early, cfg.horizon], device="cpu", progress=False)
    before, after = sol.values[0] > 0, sol.values[-1] > 0
    check = {"horizon_s": cfg.horizon, "compared_at_s": early, "safe_share": float(after.float().mean()),
             "safe_share_before": float(before.float().mean()),
             "set_change": float((before != after).sum()) / max(1, int(after.sum())),
             "steps": sol.steps, "wall_time_s": sol.wall_time, "compile_time_s": sol.compile_time,
             "grid_shape": list(grid.shape)}
    value = GridValue(sol.value, grid, sol.fields, system, model.controls, model.domain,
                      {"model": model.name, "accuracy": cfg.accuracy, "check": check}, horizon=cfg.horizon)
    return GridSolve(value, sol.value.cpu().numpy(), check)


def fit_neural(model: UncertainModel, system: ControlAffineSystem, cfg: TurtleBotStudyConfig,
               reference: GridSolve | None = None, grid: Grid | None = None):
    """Our robust value with the neural solver (validated against the grid cross-check when given)."""
    from ..neural.fit import fit_value

    ref = None if reference is None or grid is None else (grid.axes_np(), reference.nodes, grid.periodic)
    return fit_value(model, system, cfg.neural_horizon, cfg.value, reference=ref, system=system.describe())


def certify_neural(neural, cfg: TurtleBotStudyConfig) -> dict:
    """Set ``neural.level`` to the certified level (on the learned model only) and return the certificate."""
    from ..neural.certify import CertificationConfig, certify

    n = cfg.certify_samples
    result = certify(neural, config=CertificationConfig(tune_samples=n, samples=n, dt=cfg.certify_dt,
                                                        time_varying=False, max_rounds=3, seed=cfg.seed))
    neural.level = result.delta
    return result.to_dict()


def _load_solve(path: Path) -> GridSolve:
    """A grid solve written by :func:`run_turtlebot_study` (its convergence check rides in the config)."""
    value = load_value(path)
    return GridSolve(value, value.value_grid, dict(value.config.get("check", {}), resumed=True))


def solve_dubins(cfg: TurtleBotStudyConfig) -> GridSolve:
    """The Dubins3D safe set at the nominal speed and turn limit (3-D grid)."""
    dubins = cfg.nominal.build()
    grid = Grid.from_domain(dubins.domain, cfg.dubins_grid_shape)
    return solve_on_grid(system_model(dubins, "dubins"), dubins.failure, grid, dubins.describe(), cfg)


# ------------------------------------------------------------------------------------- evaluation
def sample_arena_states(system: ControlAffineSystem, count: int, start_omega: float,
                        generator: torch.Generator) -> Tensor:
    """Uniform states with the position in the arena, any heading, yaw rate in ``[-start_omega, start_omega]``."""
    x = system.domain.sample(count, generator)
    x[:, 0] = system.arena_x / 2 * (2 * torch.rand(count, generator=generator) - 1)
    x[:, 1] = system.arena_y / 2 * (2 * torch.rand(count, generator=generator) - 1)
    x[:, 3] = start_omega * (2 * torch.rand(count, generator=generator) - 1)
    return x


def closed_loop(plant: ControlAffineSystem, value: ValueFunction, starts: Tensor, ev: TurtleBotEvalConfig,
                filtered: bool, seed: int) -> RolloutResult:
    """The true vehicle from ``starts``: the value's safety controller ``u*`` throughout (``filtered=False``)
    or the nominal ``u = 0`` filtered least-restrictively (switch to ``u*`` when ``V <= level + threshold``)."""
    filt = SafetyFilter(value, threshold=ev.filter_threshold if filtered else 0.0, mode="switch")
    gen = torch.Generator().manual_seed(seed)
    return rollout(plant, filt, starts, ev.dt, ev.duration, nominal=[0.0] if filtered else None, generator=gen)


def exit_summary(result: RolloutResult) -> dict:
    """Share of rollouts that left the arena, with counts and the mean time to leave."""
    s = result.summary()
    return {"exit_rate": s["failure_rate"], "starts": s["starts"], "exits": s["failures"],
            "mean_time_to_exit_s": s["mean_time_to_failure"], "intervention_rate": s["intervention_rate"]}


def set_agreement(safe: np.ndarray, reference: np.ndarray) -> dict:
    """IoU of two boolean masks on the same nodes, the share of ``safe`` outside ``reference``
    (``false_safe``) and the share of ``reference`` that ``safe`` misses (``missed``)."""
    return {"iou": iou(safe, reference), "false_safe": false_safe(safe, reference),
            "missed": false_safe(reference, safe)}


def values_on(values: dict[str, ValueFunction], x: Tensor) -> dict[str, np.ndarray]:
    """Each value function at states ``x`` less its level (numpy): positive exactly inside its safe set."""
    return {k: v.value(x).detach().cpu().numpy().astype(np.float64) - float(v.level) for k, v in values.items()}


def slice_states(xs: np.ndarray, ys: np.ndarray, theta: float, omega: float) -> Tensor:
    """The x-y mesh at fixed heading and yaw rate, ``(len(xs) * len(ys), 4)`` in C order (x major)."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, theta), np.full(X.size, omega)], -1)
    return torch.as_tensor(pts, dtype=torch.float32)


def pick_spread(candidates: np.ndarray, score: np.ndarray, count: int, spacing: float) -> np.ndarray:
    """Indices of up to ``count`` candidates, best ``score`` first, each ``spacing`` apart (x-y)."""
    chosen: list[int] = []
    for i in np.argsort(-score):
        if all(np.hypot(*(candidates[i, :2] - candidates[j, :2])) >= spacing for j in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return np.asarray(chosen, dtype=int)


# ------------------------------------------------------------------------------------------ figures
def _arena(ax, system: ControlAffineSystem) -> None:
    from matplotlib.patches import Rectangle

    hx, hy = system.arena_x / 2, system.arena_y / 2
    ax.add_patch(Rectangle((-hx, -hy), 2 * hx, 2 * hy, fill=False, color="k", lw=1.5, ls="--"))
    ax.set_aspect("equal")


def _sets_panel(ax, xs, ys, planes: dict[str, np.ndarray], system: ControlAffineSystem, title: str) -> None:
    """Each set's boundary ``{V = 0}`` on the x-y slice in its own colour; the true set (if given) shaded."""
    import warnings

    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    X, Y = np.meshgrid(xs, ys, indexing="ij")
    handles = []
    if "truth" in planes:
        ax.contourf(X, Y, (planes["truth"] > 0).astype(float), levels=[0.5, 1.5], colors=["0.88"])
        handles.append(Patch(facecolor="0.88", label=LABELS["truth"]))
    for key in sorted((k for k in planes if k != "truth"), key=list(COLORS).index):
        plane = planes[key]
        with warnings.catch_warnings():  # a set that fills or misses the slice has no boundary
            warnings.simplefilter("ignore")
            ax.contour(X, Y, plane, levels=[0.0], colors=[COLORS[key]], linewidths=1.8,
                       linestyles=STYLES.get(key, "-"))
        handles.append(Line2D([], [], color=COLORS[key], lw=1.8, ls=STYLES.get(key, "-"), label=LABELS[key]))
    _arena(ax, system)
    handles.append(Line2D([], [], color="k", ls="--", lw=1.5, label="arena walls"))
    ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.set_xlabel("px [m]")
    ax.set_ylabel("py [m]")
    ax.set_title(title, fontsize=10)


def _trajectory(ax, result: RolloutResult, row: int, color: str, start_marker: str,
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


def _legend(ax, extra: list) -> None:
    """The safe-set entries plot_safe_sets made, plus ``extra`` handles, outside the axes."""
    old = ax.get_legend()
    handles = (list(old.legend_handles) if old is not None else []) + extra
    ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=150, bbox_inches="tight")


# --------------------------------------------------------------------------------------------- study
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
    fig = Figure(figsize=(8.5, 5.5), layout="constrained")
    _sets_panel(fig.add_subplot(), xs, ys, planes, vehicle, f"Safe sets projected at {where}")
    _save(fig, out / "safe_sets.png")

    pts = mesh.numpy()
    flat = {k: p.reshape(-1) for k, p in planes.items()}
    arena_pts = vehicle.failure(mesh).numpy() >= 0
    mean_not_ours = np.flatnonzero((flat["mean"] > 0) & (flat["ours"] <= 0) & arena_pts)
    ours_pts = np.flatnonzero((flat["ours"] > ev.filter_threshold) & arena_pts)
    fig = Figure(figsize=(8.5, 5.5), layout="constrained")
    ax = fig.add_subplot()
    _sets_panel(ax, xs, ys, {k: planes[k] for k in ("ours", "mean") if k in planes}, vehicle,
                f"True vehicle under the safety controllers ({where} at the start)")
    figure_runs: dict = {"mean_controller": [], "ours_controller": []}
    if mean_not_ours.size and ours_pts.size:
        # The states the mean-dynamics set barely admits (smallest positive mean value, i.e. nearest its
        # boundary, where a set's claim is tested hardest) among those ours rejects.
        pick = mean_not_ours[pick_spread(pts[mean_not_ours], -flat["mean"][mean_not_ours], ev.figure_starts, 0.3)]
        near = np.array([ours_pts[np.argmin(np.hypot(*(pts[ours_pts, :2] - pts[i, :2]).T))] for i in pick])
        res_m = closed_loop(vehicle, values["mean"], mesh[pick], ev, False, ev.seed + 2)
        res_o = closed_loop(vehicle, values["ours"], mesh[near], ev, False, ev.seed + 3)
        for r in range(len(pick)):
            _trajectory(ax, res_m, r, COLORS["mean"], "o")
            _trajectory(ax, res_o, r, COLORS["ours"], "p")
        for key, res, idx in (("mean_controller", res_m, pick), ("ours_controller", res_o, near)):
            figure_runs[key] = [{"start": pts[i].tolist(), "left_arena": bool(res.failed[r])} for r, i in enumerate(idx)]
    else:
        log("rollouts.png: no state of the slice is in the mean-dynamics set but not in ours")
    _legend(ax, [Line2D([], [], color=COLORS["mean"], marker="o", mec="k", label="mean-dynamics controller"),
                 Line2D([], [], color=COLORS["ours"], marker="p", mec="k", label="our controller"),
                 Line2D([], [], marker="x", ls="", color="red", mew=3, label="left the arena")])
    _save(fig, out / "rollouts.png")

    fig = Figure(figsize=(8.5, 5.5), layout="constrained")
    ax = fig.add_subplot()
    _sets_panel(ax, xs, ys, {k: planes[k] for k in ("ours", "dubins")}, vehicle,
                "Nominal u = 0 filtered by the Dubins3D value and by ours")
    both = np.flatnonzero((flat["ours"] > ev.filter_threshold) & (flat["dubins"] > ev.filter_threshold) & arena_pts)
    filter_runs = {}
    if both.size:
        start = both[np.argmin(np.hypot(pts[both, 0], pts[both, 1]))]  # the shared state nearest the centre
        x0 = mesh[start:start + 1]
        for key, marker in (("dubins", "s"), ("ours", "p")):
            res = closed_loop(vehicle, values[key], x0, ev, True, ev.seed + 4)
            _trajectory(ax, res, 0, COLORS[key], marker, interventions=True)
            filter_runs[key] = {"start": pts[start].tolist(), "left_arena": bool(res.failed[0]),
                                "intervention_rate": res.intervention_rate}
    _legend(ax, [Line2D([], [], color=COLORS["dubins"], marker="s", mec="k", label="u = 0 filtered by Dubins3D"),
                 Line2D([], [], color=COLORS["ours"], marker="p", mec="k", label="u = 0 filtered by ours"),
                 Line2D([], [], marker=".", ls="", color="0.35", label="nominal control applied"),
                 Line2D([], [], marker="o", ls="", color="mediumaquamarine", mec="none", label="safety control took over"),
                 Line2D([], [], marker="x", ls="", color="red", mew=3, label="left the arena")])
    _save(fig, out / "filtering.png")
    return {"rollouts": figure_runs, "filtering": filter_runs, "slice": {"theta": cfg.slice_theta, "omega": cfg.slice_omega},
            "rollouts_rule": "mean-dynamics starts: the slice states closest to the mean set's boundary (smallest "
                             "positive mean value) outside ours, 0.3 m apart; ours: the nearest state inside ours"}


def run_turtlebot_study(cfg: TurtleBotStudyConfig, out: str | Path, log=print, resume: bool = False) -> dict:
    """Run the study; write ``metrics.json``, ``safe_sets.png``, ``rollouts.png``, ``filtering.png``, the
    ensemble (``ensemble.ckpt``) and the value checkpoints (``robust_neural.ckpt`` and the grid values
    ``ours_grid.npz``, ``mean_grid.npz``, ``truth_grid.npz``, ``dubins_grid.npz``) into ``out``.

    ``resume``: reuse the ensemble, grid values and neural value an interrupted run of the same config
    left in ``out`` (their stage times are then missing from ``wall_times_s``; data are re-recorded,
    which is deterministic and takes seconds).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    times: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        times[name] = time.perf_counter() - since
        return time.perf_counter()

    vehicle = cfg.system.build()
    ev = cfg.evaluation
    t = time.perf_counter()
    data = collect_trajectories(vehicle, cfg.data)
    omega_q = np.quantile(data.states[:, 3], [0.01, 0.5, 0.99]).tolist()
    log(f"data: {len(data)} samples from {data.meta['trajectories']} runs; omega 1/50/99% quantiles "
        f"{np.round(omega_q, 2).tolist()}")
    t = lap("data_s", t)
    if resume and (out / "ensemble.ckpt").exists():
        from ..ensemble import load_ensemble
        ensemble = load_ensemble(out / "ensemble.ckpt")
        log(f"ensemble: resumed from {out / 'ensemble.ckpt'}")
    else:
        ensemble, trainer = train_ensemble(data, cfg)
        trainer.save_checkpoint(out / "ensemble.ckpt")
        t = lap("ensemble_s", t)
        log(f"ensemble: {cfg.ensemble.num_members} x {cfg.ensemble.hidden} trained in {times['ensemble_s']:.0f} s")

    bounds = dict(ensemble=None, alpha=cfg.alpha, gamma=cfg.gamma)
    ours_model = build_uncertain_model(vehicle, BoundsConfig(kind="ours", **bounds), ensemble)
    mean_model = build_uncertain_model(vehicle, BoundsConfig(kind="mean", **bounds), ensemble)
    grid = Grid.from_domain(vehicle.domain, cfg.grid_shape)
    desc = vehicle.describe()
    solves: dict[str, GridSolve] = {}
    for name, model in (("ours_grid", ours_model), ("mean", mean_model), ("dubins", None)) + \
            ((("truth", system_model(vehicle)),) if cfg.truth else ()):
        path = out / f"{name.removesuffix('_grid')}_grid.npz"
        if resume and path.exists():
            solves[name] = _load_solve(path)
            log(f"{LABELS[name]}: resumed from {path}")
            continue
        solves[name] = solve_dubins(cfg) if name == "dubins" else solve_on_grid(model, vehicle.failure, grid, desc, cfg)
        solves[name].value.save(path)
        t = lap(f"grid_{name}_s", t)
        log(f"{LABELS[name]}: {json.dumps(solves[name].check)}")

    values: dict[str, ValueFunction] = {"mean": solves["mean"].value, "ours_grid": solves["ours_grid"].value,
                                        "dubins": LiftedValue(solves["dubins"].value, vehicle.domain)}
    if cfg.truth:
        values["truth"] = solves["truth"].value
    metrics: dict = {"config": json.loads(json.dumps(asdict(cfg), default=str)),
                     "data": {"samples": len(data), "trajectories": data.meta["trajectories"],
                              "omega_quantiles_1_50_99": omega_q},
                     "convergence": {k: s.check for k, s in solves.items()}}
    if cfg.neural:
        path = out / "robust_neural.ckpt"
        if resume and path.exists():
            neural = load_value(path)
            neural.level = 0.0  # the fit is reused; certification is cheap and redone with this config
            log(f"neural value: resumed from {path}")
        else:
            neural = fit_neural(ours_model, vehicle, cfg, solves["ours_grid"], grid)
            t = lap("neural_s", t)
        if cfg.certify:
            neural.info["certification"] = certify_neural(neural, cfg)
            t = lap("certify_s", t)
            log(f"certified level {neural.level:.4f}: {json.dumps(neural.info['certification'])}")
        neural.save(path)
        metrics["neural"] = {k: neural.info.get(k) for k in ("train_time_s", "steps", "certification", "history")}
        values["ours"] = neural
        if neural.level != 0.0:  # the network's own set {V > 0}, to show what certification changed
            values["ours_uncertified"] = copy.copy(neural)
            values["ours_uncertified"].level = 0.0
    else:
        values["ours"] = values["ours_grid"]

    # Sets on the 4-D grid nodes: coverage and the neural-vs-grid agreement.
    nodes = grid.points()
    on_nodes = values_on(values, nodes)
    in_arena = (vehicle.failure(nodes) >= 0).numpy()
    metrics["coverage"] = {k: float((v > 0).mean()) for k, v in on_nodes.items()}
    metrics["coverage_of_arena"] = {k: float((v[in_arena] > 0).mean()) for k, v in on_nodes.items()}
    grid_safe = on_nodes["ours_grid"] > 0
    # The solver's own agreement ("uncertified": the network's {V > 0}), then the certified set's.
    certified = "ours_uncertified" in on_nodes
    compared = {"uncertified": "ours_uncertified", "certified": "ours"} if certified else {"uncertified": "ours"}
    metrics["neural_vs_grid"] = {name: set_agreement(on_nodes[key] > 0, grid_safe) for name, key in compared.items()}
    if cfg.truth:
        truth_safe = on_nodes["truth"] > 0
        metrics["versus_truth"] = {k: {"false_safe": false_safe(v > 0, truth_safe),
                                       "recovered": float(((v > 0) & truth_safe).sum()) / max(1, int(truth_safe.sum()))}
                                   for k, v in on_nodes.items() if k != "truth"}
    log(f"coverage {json.dumps(metrics['coverage'])}; neural vs grid {json.dumps(metrics['neural_vs_grid'])}")
    t = lap("set_metrics_s", t)

    # Closed loop from random starts inside each set.
    gen = torch.Generator().manual_seed(ev.seed)
    cand = sample_arena_states(vehicle, ev.candidates, ev.start_omega, gen)
    cand_v = values_on(values, cand)
    inside = {k: np.flatnonzero(v > 0) for k, v in cand_v.items()}
    mean_only = np.flatnonzero((cand_v["mean"] > 0) & (cand_v["ours"] <= 0))
    dubins_only = np.flatnonzero((cand_v["dubins"] > 0) & (cand_v["ours"] <= 0))
    plan = {"mean_controller": ("mean", inside["mean"], False), "ours_controller": ("ours", inside["ours"], False),
            "dubins_filter": ("dubins", inside["dubins"], True), "ours_filter": ("ours", inside["ours"], True),
            "mean_controller_outside_ours": ("mean", mean_only, False),
            "dubins_filter_outside_ours": ("dubins", dubins_only, True),
            "ours_grid_controller": ("ours_grid", inside["ours_grid"], False),
            "ours_grid_filter": ("ours_grid", inside["ours_grid"], True)}
    if "ours_uncertified" in values:
        plan.update({"ours_uncertified_controller": ("ours_uncertified", inside["ours_uncertified"], False),
                     "ours_uncertified_filter": ("ours_uncertified", inside["ours_uncertified"], True)})
    tests = {}
    for entry, (key, idx, filtered) in plan.items():
        idx = idx[: ev.starts]
        if idx.size == 0:
            tests[entry] = {"exit_rate": None, "starts": 0, "exits": 0}
            continue
        tests[entry] = exit_summary(closed_loop(vehicle, values[key], cand[idx], ev, filtered, ev.seed + 1))
        log(f"{entry}: {json.dumps(tests[entry])}")
    metrics["exit_rate"] = {e: tests[e]["exit_rate"] for e in ENTRIES}
    metrics["starts"] = {e: tests[e]["starts"] for e in ENTRIES}
    metrics["closed_loop"] = tests
    t = lap("closed_loop_s", t)

    metrics["figures"] = make_figures(values, vehicle, cfg, out, log)
    lap("figures_s", t)
    metrics["wall_times_s"] = {**times, "total_s": time.perf_counter() - started}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    log(f"wrote {out / 'metrics.json'} in {metrics['wall_times_s']['total_s']:.0f} s: exit rates "
        f"{json.dumps(metrics['exit_rate'])}")
    return metrics
