"""Config sections of the gymnasium adapter (plain dataclasses: importing them needs no gymnasium)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ..errors import UserError


class GymError(UserError, ValueError):
    """A gymnasium environment robustreach cannot use as asked (unknown id, action space, state map)."""


@dataclass
class GymEnvConfig:
    """A gymnasium environment and how to read its state.

    Args:
        env: gymnasium id, e.g. ``InvertedPendulum-v5`` (empty: no gym environment).
        kwargs: keyword arguments for ``gymnasium.make`` (e.g. ``{frame_skip: 1}``).
        state: ``auto`` (MuJoCo envs: ``concatenate(qpos, qvel)`` of ``env.unwrapped.data``, others: the
            observation), ``mujoco``, ``observation``, or ``package.module:function`` mapping
            ``(observation, env) -> state`` (``env`` is the unwrapped env).
    """

    env: str = ""
    kwargs: dict = field(default_factory=dict)
    state: str = "auto"


@dataclass
class GymCollectConfig(GymEnvConfig):
    """Exploration in a gymnasium environment for ``robustreach collect --gym.env ...``.

    Args:
        samples: transitions to collect.
        hold: env steps each uniform random action is held.
        run_steps: env steps from one reset to the next (a run also ends when the env terminates or the
            state leaves the declared domain).
        reset: ``auto`` (``domain`` where the env can be set to a state, else ``env``), ``domain`` (uniform
            random states of the system's domain via ``set_state``), ``env`` (the env's own resets).
        labels: ``forward`` (``(x(t + dt) - x(t)) / dt`` at ``x(t)``: first order, off the derivative by about
            ``dt / 2 * xddot``) or ``central`` (``(x(t + dt) - x(t - dt)) / (2 dt)`` at ``x(t)``, both steps under
            the same held action, so it needs ``hold >= 2``: second order; a label is kept only if both
            neighbours lie inside the domain, so contact with something beyond it, e.g. a rail end, is left out).
        seed: seeds the env, the actions and the reset states.
    """

    samples: int = 5000
    hold: int = 1
    run_steps: int = 20
    reset: Literal["auto", "domain", "env"] = "auto"
    labels: Literal["forward", "central"] = "forward"
    seed: int = 0
