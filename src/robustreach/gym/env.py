"""A gymnasium environment seen as a plant: its state vector, its control box, its time step."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ..import_path import resolve
from .config import GymError


def _gymnasium():
    try:
        import gymnasium
    except ImportError as err:
        raise GymError("the gym parts need gymnasium: pip install 'robustreach[gym]'") from err
    return gymnasium


def make_env(env_id: str, kwargs: dict | None = None) -> Any:
    """``gymnasium.make(env_id, **kwargs)`` with a Box action space, or a one-line :class:`GymError`."""
    gym = _gymnasium()
    if not env_id:
        raise GymError("no gymnasium env given (set gym.env, e.g. --gym.env=InvertedPendulum-v5)")
    try:
        env = gym.make(env_id, **dict(kwargs or {}))
    except gym.error.Error as err:  # NameNotFound, VersionNotFound, DependencyNotInstalled, ...
        raise GymError(f"gymnasium env {env_id!r}: {' '.join(str(err).split())}") from err
    except TypeError as err:  # keyword arguments the env does not take
        raise GymError(f"gymnasium env {env_id!r} rejected kwargs {dict(kwargs or {})}: {err}") from err
    check_action_space(env, env_id)
    return env


def check_action_space(env: Any, env_id: str = "") -> None:
    """Refuse anything but a one-dimensional Box action space (robustreach controls are boxes)."""
    gym = _gymnasium()
    space = env.action_space
    name = env_id or getattr(getattr(env, "spec", None), "id", None) or type(env.unwrapped).__name__
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise GymError(f"env {name!r} has action space {space}; robustreach needs a one-dimensional Box "
                       "(continuous controls)")


def env_dt(env: Any) -> float:
    """The env's step in seconds (``env.unwrapped.dt``): the hold time of one action."""
    dt = getattr(env.unwrapped, "dt", None)
    if not isinstance(dt, (int, float)) or not dt > 0:
        raise GymError(f"env {type(env.unwrapped).__name__} has no positive dt attribute; finite-difference labels "
                       "and closed-loop times need the env's step length")
    return float(dt)


def _import_callable(path: str) -> Callable:
    obj = resolve(path, "state map", GymError)
    if not callable(obj):
        raise GymError(f"state map {path!r} is {type(obj).__name__}, not a callable (observation, env) -> state")
    return obj


def is_mujoco(env: Any) -> bool:
    u = env.unwrapped
    data = getattr(u, "data", None)
    return callable(getattr(u, "set_state", None)) and hasattr(data, "qpos") and hasattr(data, "qvel")


class EnvState:
    """Reads (and where possible writes) an env's full state as the system's state vector.

    mode: ``auto``, ``mujoco`` (``concatenate(qpos, qvel)`` of ``env.unwrapped.data``, MuJoCo's order;
    writable through ``set_state``), ``observation``, or ``package.module:function`` called as
    ``function(observation, env.unwrapped)``. dim: the system's state dimension; a state of another length
    raises :class:`GymError`.
    """

    def __init__(self, env: Any, mode: str = "auto", dim: int | None = None) -> None:
        self.env, self.unwrapped, self.dim = env, env.unwrapped, dim
        if mode == "auto":
            mode = "mujoco" if is_mujoco(env) else "observation"
        if mode == "mujoco" and not is_mujoco(env):
            raise GymError(f"env {type(self.unwrapped).__name__} is not a MuJoCo env (no data.qpos/qvel, set_state); "
                           "use gym.state=observation or a state map")
        self.mode = mode
        self.map = _import_callable(mode) if mode not in ("mujoco", "observation") else None
        if mode == "mujoco":
            self.nq, self.nv = int(self.unwrapped.model.nq), int(self.unwrapped.model.nv)
            self._check(self.nq + self.nv, f"its MuJoCo state concatenate(qpos, qvel) has {self.nq} + {self.nv}")
        elif mode == "observation":
            shape = getattr(env.observation_space, "shape", None)
            if shape is None or len(shape) != 1:
                raise GymError(f"env observation space {env.observation_space} is not a flat vector; give a state "
                               "map (gym.state=package.module:function)")
            self._check(int(shape[0]), "its observation has")

    def _check(self, length: int, what: str) -> None:
        if self.dim is not None and length != self.dim:
            raise GymError(f"the env's state does not fit the system: {what} = {length} entries, the system has "
                           f"{self.dim} states")

    @property
    def can_set(self) -> bool:
        """Whether :meth:`write` can put the simulator at any state (MuJoCo's ``set_state``)."""
        return self.mode == "mujoco"

    def read(self, observation: Any) -> np.ndarray:
        """The state vector ``(n,)`` (float64, a copy) after the env produced ``observation``."""
        if self.mode == "mujoco":
            d = self.unwrapped.data
            return np.concatenate([d.qpos, d.qvel]).astype(np.float64)
        x = np.asarray(observation if self.map is None else self.map(observation, self.unwrapped), np.float64)
        x = x.reshape(-1) if x.ndim > 1 and x.size == x.shape[-1] else x
        if x.ndim != 1:
            raise GymError(f"state map {self.mode!r} returned shape {x.shape}; expected a flat vector")
        self._check(x.size, f"state map {self.mode!r} returned" if self.map is not None else "the observation has")
        return x

    def write(self, x: np.ndarray) -> None:
        """Put the simulator at state ``x`` (MuJoCo only; see :attr:`can_set`)."""
        if not self.can_set:
            raise GymError("this env's state cannot be set (only MuJoCo envs have set_state); use the env's resets")
        x = np.asarray(x, np.float64)
        self.unwrapped.set_state(x[:self.nq], x[self.nq:self.nq + self.nv])


class GymPlant:
    """An env as a plant of :func:`robustreach.evaluate.closed_loop.run_episodes`: ``reset`` and ``step``.

    ``step`` returns ``(next state, terminated, truncated)``; the env's own termination counts as failure
    in the closed-loop metrics (MuJoCo's control tasks terminate exactly when they fail).
    """

    def __init__(self, env: Any, state: EnvState) -> None:
        self.env, self.state = env, state
        self.dt = env_dt(env)
        self.can_set_state = state.can_set
        self._dtype = env.action_space.dtype
        self._obs: Any = None

    def reset(self, x0: np.ndarray | None = None, seed: int | None = None) -> np.ndarray:
        """Reset the env (with ``seed``: the same reset state each time); then, if given, set it to ``x0``."""
        self._obs, _ = self.env.reset(seed=seed)
        if x0 is not None:
            self.state.write(x0)
        return self.state.read(self._obs)

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        self._obs, _, terminated, truncated, _ = self.env.step(np.asarray(u, dtype=self._dtype))
        return self.state.read(self._obs), bool(terminated), bool(truncated)


__all__ = ["make_env", "check_action_space", "env_dt", "EnvState", "GymPlant", "is_mujoco"]
