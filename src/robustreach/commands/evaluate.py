"""``robustreach evaluate``: closed-loop episodes with and without the safety filter.

On a gymnasium env (``--gym.env``) or, without one, on the checkpoint's own system stepping with its
known dynamics every ``--dt`` seconds. Writes a metrics JSON (``--out``) and a figure beside it.
"""
from __future__ import annotations

from typing import Optional

from ..gym.config import GymEnvConfig
from .registry import command


@command("evaluate", "Closed-loop evaluation: filtered and unfiltered episodes -> a metrics JSON and a figure.",
         {"gym": GymEnvConfig},
         {"checkpoint": (str, "checkpoints/pendulum/robust_grid.npz", "value-function checkpoint (.npz or .ckpt)"),
          "policy": (str, "random", "nominal policy: random, zero, push (drives toward failure) or package.module:callable"),
          "episodes": (int, 20, "episodes with and without the filter (the same starts)"),
          "steps": (int, 200, "steps an episode"),
          "start": (str, "inside", "inside (random states of the safe set, set in the plant) or env (its own resets)"),
          "dt": (Optional[float], None, "step of a built-in plant without gym [s] (default 0.01, or a discrete-time "
                                        "checkpoint's hold; a gym env has its own)"),
          "threshold": (float, 0.0, "the filter acts when V(x) <= level + threshold"),
          "mode": (str, "switch", "filter mode: switch or smooth"),
          "seed": (int, 0, "seeds starts, policies and the env"),
          "out": (str, "results/evaluate/metrics.json", "metrics JSON to write; the figure goes beside it (.png)")})
def evaluate_command(gym: GymEnvConfig, checkpoint: str, policy: str, episodes: int, steps: int, start: str,
                     dt: float | None, threshold: float, mode: str, seed: int, out: str, resolved_config: dict) -> None:
    from pathlib import Path

    from ..evaluate.closed_loop import SystemPlant, compare_filtered, plot_closed_loop
    from ..files import write_json
    from ..filter.loading import check_hold, filter_hold, load_filter
    from ..systems import rebuild_system

    options = {"threshold": threshold, "mode": mode, "outside": "safe"}
    safety_filter = load_filter(checkpoint, **options)  # a discrete-time checkpoint: the sample-and-hold filter
    hold = filter_hold(safety_filter)
    system = rebuild_system(safety_filter.value_function.system)
    if gym.env:
        from ..gym.env import EnvState, GymPlant, make_env

        if dt is not None:
            raise ValueError("--dt applies to built-in plants only; a gym env steps by its own dt")
        env = make_env(gym.env, gym.kwargs)
        plant = GymPlant(env, EnvState(env, gym.state, system.state_dim))
        where = f"gym {gym.env}"
    else:
        plant = SystemPlant(system, dt if dt is not None else hold if hold is not None else 0.01)
        where = f"{system.name} (own dynamics)"
    check_hold(safety_filter, plant.dt, where)
    metrics = compare_filtered(plant, safety_filter, lambda x: system.failure_np(x)[0], policy, episodes, steps,
                               start, seed)
    metrics.update(checkpoint=str(checkpoint), plant=where, system=system.name, config=resolved_config)
    path = write_json(out, metrics)
    figure = plot_closed_loop(metrics, Path(out).with_suffix(".png"), f"{where}: policy {policy}")
    horizon = metrics["settings"]["value_horizon"]
    if horizon is not None and steps * plant.dt > horizon + 1e-9:
        print(f"note: episodes last {steps * plant.dt:g} s, the value's guarantee {horizon:g} s (its horizon); "
              "failures after that are not the filter's promise")
    f, u = metrics["filtered"], metrics["unfiltered"]
    print(f"{where}, policy {policy}, {episodes} episodes x {steps} steps: failure rate {u['failure_rate']:.0%} "
          f"unfiltered, {f['failure_rate']:.0%} filtered (interventions {f['intervention_rate']:.1%} of steps); "
          f"wrote {path} and {figure}")
