"""Whether a sample-and-hold set is invariant under its filter, measured on the filter's own model.

A :class:`~robustreach.filter.discrete.DiscreteSafetyFilter` certifies a held step when some candidate keeps every
(or, on a neural value, the estimated worst) next state above its level. A finite-horizon value's set need not let it
do so everywhere; where it cannot, a chain of certified steps can break, and a filter deployed for longer than the
value's horizon keeps its promise only on an invariant set. Measured on the cart-pole (README, session 30): the 31^4
grid over 75 holds 0.85% of its set, over 150 holds none of 2,000 states; the held neural fits 7-10%.
"""
from __future__ import annotations

import numpy as np
from torch import Tensor

from .discrete import DiscreteSafetyFilter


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


__all__ = ["one_step_violations"]
