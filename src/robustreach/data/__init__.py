"""Data stage: simulated rollouts, users' trajectory files, the transition dataset and its DataModule."""
from .datamodule import TransitionDataModule
from .dataset import DataError, TransitionDataset
from .rollouts import RolloutConfig, collect_rollouts
from .trajectories import TrajectoryFileConfig, finite_difference_transitions, load_trajectories

__all__ = ["TransitionDataModule", "DataError", "TransitionDataset", "RolloutConfig", "collect_rollouts", "TrajectoryFileConfig",
           "finite_difference_transitions", "load_trajectories"]
