"""``SafetyFilterWrapper``: a gymnasium ActionWrapper that filters an agent's actions on an unmodified env."""
from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import numpy as np

from ..filter import DiscreteSafetyFilter, SafetyFilter
from ..filter.loading import check_hold, filter_hold, load_filter
from .env import EnvState, _gymnasium, check_action_space, env_dt

gymnasium = _gymnasium()


def _filter_accepts(name: str) -> bool:
    return name in inspect.signature(SafetyFilter.__init__).parameters


class SafetyFilterWrapper(gymnasium.ActionWrapper):
    """Filter every action through a :class:`~robustreach.filter.SafetyFilter` before the env applies it.

    checkpoint: a value-function checkpoint path (grid ``.npz``, neural ``.ckpt``; loaded with its own filter by
    :func:`~robustreach.filter.load_filter`: a discrete-time value gets the sample-and-hold filter, whose hold must
    be the env's ``dt``) or a built ``SafetyFilter`` / ``DiscreteSafetyFilter``.
    state: how to read the env's state (see :class:`~robustreach.gym.env.EnvState`; MuJoCo envs:
    ``concatenate(qpos, qvel)``). filter_options: :class:`SafetyFilter` arguments (``threshold``,
    ``mode``, ...); ``outside`` defaults to ``"safe"``: a state beyond the solved box gets the safety
    control at the nearest solved state, flagged, never the agent's action unchecked.

    The agent's action is first clipped to the filter's control box (as the env would clip it to its
    action space). Every step's ``info["safety"]`` is ``{"value": V(x), "intervened": bool,
    "outside": bool}`` for the state the action was chosen at, plus ``"certified": bool`` with a sample-and-hold
    filter (the applied action keeps every next state of the model in the set).
    """

    def __init__(self, env: Any, checkpoint: str | Path | SafetyFilter | DiscreteSafetyFilter, state: str = "auto",
                 **filter_options: Any) -> None:
        super().__init__(env)
        check_action_space(env)
        if isinstance(checkpoint, (SafetyFilter, DiscreteSafetyFilter)):
            if filter_options:
                raise TypeError(f"filter options {sorted(filter_options)} apply only when the checkpoint is a path; "
                                "this SafetyFilter is already built")
            self.safety_filter = checkpoint
        else:
            if _filter_accepts("outside"):
                filter_options.setdefault("outside", "safe")
            self.safety_filter = load_filter(checkpoint, **filter_options)
        if filter_hold(self.safety_filter) is not None:  # envs without a dt still take continuous-time filters
            check_hold(self.safety_filter, env_dt(env), "this env")
        box = self.safety_filter.value_function.controls
        self._lo, self._hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
        if env.action_space.shape != self._lo.shape:
            raise ValueError(f"the env's action space {env.action_space} does not match the checkpoint's "
                             f"{self._lo.size} controls")
        self.state = EnvState(env, state, self.safety_filter.value_function.domain.dim)
        self._obs: Any = None
        self._safety: dict = {}

    def reset(self, **kwargs: Any):
        self._obs, info = self.env.reset(**kwargs)
        return self._obs, info

    def action(self, action: Any) -> np.ndarray:
        """The filtered action at the current state (records the decision for :meth:`step`'s info)."""
        nominal = np.asarray(action, np.float64).reshape(self._lo.shape)
        nominal = np.where(np.isfinite(nominal), np.clip(nominal, self._lo, self._hi), nominal)
        d = self.safety_filter.decide(self.state.read(self._obs), nominal)
        self._safety = {"value": float(d.value), "intervened": bool(d.intervened),
                        "outside": bool(getattr(d, "outside", False))}
        if hasattr(d, "certified"):  # a sample-and-hold filter: every next state of the model stays in the set
            self._safety["certified"] = bool(d.certified)
        return np.asarray(d.control, dtype=self.env.action_space.dtype)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        info = dict(info)
        info["safety"] = dict(self._safety)
        return obs, reward, terminated, truncated, info


__all__ = ["SafetyFilterWrapper"]
