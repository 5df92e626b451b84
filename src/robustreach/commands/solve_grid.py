"""``robustreach solve-grid``: the robust reachability problem on a grid."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..config import SystemConfig
from ..uncertainty.build import BoundsConfig
from .registry import command


@dataclass
class GridConfig:
    """The grid solve: nodes per dimension, horizon (None: until convergence), saved snapshots, device.

    ``accuracy`` (``low | medium | high | very_high``), when set, picks ``solver.upwind`` and
    ``solver.integrator`` from the preset of that name."""

    shape: list[int] = field(default_factory=lambda: [201, 201])
    accuracy: str | None = None
    horizon: float | None = 0.7
    save_times: int | None = None
    device: str = "cpu"
    progress: bool = True


def _solver_settings_type():
    from ..grid.settings import SolverSettings
    return SolverSettings


@command("solve-grid", "Solve the robust reachability problem on a grid and write a value-function .npz.",
         {"system": SystemConfig, "model": BoundsConfig, "grid": GridConfig, "solver": _solver_settings_type()},
         {"out": (str, "results/pendulum/truth_grid.npz", "value-function checkpoint to write (.npz)")})
def solve_grid(system: SystemConfig, model: BoundsConfig, grid: GridConfig, solver, out: str,
               resolved_config: dict) -> None:
    from ..grid import Grid, GridValue, solve_brt
    from ..uncertainty import build_uncertain_model

    plant = system.build()
    uncertain = build_uncertain_model(plant, model)
    g = Grid.from_domain(plant.domain, grid.shape)
    if grid.accuracy:
        from ..grid.settings import PRESETS
        if grid.accuracy not in PRESETS:
            raise ValueError(f"grid.accuracy: unknown preset {grid.accuracy!r}; known: {list(PRESETS)}")
        solver = solver.replace(**PRESETS[grid.accuracy])
    solution = solve_brt(uncertain, plant.failure, g, solver, grid.horizon, save_times=grid.save_times,
                         device=grid.device, progress=grid.progress)
    value = GridValue.from_solution(solution, g, plant.describe(), plant.controls, plant.domain, resolved_config)
    path = value.save(out)
    stop = "converged" if solution.converged else ("did not converge" if solution.converged is False else "horizon reached")
    print(f"{uncertain.name}: {solution.steps} steps to time-to-go {solution.stop_time:.3f} s ({stop}), "
          f"{solution.wall_time:.2f} s; safe share {(solution.value > 0).float().mean():.1%}; wrote {path}")
