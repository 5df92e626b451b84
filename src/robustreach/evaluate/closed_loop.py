"""Closed-loop episodes of a plant under a policy, with and without the safety filter.

A plant is anything with ``dt``, ``can_set_state``, ``reset(x0 | None, seed) -> x`` and
``step(u) -> (x, terminated, truncated)``: :class:`SystemPlant` steps a built-in system with its own
dynamics; :class:`robustreach.gym.GymPlant` steps a gymnasium env. The policy sees the state and
returns an action; each action is held for one plant step (sample and hold), and the filter decides
once a step. An episode fails when the failure function is negative at a visited state or the plant
terminates (MuJoCo's control tasks terminate exactly when they fail).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence

import numpy as np
import torch

from ..errors import ConfigError
from ..filter.discrete import DiscreteSafetyFilter
from ..import_path import resolve
from ..systems.base import ControlAffineSystem

Policy = Callable[[np.ndarray], np.ndarray]
POLICIES = ("random", "zero", "push")


class Plant(Protocol):
    dt: float
    can_set_state: bool

    def reset(self, x0: np.ndarray | None = None, seed: int | None = None) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]: ...


class SystemPlant:
    """A system with known dynamics as a plant sampled every ``dt``: each control held for ``dt``
    (:meth:`~robustreach.systems.ControlAffineSystem.hold`: RK4 sub-steps of at most 0.01 s, or the system's
    own simulator sub-stepped).

    ``reset(None, seed)`` draws a uniform random state of the domain (seeded: the same start each time).
    """

    can_set_state = True

    def __init__(self, system: ControlAffineSystem, dt: float) -> None:
        if not system.known_dynamics:
            raise ConfigError(f"system {system.name!r} is declared (its dynamics are unknown): evaluate it on its "
                              "real plant, e.g. --gym.env=<gymnasium id>")
        if not dt > 0:
            raise ConfigError(f"the plant's step dt must be positive, got {dt}")
        self.system, self.dt = system, float(dt)
        self._gen = torch.Generator().manual_seed(0)
        self._x: torch.Tensor | None = None

    def reset(self, x0: np.ndarray | None = None, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._gen.manual_seed(seed)  # also seeds the plant's own noise (e.g. the TurtleBot's)
        x = self.system.domain.sample(1, self._gen).double() if x0 is None else torch.as_tensor(x0, dtype=torch.float64)[None]
        self._x = x
        return x[0].numpy().copy()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        u_t = torch.as_tensor(np.asarray(u, np.float64))[None]
        self._x = self.system.hold(self._x, u_t, self.dt, self._gen)  # zero-order hold, sub-stepped
        return self._x[0].numpy().copy(), False, False


def make_policy(spec: str, safety_filter: Any, rng: np.random.Generator) -> Policy:
    """``random`` (uniform in the control box, fresh each step), ``zero``, ``push`` (bang-bang against the
    value: ``argmin_u <grad V, f2bar u>`` on the filter's model, driving toward failure) or
    ``package.module:callable`` (called as ``callable(x) -> u``)."""
    vf = safety_filter.value_function
    lo, hi = np.asarray(vf.controls.lo, np.float64), np.asarray(vf.controls.hi, np.float64)
    if spec == "random":
        return lambda x: rng.uniform(lo, hi)
    if spec == "zero":
        return lambda x: np.zeros_like(lo)
    if spec == "push":
        dlo, dhi = np.asarray(vf.domain.lo, np.float64), np.asarray(vf.domain.hi, np.float64)
        periodic = np.asarray(vf.domain.periodic, bool)

        def push(x: np.ndarray) -> np.ndarray:
            q = vf.query_np(np.where(periodic, x, np.clip(x, dlo, dhi))[None])  # the model ends at the domain
            a = np.einsum("n,nm->m", q.gradient[0], q.f2[0])
            return np.where(a > 0, lo, hi)
        return push
    if ":" in spec:
        obj = resolve(spec, "policy", ConfigError)
        if not callable(obj):
            raise ConfigError(f"policy {spec!r} is {type(obj).__name__}, not a callable x -> u")
        return lambda x: np.asarray(obj(x), np.float64).reshape(lo.shape)
    raise ConfigError(f"unknown policy {spec!r}; choose {', '.join(POLICIES)} or package.module:callable")


def inside_starts(safety_filter: Any, count: int, rng: np.random.Generator, tries: int = 200,
                  accept: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """``count`` uniform random states of the domain inside the filter's safe set ``{V > level}`` (and, with
    ``accept``, where it returns True for them: a further condition on states already inside).

    A sample-and-hold filter's set is the recursion evaluated at the state itself: ``V > level`` and some
    candidate held for ``dt`` keeps the model's worst-case next box above the level (the default ``accept``
    for it). Between the nodes the interpolated ``V`` alone can be positive where no held control is certified,
    and a start there may fail at once (measured on the cart-pole's push policy).
    """
    if accept is None and isinstance(safety_filter, DiscreteSafetyFilter):
        accept = lambda x: safety_filter.step.best(x)[1] > safety_filter.level  # noqa: E731
    dom = safety_filter.value_function.domain
    lo, hi = np.asarray(dom.lo), np.asarray(dom.hi)
    found: list[np.ndarray] = []
    for _ in range(tries):
        x = rng.uniform(lo, hi, size=(max(64, 4 * count), dom.dim))
        x = x[np.asarray(safety_filter.value(x)) > safety_filter.level]
        found.extend(x[accept(x)] if accept is not None and len(x) else x)
        if len(found) >= count:
            return np.array(found[:count])
    raise ConfigError(f"found only {len(found)} of {count} start states inside the safe set; it is (nearly) empty")


@dataclass
class Episode:
    """One episode: whether and when it failed, and what the filter did."""

    start: list[float]
    steps: int
    failed: bool
    time_to_failure: float | None
    interventions: int
    outside: int
    values: list[float] = field(default_factory=list)


def run_episode(plant: Plant, policy: Policy, failure: Callable[[np.ndarray], np.ndarray], steps: int,
                x0: np.ndarray | None, safety_filter: Any = None, seed: int | None = None) -> Episode:
    """Up to ``steps`` plant steps from ``x0`` (``None``: the plant's own reset, seeded by ``seed``)."""
    x = plant.reset(x0, seed)
    start = x.tolist()
    interventions = outside = 0
    values: list[float] = []
    for k in range(steps):
        u = policy(x)
        if safety_filter is not None:
            d = safety_filter.decide(x, u)
            u = np.asarray(d.control, np.float64)
            interventions += bool(d.intervened)
            outside += bool(getattr(d, "outside", False))
            values.append(float(d.value))
        x, terminated, truncated = plant.step(u)
        if terminated or float(failure(x[None])[0]) < 0:
            return Episode(start, k + 1, True, (k + 1) * plant.dt, interventions, outside, values)
        if truncated:
            return Episode(start, k + 1, False, None, interventions, outside, values)
    return Episode(start, steps, False, None, interventions, outside, values)


def summarise(episodes: Sequence[Episode], dt: float) -> dict:
    """Failure rate, intervention rate (share of filtered steps), time to failure (over failed episodes)."""
    failed = [e for e in episodes if e.failed]
    steps = sum(e.steps for e in episodes)
    ttf = [e.time_to_failure for e in failed]
    return {"episodes": len(episodes), "failures": len(failed), "failure_rate": len(failed) / max(1, len(episodes)),
            "steps": steps, "intervention_rate": sum(e.interventions for e in episodes) / max(1, steps),
            "outside_rate": sum(e.outside for e in episodes) / max(1, steps),
            "mean_time_to_failure": float(np.mean(ttf)) if ttf else None,
            "median_time_to_failure": float(np.median(ttf)) if ttf else None,
            "times_to_failure": ttf, "starts": [e.start for e in episodes], "dt": dt}


def compare_filtered(plant: Plant, safety_filter: Any, failure: Callable[[np.ndarray], np.ndarray], policy: str,
                     episodes: int, steps: int, start: str = "inside", seed: int = 0) -> dict:
    """The same starts and the same policy randomness with and without the filter; metrics of both."""
    if episodes < 1 or steps < 1:
        raise ConfigError(f"episodes and steps must be positive, got {episodes} and {steps}")
    if start not in ("inside", "env"):
        raise ConfigError(f"start must be 'inside' or 'env', got {start!r}")
    if start == "inside" and not plant.can_set_state:
        raise ConfigError("start=inside needs a plant whose state can be set (MuJoCo's set_state); use start=env")
    rng = np.random.default_rng(seed)
    starts: list[np.ndarray | None] = (list(inside_starts(safety_filter, episodes, rng)) if start == "inside"
                                       else [None] * episodes)
    out = {}
    for mode in ("unfiltered", "filtered"):
        runs = []
        for i, x0 in enumerate(starts):
            policy_fn = make_policy(policy, safety_filter, np.random.default_rng([seed, i]))
            runs.append(run_episode(plant, policy_fn, failure, steps, x0, safety_filter if mode == "filtered" else None,
                                    seed=seed * 100_003 + i))
        out[mode] = summarise(runs, plant.dt)
    horizon = getattr(safety_filter.value_function, "horizon", None)  # the guarantee's length (None: converged)
    out["settings"] = {"policy": policy, "episodes": episodes, "steps": steps, "start": start, "seed": seed,
                       "dt": plant.dt, "value_horizon": None if horizon is None else float(horizon)}
    return out


def plot_closed_loop(metrics: dict, path: Any, title: str = "") -> Any:
    """Failure rates and survival curves (share of episodes not yet failed over time), filtered vs not."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..files import save_figure

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(9, 3.5))
    modes = ("unfiltered", "filtered")
    ax0.bar(modes, [metrics[m]["failure_rate"] for m in modes], color=["tab:red", "tab:green"])
    ax0.set_ylim(0, 1)
    ax0.set_ylabel("failure rate")
    horizon = metrics["settings"]["steps"] * metrics["settings"]["dt"]
    for m, color in zip(modes, ("tab:red", "tab:green")):
        n, ttf = metrics[m]["episodes"], sorted(metrics[m]["times_to_failure"])
        t = np.concatenate([[0.0], ttf, [horizon]])
        alive = 1.0 - np.concatenate([[0], np.arange(1, len(ttf) + 1), [len(ttf)]]) / n
        ax1.step(t, alive, where="post", color=color, label=m)
    if metrics["settings"].get("value_horizon"):
        ax1.axvline(metrics["settings"]["value_horizon"], color="grey", ls="--", lw=1, label="value horizon")
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("episodes not failed")
    ax1.set_ylim(-0.02, 1.02)
    ax1.legend()
    fig.suptitle(title or f"policy {metrics['settings']['policy']}, {metrics['settings']['episodes']} episodes")
    fig.tight_layout()
    saved = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return saved


__all__ = ["Plant", "SystemPlant", "Episode", "POLICIES", "make_policy", "inside_starts", "run_episode", "summarise",
           "compare_filtered", "plot_closed_loop"]
