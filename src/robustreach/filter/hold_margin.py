"""How far one held control can lower a value: the margin a continuous-time filter needs under sample and hold.

A least-restrictive filter that passes the nominal control while ``V(x) > level + margin`` keeps the state
in ``{V > level}`` for one hold if ``margin`` is at least the largest drop of ``V`` over one hold of
``dt``, for every control and every uncertainty inside the model's bounds. :func:`one_hold_drop`
estimates that drop empirically (RK4 sub-steps, the worst-case sign rule at ``grad V``, every candidate
control) on sample states; it is a measured figure, not a proof, and it is reported as such.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..integrators import rk4_step
from ..uncertainty.model import UncertainModel
from ..value import ValueFunction


@torch.no_grad()
def one_hold_drop(value: ValueFunction, model: UncertainModel, dt: float, states: Tensor, controls: Tensor,
                  substeps: int = 4) -> Tensor:
    """``V(x) - V(x after one hold)`` for every state ``(B, n)`` and candidate control ``(C, m)``: ``(B, C)``.

    The disturbance is the one that lowers ``V`` fastest, ``d1 = -D1 sign(p)``, ``d2 = -D2 sign(p u)``
    with ``p = grad V`` re-evaluated at every RK4 stage; non-periodic coordinates are clamped to the
    solved box (the value is unknown beyond it).
    """
    if not (dt > 0 and substeps >= 1):
        raise ValueError(f"need dt > 0 and substeps >= 1, got {dt}, {substeps}")
    lo, hi = (torch.as_tensor(b, dtype=torch.float32) for b in value.solved_box())
    bounded = ~torch.tensor(value.domain.periodic)
    x0 = torch.as_tensor(states, dtype=torch.float32)
    B, C = x0.shape[0], controls.shape[0]
    x = x0.repeat_interleave(C, 0)
    u = torch.as_tensor(controls, dtype=torch.float32).repeat(B, 1)

    def clamp(z: Tensor) -> Tensor:
        return torch.where(bounded, torch.minimum(torch.maximum(z, lo), hi), z)

    def rate(z: Tensor) -> Tensor:
        z = clamp(z)
        p, f = value.gradient(z), model.fields(z)
        d1 = -f.D1 * torch.sign(p)
        d2 = -f.D2 * torch.sign(p[:, :, None] * u[:, None, :])
        return f.f1 + d1 + torch.einsum("bnm,bm->bn", f.f2 + d2, u)

    h = dt / substeps
    for _ in range(substeps):
        x = value.domain.wrap(rk4_step(rate, x, h))
    before = value.value(x0).repeat_interleave(C, 0)
    return (before - value.value(clamp(x))).reshape(B, C)


def hold_margin(value: ValueFunction, model: UncertainModel, dt: float, states: Tensor, controls: Tensor,
                substeps: int = 4, safety_factor: float = 1.25) -> float:
    """``safety_factor`` times the largest measured one-hold drop (at least 0): the filter's threshold."""
    drop = one_hold_drop(value, model, dt, states, controls, substeps)
    return float(safety_factor * max(0.0, float(drop.max()))) if drop.numel() else 0.0


__all__ = ["one_hold_drop", "hold_margin"]
