"""``robustreach collect``: simulated rollouts or a user's trajectory file -> a transition dataset."""
from __future__ import annotations

from ..config import SystemConfig
from ..data.rollouts import RolloutConfig
from ..data.trajectories import TrajectoryFileConfig
from .registry import command


@command("collect", "Collect a transition dataset: simulated rollouts, or a user's trajectory file.",
         {"system": SystemConfig, "data": RolloutConfig, "trajectories": TrajectoryFileConfig},
         {"out": (str, "results/pendulum/data.npz", "where to write the dataset (.npz)")})
def collect(system: SystemConfig, data: RolloutConfig, trajectories: TrajectoryFileConfig, out: str,
            resolved_config: dict) -> None:
    from ..data import collect_rollouts, load_trajectories

    plant = system.build()
    if trajectories.path:
        dataset = load_trajectories(trajectories, plant.domain)
        dataset.meta["system"] = plant.describe()
    else:
        dataset = collect_rollouts(plant, data)
    path = dataset.save(out)
    print(f"wrote {len(dataset)} transitions of {plant.name} to {path}")
