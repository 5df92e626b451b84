"""Control-affine ensemble of the dynamics (stage 2): members ``NN1^k(x) + NN2^k(x) u``, one vectorised pass."""
from .checkpointing import SafeCheckpointIO, TrainingCheckpoints
from .module import CHECKPOINT_KIND, EnsembleModule, load_ensemble
from .train import fit_ensemble, train_ensemble
from .vectorised import ACTIVATIONS, ControlAffineEnsembleNet

__all__ = ["EnsembleModule", "load_ensemble", "fit_ensemble", "train_ensemble", "ControlAffineEnsembleNet",
           "ACTIVATIONS", "CHECKPOINT_KIND", "SafeCheckpointIO", "TrainingCheckpoints"]
