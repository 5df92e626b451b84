"""Config sections shared by the commands: which system, how Lightning trains, where logs go."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from .systems import ControlAffineSystem, make_system


@dataclass
class SystemConfig:
    """A registered system and its constants, e.g. ``name: inverted_pendulum, params: {max_torque: 0.25}``."""

    name: str = "inverted_pendulum"
    params: dict = field(default_factory=dict)

    def build(self) -> ControlAffineSystem:
        return make_system(self.name, **self.params)


@dataclass
class LoggerConfig:
    """Experiment logging. ``wandb`` runs offline by default (``wandb sync`` uploads later);
    ``csv`` and ``tensorboard`` need nothing; ``none`` turns logging off."""

    kind: Literal["wandb", "csv", "tensorboard", "none"] = "wandb"
    project: str = "robustreach"
    save_dir: str = "logs"
    name: str | None = None
    offline: bool = True


@dataclass
class TrainerConfig:
    """What the Lightning Trainer gets. Several GPUs: ``accelerator: gpu, devices: 4, strategy: ddp``;
    several nodes: also ``num_nodes`` (launch one process per node with torchrun or SLURM)."""

    accelerator: str = "auto"
    devices: int | str = "auto"
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str = "32-true"
    progress_bar: bool = True
    default_root_dir: str = "logs"
    deterministic: bool = False


def make_logger(cfg: LoggerConfig, run_name: str):
    """A Lightning logger that never needs the network (wandb offline unless the user opts in)."""
    name = cfg.name or run_name
    Path(cfg.save_dir).mkdir(parents=True, exist_ok=True)
    if cfg.kind == "none":
        return False
    if cfg.kind == "csv":
        from lightning.pytorch.loggers import CSVLogger
        return CSVLogger(cfg.save_dir, name=name)
    if cfg.kind == "tensorboard":
        from lightning.pytorch.loggers import TensorBoardLogger
        return TensorBoardLogger(cfg.save_dir, name=name)
    from lightning.pytorch.loggers import WandbLogger
    if cfg.offline:
        os.environ.setdefault("WANDB_MODE", "offline")
    os.environ.setdefault("WANDB_SILENT", "true")
    return WandbLogger(project=cfg.project, name=name, save_dir=cfg.save_dir, offline=cfg.offline)


def trainer_kwargs(cfg: TrainerConfig, logger_cfg: LoggerConfig, run_name: str) -> dict:
    """Keyword arguments for ``lightning.pytorch.Trainer`` from the two config sections."""
    return dict(accelerator=cfg.accelerator, devices=cfg.devices, strategy=cfg.strategy, num_nodes=cfg.num_nodes,
                precision=cfg.precision, enable_progress_bar=cfg.progress_bar, default_root_dir=cfg.default_root_dir,
                deterministic=cfg.deterministic, logger=make_logger(logger_cfg, run_name), enable_model_summary=False)


def quiet_lightning() -> None:
    """Silence Lightning's per-fit banners (GPU/TPU availability, tips) in loops of many small fits."""
    import logging
    import warnings

    for name in ("lightning.pytorch", "lightning.fabric", "pytorch_lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=r".*LeafSpec.*")
    warnings.filterwarnings("ignore", message=r".*does not have many workers.*")


def set_threads(threads: int | None = None) -> int:
    """Use every core for intra-op work (2 here) and one inter-op thread; returns the count."""
    n = threads or int(os.environ.get("ROBUSTREACH_THREADS", 0)) or (os.cpu_count() or 1)
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set once in this process
        pass
    return n
