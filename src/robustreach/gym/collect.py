"""Transitions ``(x, u, xdot)`` from a gymnasium environment, for learning a control-affine model.

The control is the action, held for one env step; the label is the finite difference
``(x(t + dt) - x(t)) / dt`` over ``dt = env.unwrapped.dt`` (first order: off the derivative at ``x(t)``
by about ``dt / 2 * xddot``), or with ``labels="central"`` ``(x(t + dt) - x(t - dt)) / (2 dt)`` over two
steps of the same held action (second order). Exploration: uniform random actions in the system's control box, each
held for ``hold`` steps; runs of ``run_steps`` steps start from uniform random states of the system's
domain where the env can be set to a state (MuJoCo's ``set_state``), so that the data covers the
domain and not only the env's reset distribution.
"""
from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from ..data.dataset import TransitionDataset
from ..systems.base import ControlAffineSystem
from .config import GymCollectConfig, GymError
from .env import EnvState, env_dt, make_env


def check_controls(env: Any, system: ControlAffineSystem) -> None:
    """The system's control box must have the action space's shape and lie inside it."""
    space = env.action_space
    lo, hi = np.asarray(system.controls.lo), np.asarray(system.controls.hi)
    if space.shape != lo.shape:
        raise GymError(f"the env's action space {space} has {space.shape[0]} controls, system {system.name!r} has "
                       f"{lo.size}")
    if (lo < space.low - 1e-6 * (1 + np.abs(space.low))).any() or (hi > space.high + 1e-6 * (1 + np.abs(space.high))).any():
        raise GymError(f"system {system.name!r}'s control box [{lo.tolist()}, {hi.tolist()}] exceeds the env's action "
                       f"space [{space.low.tolist()}, {space.high.tolist()}]")


def _delta(x1: np.ndarray, x0: np.ndarray, system: ControlAffineSystem) -> np.ndarray:
    """``x1 - x0``, periodic coordinates taken the short way round."""
    d = x1 - x0
    dom = system.domain
    for i, periodic in enumerate(dom.periodic):
        if periodic:
            w = dom.hi[i] - dom.lo[i]
            d[i] = (d[i] + w / 2) % w - w / 2
    return d


def _inside(x: np.ndarray, system: ControlAffineSystem) -> bool:
    dom = system.domain
    return all(p or lo <= v <= hi for v, lo, hi, p in zip(x.tolist(), dom.lo, dom.hi, dom.periodic))


def collect_transitions(system: ControlAffineSystem, config: GymCollectConfig, env: Any = None) -> TransitionDataset:
    """``config.samples`` transitions of ``config.env`` (or the given ``env``), states in the system's order.

    Every transition starts inside the system's domain (a run ends when the state leaves it, the env
    terminates or ``run_steps`` steps have passed).
    """
    if config.samples < 1 or config.hold < 1 or config.run_steps < 1:
        raise GymError(f"gym collection needs positive samples, hold and run_steps, got {config.samples}, "
                       f"{config.hold}, {config.run_steps}")
    env = make_env(config.env, config.kwargs) if env is None else env
    state = EnvState(env, config.state, system.state_dim)
    check_controls(env, system)
    dt = env_dt(env)
    reset = config.reset if config.reset != "auto" else ("domain" if state.can_set else "env")
    central = config.labels == "central"
    if central and config.hold < 2:
        raise GymError("gym.labels=central needs gym.hold >= 2 (both steps of a label hold the same action)")
    if reset == "domain" and not state.can_set:
        raise GymError("gym.reset=domain needs an env whose state can be set (MuJoCo's set_state); use reset=env")
    rng = np.random.default_rng(config.seed)
    lo, hi = np.asarray(system.controls.lo), np.asarray(system.controls.hi)
    dlo, dhi = np.asarray(system.domain.lo), np.asarray(system.domain.hi)
    dtype = env.action_space.dtype
    xs, us, labels = [], [], []
    obs, _ = env.reset(seed=config.seed)
    runs = 0
    while len(xs) < config.samples:
        if runs:
            obs, _ = env.reset()
        runs += 1
        if reset == "domain":
            state.write(rng.uniform(dlo, dhi))
        x = state.read(obs)
        if not _inside(x, system):
            if reset == "env" and runs > 100 and not xs:
                raise GymError(f"the env's reset states lie outside system {system.name!r}'s domain; widen the domain "
                               "or use gym.reset=domain")
            continue
        before = None  # central: the state one step back under the same held action
        for k in range(config.run_steps):
            if k % config.hold == 0:
                u = rng.uniform(lo, hi).astype(dtype)  # what the env applies, recorded exactly
                before = None
            obs, _, terminated, truncated, _ = env.step(u)
            x_next = state.read(obs)
            if not central or (before is not None and _inside(x_next, system)):
                xs.append(system.domain.wrap_np(x))
                us.append(u.astype(np.float64))
                labels.append(_delta(x_next, before, system) / (2 * dt) if central else _delta(x_next, x, system) / dt)
            before, x = x, x_next
            if terminated or truncated or len(xs) >= config.samples or not _inside(x, system):
                break
    meta = {"system": system.describe(), "source": f"gym:{config.env or type(env.unwrapped).__name__}",
            "collection": {**asdict(config), "dt": dt, "runs": runs, "state_mode": state.mode,
                           "reset_used": reset,
                           "labels": "central difference over 2 dt" if central else "forward difference over dt"}}
    return TransitionDataset(np.array(xs), np.array(us), np.array(labels), meta)


__all__ = ["collect_transitions", "check_controls"]
