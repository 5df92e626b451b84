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
    """

    shape: list[int] = field(default_factory=lambda: [201, 201])
    accuracy: str | None = None
    horizon: float | None = 0.7
    save_times: int | None = None
    device: str = "cpu"
    progress: bool = True


def resolve_accuracy(solver: SolverSettings, accuracy: str | None) -> SolverSettings:
    """``solver`` with ``grid.accuracy`` applied by the rule in :class:`GridConfig`."""
    if accuracy is None:
        return solver
    if accuracy not in PRESETS:
        raise ValueError(f"grid.accuracy: unknown preset {accuracy!r}; known: {list(PRESETS)}")
    if solver.accuracy is not None and solver.accuracy != accuracy:
        raise ValueError(f"grid.accuracy={accuracy!r} and solver.accuracy={solver.accuracy!r} disagree; set one")
    return solver.replace(accuracy=accuracy)


@command("solve-grid", "Solve the robust reachability problem on a grid and write a value-function .npz.",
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
