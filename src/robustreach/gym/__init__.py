"""gymnasium in and out (the optional ``gym`` extra: ``pip install robustreach[gym]``).

- :func:`collect_transitions`: transitions ``(x, u, xdot)`` from any env with a Box action space.
- :class:`SafetyFilterWrapper`: a ``gymnasium.ActionWrapper`` that filters an agent's actions.
- :class:`GymPlant`: an env as a plant for :mod:`robustreach.evaluate.closed_loop`.

Only this package imports gymnasium, and only when one of these names is used; the config dataclasses
(:mod:`robustreach.gym.config`) import without it.
"""
from __future__ import annotations

from .config import GymCollectConfig, GymEnvConfig, GymError

_LAZY = {"collect_transitions": "collect", "SafetyFilterWrapper": "wrapper", "GymPlant": "env",
         "EnvState": "env", "make_env": "env"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'robustreach.gym' has no attribute {name!r}")


__all__ = ["GymCollectConfig", "GymEnvConfig", "GymError", *_LAZY]
