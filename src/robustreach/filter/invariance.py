"""Whether a sample-and-hold set is invariant under its filter, measured on the filter's own model.

A :class:`~robustreach.filter.discrete.DiscreteSafetyFilter` certifies a held step when some candidate keeps every
(or, on a neural value, the estimated worst) next state above its level. A finite-horizon value's set need not let it
do so everywhere; where it cannot, a chain of certified steps can break, and a filter deployed for longer than the
value's horizon keeps its promise only on an invariant set. Measured on the cart-pole (README, session 30): the 31^4
grid over 75 holds 0.85% of its set, over 150 holds none of 2,000 states; the held neural fits 7-10%. The states are
uniform in the set (:func:`starts_in_set`, which the neural hold certificate's starts also come from).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from .discrete import DiscreteSafetyFilter


def starts_in_set(value: Any, count: int, seed: int, batch: int = 100_000,
                  max_proposals: int = 20_000_000) -> tuple[Tensor, int]:
    """Up to ``count`` states uniform in ``{V > value.level}`` (uniform box proposals, kept where inside) and
    the number of proposals drawn.

    A set of 0.1-0.3% of the box (the double pendulum's) leaves 2-6 of 2,000 uniform box states inside,
    too few for the certificate to say anything; uniform states of the set itself are a uniform sample of
    what the level has to certify. Stops at ``max_proposals`` with what it found (possibly none).
    """
    gen = torch.Generator().manual_seed(seed + 29)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in value.solved_box())
    found, drawn, kept = [], 0, 0
    while kept < count and drawn < max_proposals:
        x = lo + (hi - lo) * torch.rand(batch, len(lo), generator=gen, dtype=torch.float64)
        inside = x[value.value(x.float()).double() > value.level]
        found.append(inside)
        drawn, kept = drawn + batch, kept + inside.shape[0]
    return torch.cat(found)[:count], drawn


def one_step_violations(filt: DiscreteSafetyFilter, states: Tensor, batch: int = 2000) -> float | None:
    """The share of ``states`` (``(N, n)``, in the filter's set) from which no candidate held control keeps the worst
    next value above the filter's level: where ``{V > level}`` is not invariant under the filter's one-hold
    look-ahead (0 for an invariant set; None for no states).

    The rollout certificate checks a finite number of holds from tested starts; a filter deployed for longer than
    that keeps its promise only where its set is invariant, which this measures on the learned model.
    """
    x = states.double().numpy()
    if not len(x):
        return None
    best = np.concatenate([filt.step.best(x[i:i + batch])[1] for i in range(0, len(x), batch)])
    return float(np.mean(~(best > filt.level)))



def set_invariance(filt: DiscreteSafetyFilter, count: int = 2000, seed: int = 0) -> tuple[float | None, int]:
    """``(share, states)``: :func:`one_step_violations` on up to ``count`` seeded states uniform in the filter's value's
    set (:func:`starts_in_set`), and how many were found (None and 0 for a set no proposal hit)."""
    states = starts_in_set(filt.value_function, count, seed)[0]
    return one_step_violations(filt, states), int(states.shape[0])


__all__ = ["one_step_violations", "set_invariance", "starts_in_set"]
