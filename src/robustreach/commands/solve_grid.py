"""``robustreach solve-grid``: the robust reachability problem on a grid.

Module-level imports are config dataclasses only (no torch): the solver loads inside the handler.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..config import SystemConfig
from ..grid.settings import PRESETS, SolverSettings
from ..uncertainty.config import BoundsConfig
from .registry import command


@dataclass
class GridConfig:
    """The grid solve.

    Args:
        shape: nodes per dimension.
        accuracy: ``low | medium | high | very_high``: the same preset as ``solver.accuracy`` (kept here
            because configs set it here). The rule: a preset fills ``solver.upwind`` and
            ``solver.integrator`` only where those are not given; an explicit ``--solver.upwind`` or
            ``--solver.integrator`` always wins. A different ``solver.accuracy`` as well is an error.
        horizon: seconds of time-to-go; null: until convergence (``solver.tolerance``).
        save_times: evenly spaced snapshots ``V(x, tau)`` to keep in the checkpoint (null: none).
        device: ``cpu`` or ``cuda``.
        progress: show a progress bar.
        hold: seconds a control is held (sample and hold: a gymnasium env's ``dt``). Set, the discrete-time
            robust recursion is solved (:func:`robustreach.grid.discrete.solve_discrete`) over ``horizon /
            hold`` holds (the horizon must be a whole number of holds; null: until the largest change a hold
            is at most ``DiscreteSettings.tolerance``, 1e-5, or a fixed point), and the checkpoint carries
            ``hold`` as its ``dt``: ``load_filter``, ``evaluate`` and the gym wrapper then check every held step
            on the model's worst-case box. Null: continuous time. ``solver.*`` and ``accuracy`` apply to
            continuous time only, the ``hold_*`` keys to a hold only (set otherwise, they warn).
        hold_substeps: sub-steps of the box integration over one hold (more: tighter boxes, larger set).
        hold_controls: candidate held values per control component (the bounds, 0 and an even grid).
    """

    shape: list[int] = field(default_factory=lambda: [201, 201])
    accuracy: str | None = None
    horizon: float | None = 0.7
    save_times: int | None = None
    device: str = "cpu"
    progress: bool = True
    hold: float | None = None
    hold_substeps: int = 4
    hold_controls: int = 3


def resolve_accuracy(solver: SolverSettings, accuracy: str | None) -> SolverSettings:
    """``solver`` with ``grid.accuracy`` applied by the rule in :class:`GridConfig`."""
    if accuracy is None:
        return solver
    if accuracy not in PRESETS:
        raise ValueError(f"grid.accuracy: unknown preset {accuracy!r}; known: {list(PRESETS)}")
    if solver.accuracy is not None and solver.accuracy != accuracy:
        raise ValueError(f"grid.accuracy={accuracy!r} and solver.accuracy={solver.accuracy!r} disagree; set one")
    return solver.replace(accuracy=accuracy)


@command("solve-grid", "Solve the robust reachability problem on a grid (continuous time, or sample and hold with "
                       "--grid.hold) and write a value-function .npz.",
         {"system": SystemConfig, "model": BoundsConfig, "grid": GridConfig, "solver": SolverSettings},
         {"out": (str, "results/pendulum/truth_grid.npz", "value-function checkpoint to write (.npz)")})
def solve_grid(system: SystemConfig, model: BoundsConfig, grid: GridConfig, solver: SolverSettings, out: str,
               resolved_config: dict) -> None:
    import warnings

    from ..grid import Grid, GridValue, solve_brt
    from ..uncertainty import build_uncertain_model

    settings = resolve_accuracy(solver, grid.accuracy)
    plant = system.build()
    uncertain = build_uncertain_model(plant, model)
    g = Grid.from_domain(plant.domain, grid.shape)
    if grid.hold is not None:
        if solver != SolverSettings() or grid.accuracy is not None:
            warnings.warn("solve-grid: solver.* and grid.accuracy apply to continuous time; with grid.hold they are "
                          "not used")
        return solve_held_grid(plant, uncertain, g, grid, out, resolved_config)
    if (grid.hold_substeps, grid.hold_controls) != (GridConfig.hold_substeps, GridConfig.hold_controls):
        warnings.warn("solve-grid: grid.hold_substeps and grid.hold_controls apply with grid.hold only; not used")
    solution = solve_brt(uncertain, plant.failure, g, settings, grid.horizon, save_times=grid.save_times,
                         device=grid.device, progress=grid.progress)
    # The checkpoint records the settings in effect and how the solve went (edges, monotonicity, settling).
    config = {**resolved_config, "solve": {"settings": settings.to_dict(), **solution.diagnostics()}}
    value = GridValue.from_solution(solution, g, plant.describe(), plant.controls, plant.domain, config)
    path = value.save(out)
    stop = {True: "converged", False: "did not converge", None: "horizon reached"}[solution.converged]
    print(f"{uncertain.name}: {solution.steps} steps to time-to-go {solution.stop_time:.3f} s ({stop}), "
          f"{solution.wall_time:.2f} s ({solution.backend}); safe share {(solution.value > 0).float().mean():.1%}; "
          f"wrote {path}")
    if solution.late_change is not None:
        print(f"settling: the safe set changed by {solution.late_change:.2%} of its size over the last 20% of the "
              f"horizon (time-to-go {solution.late_from:.3f} -> {solution.stop_time:.3f} s)"
              + ("; a longer horizon would shrink it further" if solution.late_change > 0.01 else ""))
    print(f"monotone in the horizon: largest rise of V between steps {solution.max_increase:.3g}")
    for note in solution.caveats:
        warnings.warn(f"solve-grid: {note} (recorded in the checkpoint's config)")


def solve_held_grid(plant, uncertain, g, grid: GridConfig, out: str, resolved_config: dict) -> None:
    """The sample-and-hold branch of ``solve-grid``: a :class:`~robustreach.grid.discrete_value.DiscreteGridValue`."""
    import warnings

    from ..filter.discrete import DiscreteSafetyFilter
    from ..filter.invariance import set_invariance
    from ..grid.discrete import DiscreteSettings, hold_count, solve_discrete
    from ..grid.discrete_value import DiscreteGridValue

    steps = hold_count(grid.horizon, grid.hold)
    if grid.hold_controls < 2 or grid.hold_substeps < 1:
        raise ValueError(f"grid.hold_controls must be >= 2 (the bounds at least) and grid.hold_substeps >= 1, got "
                         f"{grid.hold_controls} and {grid.hold_substeps}")
    settings = DiscreteSettings(dt=grid.hold, substeps=grid.hold_substeps, controls_per_axis=grid.hold_controls)
    save_every = None if not grid.save_times else max(1, -(-(steps or settings.max_steps) // grid.save_times))
    solution = solve_discrete(uncertain, plant.failure, g, settings, steps, save_every=save_every,
                              device=grid.device, progress=grid.progress)
    used = {k: v for k, v in resolved_config.items() if k != "solver"}  # solver.* is continuous time's
    config = {**used, "solve": solution.diagnostics()}
    value = DiscreteGridValue.from_solution(solution, g, plant.describe(), plant.controls, plant.domain, config)
    # Whether the set is invariant under its own filter (a deployment longer than the horizon needs it).
    violations = (set_invariance(DiscreteSafetyFilter(value, outside="safe"), 2000, 0)[0]
                  if bool((solution.value > 0).any()) else None)  # an empty set: nothing to sample
    value.config["solve"]["one_step_violations"] = violations
    path = value.save(out)
    if solution.converged:
        stop = "a fixed point: the set holds for ever"
    elif solution.settled:
        stop = (f"settled: the last change {solution.changes[-1]:.3g} <= tolerance {settings.tolerance:g}, not a fixed "
                f"point; the value covers {solution.steps * grid.hold:g} s")
    elif steps is None:
        stop = (f"did NOT converge within {settings.max_steps} holds: last change {solution.changes[-1]:.3g} > "
                f"tolerance {settings.tolerance:g}; the value covers {solution.steps * grid.hold:g} s")
    else:
        stop = "horizon reached"
    print(f"{uncertain.name}: {solution.steps} holds of {grid.hold:g} s ({stop}), boxes {solution.box_time:.2f} s, "
          f"iteration {solution.wall_time:.2f} s; safe share {(solution.value > 0).float().mean():.1%}; wrote {path}")
    if solution.late_change is not None:
        print(f"settling: the safe set changed by {solution.late_change:.2%} of its size over the last 20% of the "
              f"holds (time-to-go {solution.late_from:.3f} -> {solution.steps * grid.hold:.3f} s)"
              + ("; more holds would shrink it further" if solution.late_change > 0.01 else ""))
    if violations is not None:
        print(f"invariance: {violations:.2%} of 2,000 states uniform in the set have no held control that keeps every "
              "next state of the model in it" + ("; not invariant under its filter: a longer grid.horizon may make it so"
                                                   if violations > 0 else " (invariant on the model)"))
    if solution.info.get("unenclosed_share"):
        print(f"note: {solution.info['unenclosed_share']:.2%} of (node, control) holds had no verified enclosure "
              "and count as failure (a finer grid or a shorter hold helps)")
    for note in solution.settings.caveats():
        warnings.warn(f"solve-grid: {note} (recorded in the checkpoint's config)")
