"""The command registry: each ``robustreach`` subcommand registers its config sections, flags and handler."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable


@dataclass(frozen=True)
class CommandSpec:
    """One subcommand: its help line, config sections (dataclasses), plain flags and handler.

    ``flags`` maps a flag name to ``(type, default, help)``. A flag named ``out`` is the command's output:
    the CLI checks it is writable before the handler runs and protects shipped files from it (see
    :mod:`robustreach.cli`). The handler gets one keyword argument a section and a flag (dashes become
    underscores), plus ``resolved_config``: the whole resolved config as plain JSON data.
    """

    name: str
    help: str
    sections: dict[str, type]
    flags: dict[str, tuple[Any, Any, str]]
    handler: Callable[..., Any]


REGISTRY: dict[str, CommandSpec] = {}


def command(name: str, help_text: str, sections: dict[str, type],
            flags: dict[str, tuple[Any, Any, str]] | None = None) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Register a subcommand: its config sections (dataclasses) and plain flags."""
    def register(fn: Callable[..., Any]) -> Callable[..., Any]:
        REGISTRY[name] = CommandSpec(name, help_text, sections, flags or {}, fn)
        return fn
    return register


def write_config(path: Path, resolved: dict) -> Path:
    """The resolved config beside an output file (``<out>.config.json``), written atomically."""
    from ..files import write_json

    return write_json(Path(path).with_suffix(Path(path).suffix + ".config.json"), resolved)
