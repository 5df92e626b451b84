"""Config of the ``fit-ensemble`` command: the ensemble's architecture, optimiser and data split."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class EnsembleConfig:
    """The control-affine ensemble (defaults: the paper's pendulum setting).

    Args:
        num_members: ensemble size ``N_m``.
        hidden: hidden widths of each sub-net ``NN1``, ``NN2``.
        activation: hidden activation.
        lr: Adam learning rate.
        weight_decay: Adam L2 penalty.
        input_dims: state dims the nets see (None: all); a vehicle's ``px, py`` can be dropped.
        periodic_inputs: dims fed as ``(sin, cos)``.
        bootstrap: each member trains on its own bootstrap resample.
        std_ddof: 0 for the population std across members (numpy's default), 1 for the sample std.
        seed: member initialisations and bootstrap draws.
        max_epochs: training epochs.
    """

    num_members: int = 5
    hidden: list[int] = field(default_factory=lambda: [256, 256, 256])
    activation: str = "relu"
    lr: float = 2e-4
    weight_decay: float = 0.0
    input_dims: list[int] | None = None
    periodic_inputs: list[int] = field(default_factory=list)
    bootstrap: bool = False
    std_ddof: int = 0
    seed: int = 0
    max_epochs: int = 128

    def module_kwargs(self) -> dict:
        kw = asdict(self)
        kw.pop("max_epochs")
        return kw


@dataclass
class SplitConfig:
    """How the dataset is split and batched (fractions: train, validation, calibration)."""

    fractions: list[float] = field(default_factory=lambda: [0.8, 0.2, 0.0])
    batch_size: int = 256
    seed: int = 0


@dataclass
class CheckpointConfig:
    """Training checkpoints of ``fit-ensemble``, to resume a killed or interrupted fit with ``--resume``.

    Args:
        dir: folder of ``last.ckpt`` and the kept ``epoch-NNNN.ckpt`` (default: ``<out>_training/``
            beside ``--out``).
        every_n_epochs: keep a numbered checkpoint after every this many epochs (0: none).
        last_every_n_epochs: overwrite ``last.ckpt`` after every this many epochs (0: only on SIGINT and
            after the last epoch). One save of the paper's pendulum ensemble (16 MB) costs about as much
            as one epoch of its training, hence not every epoch by default.
    """

    dir: str | None = None
    every_n_epochs: int = 50
    last_every_n_epochs: int = 5
