"""The fixed point of the held neural backup on a grid: the value a sample-and-hold neural fit aims at.

``ValueTrainingConfig.hold`` fits ``V(x, k dt)`` to the one-hold backup of
:func:`~robustreach.neural.held_residual.held_backup`. Iterating that same backup on a grid's nodes, with
multilinear look-ups of the previous iterate in place of the network, gives the value the fit converges
to if it fits perfectly, with the backup's own semantics (gradient-sign disturbance, failure checked at the
sample times). That works in the low dimensions where a grid fits, and scoring a held fit against it
separates the fit's error from the backup's.

The rigorous discrete-time grid solve (:mod:`robustreach.grid.discrete`) solves another problem, a box
enclosure of every disturbance signal. Measured (README, session 9): on the learned pendulum (201^2) its set
lies inside this one and approaches it as its box sub-steps grow (IoU 0.87 at 4 sub-steps, 0.98 at 32); on a
coarse 15^4 cart-pole grid this one was the smaller (why was not measured).
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from ..grid import Grid
from ..uncertainty.model import UncertainModel
from .held_residual import held_backup
from .networks import failure_with_gradient
from .table import StateTable


class _TableValue:
    """A grid iterate read the way :func:`held_backup` reads a network (``V`` does not depend on ``tau``)."""

    floor = None

    def __init__(self, table: StateTable) -> None:
        self.table = table

    def value(self, x: Tensor, tau: Tensor, l: Tensor, clamp: bool = True) -> Tensor:
        v = self.table(x)[:, 0]
        return torch.minimum(v, l) if clamp else v

    def value_and_derivatives(self, x: Tensor, tau: Tensor, l: Tensor, grad_l: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        v, p = failure_with_gradient(lambda z: self.table(z)[:, 0], x)
        return v, p, torch.zeros_like(v)


@torch.no_grad()
def held_fixed_point(model: UncertainModel, failure: Callable[[Tensor], Tensor], grid: Grid, dt: float,
                     holds: int, candidates: Tensor, substeps: int = 2, chunk: int = 20_000) -> Tensor:
    """``V_holds`` on the grid's nodes (shape ``grid.shape``) by ``V_0 = l``,
    ``V_{k+1} = min(V_k, held_backup(V_k))``, the backup reading ``V_k`` by multilinear interpolation
    (periodic axes wrap, others are clamped: states beyond an edge read the edge's value, so pass a
    ``failure`` that counts leaving the domain, as the neural solver's conservative edges do).

    ``candidates`` ``(C, m)``, ``substeps``: as the held fit's ``hold_controls`` and ``hold_substeps``.
    ``model`` is evaluated at every node and candidate each hold: give a tabulated one
    (:func:`~robustreach.neural.fields.tabulated_model`) for an ensemble.
    """
    if not (dt > 0 and holds >= 0 and substeps >= 1 and chunk >= 1):
        raise ValueError(f"need dt > 0, holds >= 0, substeps >= 1 and chunk >= 1; got {dt}, {holds}, {substeps}, "
                         f"{chunk}")
    x = grid.points(dtype=torch.float32)
    axes = [a.float() for a in grid.axes()]
    l = failure(x)
    tau = torch.full((x.shape[0],), float(dt))
    v = l.clone()
    cand = candidates.float()
    for _ in range(holds):
        read = _TableValue(StateTable(list(range(grid.ndim)), axes, list(grid.periodic), v.reshape(*grid.shape, 1)))
        backup = torch.cat([held_backup(read, model, failure, x[j:j + chunk], tau[j:j + chunk], l[j:j + chunk],
                                        float(dt), cand, substeps) for j in range(0, x.shape[0], chunk)])
        v = torch.minimum(v, backup)
    return v.reshape(grid.shape)


__all__ = ["held_fixed_point"]
