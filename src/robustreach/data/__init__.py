"""Data stage: simulated rollouts, users' trajectory files, the transition dataset and its DataModule."""
from .dataset import DataError, TransitionDataset
from .rollouts import RolloutConfig, collect_rollouts
from .trajectories import TrajectoryFileConfig, finite_difference_transitions, load_trajectories
from .vehicle_trajectories import VehicleTrajectoryConfig, collect_trajectories


def __getattr__(name: str):
    # The DataModule pulls in Lightning; a robot loading a filter checkpoint should not pay for it.
    if name == "TransitionDataModule":
        from .datamodule import TransitionDataModule
        return TransitionDataModule
    raise AttributeError(f"module 'robustreach.data' has no attribute {name!r}")


__all__ = ["TransitionDataModule", "DataError", "TransitionDataset", "RolloutConfig", "collect_rollouts",
           "TrajectoryFileConfig", "finite_difference_transitions", "load_trajectories", "VehicleTrajectoryConfig",
           "collect_trajectories"]
