"""``robustreach collect``: simulated rollouts, a user's trajectory file or a gymnasium env -> a dataset."""
from __future__ import annotations

from ..config import SystemConfig
from ..data.rollouts import RolloutConfig
from ..data.trajectories import TrajectoryFileConfig
from ..gym.config import GymCollectConfig
from .registry import command


@command("collect", "Collect a transition dataset: simulated rollouts, or a user's trajectory file.",
         {"system": SystemConfig, "data": RolloutConfig, "trajectories": TrajectoryFileConfig, "gym": GymCollectConfig},
         {"out": (str, "results/pendulum/data.npz", "where to write the dataset (.npz)")})
def collect(system: SystemConfig, data: RolloutConfig, trajectories: TrajectoryFileConfig, gym: GymCollectConfig,
            out: str, resolved_config: dict) -> None:
    plant = system.build()
    if trajectories.path and gym.env:
        raise ValueError("give either trajectories.path (a file) or gym.env (an environment), not both")
    if gym.env:
        from ..gym.collect import collect_transitions

        dataset = collect_transitions(plant, gym)
    elif trajectories.path:
        from dataclasses import replace

        from ..data import load_trajectories

        # A declared system names its states and controls: by default those are the file's columns.
        declared = getattr(plant, "declaration", None) is not None
        if declared and not trajectories.states:
            trajectories = replace(trajectories, states=list(plant.domain.names))
        if declared and not trajectories.controls:
            trajectories = replace(trajectories, controls=list(plant.control_names))
        dataset = load_trajectories(trajectories, plant.domain)
        dataset.meta["system"] = plant.describe()
    else:
        from ..data import collect_rollouts

        dataset = collect_rollouts(plant, data)
    path = dataset.save(out)
    print(f"wrote {len(dataset)} transitions of {plant.name} from {dataset.meta.get('source', 'simulation')} to {path}")
