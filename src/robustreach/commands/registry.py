"""The command registry: each ``robustreach`` subcommand registers its config sections, flags and handler."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, NamedTuple


class CommandSpec(NamedTuple):
    """One subcommand: its help line, config sections (dataclasses), plain flags and handler."""

    help: str
    sections: dict[str, type]
    flags: dict[str, tuple[Any, Any, str]]  # flag -> (type, default, help)
    handler: Callable


REGISTRY: dict[str, CommandSpec] = {}


def command(name: str, help_text: str, sections: dict[str, type], flags: dict[str, tuple[Any, Any, str]] | None = None):
    """Register a subcommand: its config sections (dataclasses) and plain flags."""
    def register(fn: Callable) -> Callable:
        REGISTRY[name] = CommandSpec(help_text, sections, flags or {}, fn)
        return fn
    return register


def write_config(path: Path, resolved: dict) -> None:
    """The resolved config beside an output file (``<out>.config.json``)."""
    path.with_suffix(path.suffix + ".config.json").write_text(json.dumps(resolved, indent=2))
