"""Closed-loop episodes of the gymnasium study, many at once: one env per episode, the filter asked once per
step for all running episodes (a batch), so its cost is shared.

Each episode is exactly what :func:`robustreach.evaluate.closed_loop.run_episode` runs: reset (seeded),
set to its start through MuJoCo's state, then up to ``steps`` env steps, each action held for one step;
it fails when the env terminates or the failure function is negative at a visited state. The ``random``
policy draws from the episode's own generator once per step, so unfiltered and filtered episodes with
the same index see the same draws; ``push`` is the largest action toward the nearest end of the slider
(state 0; the cart-pole's force pushes the cart toward +x), the issue's adversarial nominal policy;
``push_value`` is :func:`~robustreach.evaluate.closed_loop.make_policy`'s ``push`` (bang-bang against the
value: ``argmin_u <grad V, f2 u>``), for the whole batch in one query. Stress policies, for checking a filter
against nominal controllers it was not tuned on (``scripts/stress_gym_filters.py``): ``upper`` and ``lower`` hold
every control at its bound, and ``square`` switches between them every :data:`SQUARE_STEPS` steps (a 0.8 s
period at the cart-pole's 0.04 s), each episode at its own phase.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..errors import ConfigError
from ..evaluate.closed_loop import Episode
from ..grid.discrete_boxes import hold_boxes
from ..gym import GymPlant
from ..gym.env import EnvState, make_env


POLICIES = ("random", "push", "push_value", "zero", "upper", "lower", "square")
SQUARE_STEPS = 10  # half a period of the ``square`` policy, in env steps


class BatchPolicy:
    """One of :data:`POLICIES` for a batch of episodes: ``__call__(rows, x) -> u`` for the running ``rows`` (one call
    per env step; ``seeds``: one generator seed per episode)."""

    def __init__(self, spec: str, value: Any, seeds: Sequence[Sequence[int]]) -> None:
        if spec not in POLICIES:
            raise ConfigError(f"the gym study's policies are {', '.join(POLICIES)}, got {spec!r}")
        self.spec, self.value = spec, value
        self.lo = np.asarray(value.controls.lo, np.float64)
        self.hi = np.asarray(value.controls.hi, np.float64)
        self.rngs = [np.random.default_rng(list(s)) for s in seeds]
        dom = value.domain
        self.dlo, self.dhi = np.asarray(dom.lo, np.float64), np.asarray(dom.hi, np.float64)
        self.periodic = np.asarray(dom.periodic, bool)
        self.calls = np.zeros(len(self.rngs), np.int64)  # steps each episode has taken (``square``'s clock)

    def __call__(self, rows: np.ndarray, x: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows)
        step, self.calls[rows] = self.calls[rows], self.calls[rows] + 1
        if self.spec == "random":
            return np.stack([self.rngs[i].uniform(self.lo, self.hi) for i in rows])
        if self.spec == "zero":
            return np.zeros((len(rows), self.lo.size))
        if self.spec in ("upper", "lower"):
            return np.tile(self.hi if self.spec == "upper" else self.lo, (len(rows), 1))
        if self.spec == "square":
            high = (step + rows) // SQUARE_STEPS % 2 == 0
            return np.where(high[:, None], self.hi, self.lo)
        if self.spec == "push":
            return np.where(x[:, :1] >= 0, self.hi, self.lo)
        q = self.value.query_np(np.where(self.periodic, x, np.clip(x, self.dlo, self.dhi)))  # the model ends there
        a = np.einsum("bn,bnm->bm", q.gradient, q.f2)
        return np.where(a > 0, self.lo, self.hi)


def run_episodes(env_id: str, env_kwargs: dict, state_dim: int, policy: BatchPolicy,
                 failure: Callable[[np.ndarray], np.ndarray], steps: int, starts: np.ndarray,
                 resets: Sequence[int], safety_filter: Any = None, batch: int = 256,
                 checks: dict | None = None) -> list[Episode]:
    """One :class:`Episode` per start, ``batch`` envs at a time; ``resets``: each episode's reset seed.

    checks: with a sample-and-hold filter (one with a ``step``, :class:`~robustreach.filter.discrete.
    DiscreteSafetyFilter`), filled with what separates model error from the filter's own limits:
    ``steps`` (filtered steps), ``uncertified`` (steps where no candidate kept the model's worst-case next
    box inside the set: the guarantee had run out), ``reserve`` (of those, steps certified on a shorter
    horizon's snapshot, the filter's reserves) and ``outside_box`` (steps where the env's next state
    left the model's box for the applied control: the plant outside the learned bounds).
    """
    if checks is not None:
        checks.update(steps=0, uncertified=0, reserve=0, outside_box=0, boxed=0)
    episodes: list[Episode] = []
    envs: list[GymPlant] = []
    for a in range(0, len(starts), batch):
        rows = np.arange(a, min(len(starts), a + batch))
        while len(envs) < len(rows):
            env = make_env(env_id, env_kwargs)
            envs.append(GymPlant(env, EnvState(env, "auto", state_dim)))
        episodes.extend(_run_block(envs[:len(rows)], rows, policy, failure, steps, starts, resets, safety_filter,
                                   checks))
    for plant in envs:
        plant.env.close()
    return episodes


def _run_block(plants: list[GymPlant], rows: np.ndarray, policy: BatchPolicy, failure: Callable, steps: int,
               starts: np.ndarray, resets: Sequence[int], safety_filter: Any, checks: dict | None) -> list[Episode]:
    B = len(rows)
    x = np.stack([p.reset(starts[i], seed=int(resets[i])) for p, i in zip(plants, rows)])
    record = [x[j].tolist() for j in range(B)]
    alive = np.ones(B, bool)
    done_at = np.full(B, steps)
    failed = np.zeros(B, bool)
    interventions = np.zeros(B, int)
    outside = np.zeros(B, int)
    values: list[list[float]] = [[] for _ in range(B)]
    for k in range(steps):
        idx = np.flatnonzero(alive)
        if not idx.size:
            break
        u = policy(rows[idx], x[idx])
        if safety_filter is not None:
            d = safety_filter.decide(x[idx], u)
            u = np.asarray(d.control, np.float64).reshape(len(idx), -1)
            interventions[idx] += np.asarray(d.intervened, bool)
            outside[idx] += np.asarray(d.outside, bool)
            for j, v in zip(idx, np.atleast_1d(np.asarray(d.value, np.float64))):
                values[j].append(float(v))
        held = checks is not None and safety_filter is not None and hasattr(d, "certified")
        box = _boxes(safety_filter, x[idx], u) if held else None
        if held:
            checks["steps"] += len(idx)
            uncertified = ~np.asarray(d.certified, bool)
            checks["uncertified"] += int(uncertified.sum())
            checks["reserve"] += int((uncertified & (np.asarray(d.horizon, np.float64) > 0)).sum())
            checks["boxed"] += len(idx) if box is not None else 0
        for j, uj in zip(idx, u):
            xn, terminated, truncated = plants[j].step(uj)
            x[j] = xn
            if terminated or float(failure(xn[None])[0]) < 0:
                alive[j], failed[j], done_at[j] = False, True, k + 1
            elif truncated:
                alive[j], done_at[j] = False, k + 1
        if box is not None:
            nxt = x[idx]
            checks["outside_box"] += int(((nxt < box[0]) | (nxt > box[1])).any(1).sum())
    dt = plants[0].dt
    return [Episode(record[j], int(done_at[j]), bool(failed[j]), float(done_at[j] * dt) if failed[j] else None,
                    int(interventions[j]), int(outside[j]), values[j]) for j in range(B)]


def _boxes(safety_filter: Any, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The model's box of next states for ``u`` held from ``x`` (a sample-and-hold filter's own), or None."""
    step = getattr(safety_filter, "step", None)
    if step is None or not hasattr(step, "table"):
        return None
    box = hold_boxes(step.table, torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u, dtype=torch.float64),
                     step.dt, step.substeps, local=step.local)
    enclosed = np.ones(len(x), bool) if box.enclosed is None else box.enclosed.numpy()
    # An unenclosed hold has no box (it counts as failure): it cannot be missed.
    return np.where(enclosed[:, None], box.lo.numpy(), -np.inf), np.where(enclosed[:, None], box.hi.numpy(), np.inf)


__all__ = ["POLICIES", "SQUARE_STEPS", "BatchPolicy", "run_episodes"]
