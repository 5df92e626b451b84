"""Config sections shared by the commands: which system, how Lightning trains, where logs go.

Plain dataclasses only, cheap to import (no torch, no Lightning): the CLI builds its parsers from them.
The runtime helpers that act on them (loggers, Trainer arguments, threads) live in
:mod:`robustreach.runtime`.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import Any, Literal

from .errors import ConfigError, UserError



@dataclass
class SystemConfig:
    """Which system: a registered one, one from the user's code, or one declared here with no code.

    - ``name: inverted_pendulum`` (registered), ``params: {max_torque: 0.25}`` its constants;
    - ``name: my_package.robots:MyRobot`` (an import path; constants in ``params``), or ``name: robot.yaml``
      (a file holding a declaration);
    - a declaration: ``states``, ``controls``, ``keep_in`` / ``keep_out`` (see
      :mod:`robustreach.systems.declared`); ``name`` then only names it.

    Nothing given: the inverted pendulum of the paper's first study.
    """

    name: str | None = None
    params: dict = field(default_factory=dict)
    states: list[dict] | None = None
    controls: dict | None = None
    keep_in: list[dict] | None = None
    keep_out: list[dict] | None = None

    # The return type is a ControlAffineSystem; it is not annotated because jsonargparse resolves a
    # dataclass's TYPE_CHECKING imports, which would import torch for every command's --help.
    def build(self) -> Any:
        """The :class:`~robustreach.systems.ControlAffineSystem`; an unknown name, a misspelt or mistyped constant or a bad declaration raises
        :class:`ConfigError`."""
        from .systems import SYSTEMS, system_from_config

        if self.states is None:
            declared = [k for k in ("controls", "keep_in", "keep_out") if getattr(self, k) is not None]
            if declared:
                raise ConfigError(f"system: {', '.join(declared)} given without states: a declared system lists its states")
            if self.name is not None and not str(self.name).strip():
                raise ConfigError("system.name is empty: give a registered name, 'package.module:Class', a "
                                  "declaration file, or leave it out for the inverted pendulum")
            name = self.name or "inverted_pendulum"
            if name in SYSTEMS:  # other names (import paths, files) are the registry's to resolve and check
                check_params(SYSTEMS[name], self.params, f"system.params ({name})")
            section: dict[str, Any] = {"name": name, "params": dict(self.params)}
        else:
            section = {k: getattr(self, k) for k in ("name", "states", "controls", "keep_in", "keep_out", "params")
                       if getattr(self, k)}
        try:
            return system_from_config(section)
        except UserError:
            raise
        except ValueError as exc:  # the system's own checks (lo >= hi, ...) are the user's to fix
            raise ConfigError(f"system: {exc}") from exc


def check_params(cls: type, params: dict[str, Any], where: str) -> None:
    """Refuse constants ``cls`` does not take, and non-numbers where its signature wants a number.

    A misspelt key names the keys that exist, so the user sees the fix in the error line.
    """
    import inspect

    sig = inspect.signature(cls)
    accepted = {n: p for n, p in sig.parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    takes_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    for key, value in params.items():
        if key not in accepted:
            if takes_any:
                continue
            raise ConfigError(f"{where}: unknown constant {key!r}; known: {sorted(accepted)}")
        wanted = accepted[key].annotation
        wanted = wanted if isinstance(wanted, str) else getattr(wanted, "__name__", "")
        if wanted in ("float", "int") and (isinstance(value, bool) or not isinstance(value, numbers.Real)):
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}")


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


_MOVED = ("make_logger", "trainer_kwargs", "quiet_lightning", "set_threads")


def __getattr__(name: str) -> Any:
    # Transitional: these runtime helpers moved to robustreach.runtime; import them from there.
    if name in _MOVED:
        from . import runtime
        return getattr(runtime, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["SystemConfig", "LoggerConfig", "TrainerConfig", "check_params"]
