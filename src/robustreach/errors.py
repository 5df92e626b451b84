"""Error types shared by every layer; this module imports nothing from robustreach."""
from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input: the CLI prints one line and exits 2.

    Raise it (or a subclass) with a message that names the input and says what is wrong, e.g.
    ``UserError(f"{path}: row 3 has 4 columns, expected 5")``. Internal bugs must not use it: those keep
    their traceback.
    """


class ConfigError(UserError, ValueError):
    """A config value (a YAML key, a ``--section.key`` override) that is missing, misspelt or out of range.

    It is also a :class:`ValueError`, so code that catches ``ValueError`` keeps working.
    """


class CheckpointError(UserError, ValueError):
    """The one checkpoint error: a file that is missing, unreadable (truncated, foreign, tampered, holding
    code) or for another system. The message names the file and what is wrong."""


class MissingCheckpointError(CheckpointError, FileNotFoundError):
    """No file at the checkpoint path (both a ``CheckpointError`` and a ``FileNotFoundError``)."""


__all__ = ["UserError", "ConfigError", "CheckpointError", "MissingCheckpointError"]
