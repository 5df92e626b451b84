"""The ``robustreach`` subcommands: one module a command, listed in :data:`COMMANDS`.

The table is static so that ``robustreach --help`` (and the parser of one command) never imports the
other commands' modules: Lightning, the grid solver and the studies load only for the command that runs.
A new command is one module that calls :func:`~robustreach.commands.registry.command`, plus one line here.
"""
from __future__ import annotations

import importlib
import importlib.util

from .registry import REGISTRY, CommandSpec, command

# name -> (help line for `robustreach --help`, module in this package). "reproduce pendulum" is the
# subcommand "pendulum" of the group "reproduce". The help line repeats the one the module registers
# (tests/test_cli.py checks they agree).
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("Collect a transition dataset: simulated rollouts, or a user's trajectory file.", "collect"),
    "fit-ensemble": ("Train the control-affine ensemble on a dataset and write a Lightning checkpoint.",
                     "fit_ensemble"),
    "coverage": ("Report how often the realised model error lies inside the uncertainty bounds.", "coverage"),
    "solve-grid": ("Solve the robust reachability problem on a grid (continuous time, or sample and hold with "
                   "--grid.hold) and write a value-function .npz.",
                   "solve_grid"),
    "fit-value": ("Train the DeepReach-style neural value function and write a .ckpt checkpoint.", "fit_value"),
    "evaluate": ("Closed-loop evaluation: filtered and unfiltered episodes -> a metrics JSON and a figure.",
                 "evaluate"),
    "reproduce pendulum": ("Reproduce the paper's pendulum study: safe sets, baselines, ablation over M.",
                           "reproduce"),
    "reproduce turtlebot": ("Reproduce the paper's TurtleBot study on the simulated payload vehicle.", "reproduce"),
    "reproduce gym": ("Safety under sample and hold on an unmodified gymnasium env (MuJoCo's cart-pole).",
                      "reproduce"),
}


def available() -> dict[str, str]:
    """The commands whose module is present, name -> help line, without importing any of them."""
    return {name: help_line for name, (help_line, module) in COMMANDS.items()
            if importlib.util.find_spec(f"{__name__}.{module}") is not None}


def load(name: str) -> CommandSpec:
    """Import the module of one command (only that one) and return what it registered."""
    if name not in COMMANDS:
        raise KeyError(f"unknown command {name!r}; known: {sorted(COMMANDS)}")
    importlib.import_module(f"{__name__}.{COMMANDS[name][1]}")
    if name not in REGISTRY:
        raise RuntimeError(f"commands/{COMMANDS[name][1]}.py does not register {name!r}")
    return REGISTRY[name]


__all__ = ["COMMANDS", "REGISTRY", "CommandSpec", "available", "command", "load"]
