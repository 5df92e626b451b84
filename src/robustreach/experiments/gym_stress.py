"""Stress a gym study's filters with nominal policies they were not tuned on.

The study counts failing episodes under two nominal policies (``random``, ``push``). A filter's promise does not
depend on the nominal controller, so any of :data:`~robustreach.experiments.gym_episodes.POLICIES` should leave the
failure count of a certified filter where it is. :func:`stress_filters` runs each filter under each policy from
starts inside its own set, and the same starts unfiltered, in the unmodified env. ``scripts/stress_gym_filters.py``
is its command line.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from ..evaluate.closed_loop import inside_starts, summarise
from ..filter.loading import filter_hold
from .gym_episodes import BatchPolicy, run_episodes


def stress_filters(env: str, env_kwargs: dict, state_dim: int, filters: dict[str, Any],
                   failure: Callable[[np.ndarray], np.ndarray], policies: Sequence[str], episodes: int, steps: int,
                   seed: int = 0, progress: Callable[[str], None] | None = None) -> dict:
    """``{filter: {"starts": n, policy: {filtered, unfiltered, intervention_rate, uncertified_rate,
    outside_box_rate, mean_time_to_failure}}}``: failing episodes of ``episodes`` starts uniform in each filter's set
    (seeded by ``seed``), filtered and unfiltered from the same starts and env resets, ``steps`` env steps each.

    ``uncertified_rate``: filtered steps where no candidate kept the model's worst next value in the set;
    ``outside_box_rate``: steps where the env's next state left the model's box (a grid filter's; None otherwise).
    A filter whose set holds no start gets ``starts`` 0 and no rows.
    """
    if episodes < 1 or steps < 1:
        raise ValueError(f"episodes and steps must be positive, got {episodes} and {steps}")
    out: dict = {}
    for name, filt in filters.items():
        xs = inside_starts(filt, episodes, np.random.default_rng([seed, 7]), tries=2000)
        out[name] = {"starts": int(len(xs))}
        resets = [seed * 100_003 + i for i in range(len(xs))]
        for policy in policies if len(xs) else ():
            row: dict = {}
            for mode in ("unfiltered", "filtered"):
                pol = BatchPolicy(policy, filt.value_function, [[seed, i] for i in range(len(xs))])
                checks: dict = {}
                eps = run_episodes(env, env_kwargs, state_dim, pol, failure, steps, xs, resets,
                                   filt if mode == "filtered" else None, checks=checks)
                s = summarise(eps, filter_hold(filt) or float("nan"))  # nan: a continuous-time filter
                row[mode] = s["failures"]
                if mode == "filtered":
                    row["intervention_rate"] = s["intervention_rate"]
                    row["mean_time_to_failure"] = s["mean_time_to_failure"]
                    for key, per in (("uncertified", "steps"), ("outside_box", "boxed")):
                        row[f"{key}_rate"] = checks[key] / checks[per] if checks.get(per) else None
            out[name][policy] = row
            if progress is not None:
                progress(f"{name} {policy}: {row['filtered']} of {len(xs)} filtered episodes fail, "
                         f"{row['unfiltered']} unfiltered")
    return out


__all__ = ["stress_filters"]
