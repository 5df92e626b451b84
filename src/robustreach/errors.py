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


__all__ = ["UserError", "ConfigError"]
