"""The one robust Hamiltonian shared by the grid solver, the neural solver, the controller and the filter.

The game: control ``u`` in a box maximises, model uncertainty ``d1`` (box of half-widths ``D1``) and
``d2`` (box of half-widths ``D2``) minimises ``<p, f1 + d1 + (f2 + d2) u>``. For a fixed ``u`` the
minimising uncertainty is ``d1 = -D1 sign(p)``, ``d2_ij = -D2_ij sign(p_i u_j)``, which leaves, per
control component ``j``, the concave piecewise-linear function ``u_j a_j - |u_j| s_j`` with
``a_j = p . f2[:, j]`` and ``s_j = sum_i |p_i| D2_ij``. Its maximum over ``[lo_j, hi_j]`` (which holds 0)
lies at ``lo_j``, ``0`` or ``hi_j``. Baselines are the same function with other bounds: mean dynamics
(``D1 = D2 = 0``), conformal (constant bounds) and the partial game (``D2`` folded into ``D1``).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from .arrays import namespace

if TYPE_CHECKING:
    from torch import Tensor


def _xp(a: Any):
    """The array namespace of ``a``: the same formulas serve torch (solvers) and numpy (the filter's
    single-state fast path, where torch's per-op overhead would dominate). numpy unless ``a`` is a
    tensor, decided without importing torch (the grid filter's start-up never loads it)."""
    return np if type(a) is np.ndarray else namespace(a)


class GameSolution(NamedTuple):
    """Value of the Hamiltonian and the saddle strategies that attain it."""

    H: Tensor   # (B,)
    u: Tensor   # (B, m)
    d1: Tensor  # (B, n)
    d2: Tensor  # (B, n, m)


def control_gains(p: Tensor, f2: Tensor, D2: Tensor) -> tuple[Tensor, Tensor]:
    """``a_j = p . f2_j`` (the nominal gain of control ``j``) and ``s_j = sum_i |p_i| D2_ij``, each ``(B, m)``."""
    xp = _xp(p)
    a = (p[..., :, None] * f2).sum(-2)
    s = (xp.abs(p)[..., :, None] * D2).sum(-2)
    return a, s


def drift_term(p: Tensor, f1: Tensor, D1: Tensor) -> Tensor:
    """``p . f1 - sum_i |p_i| D1_i``: the control-free part of the worst-case rate ``min_d <p, f>``, ``(B,)``."""
    return (p * f1).sum(-1) - (_xp(p).abs(p) * D1).sum(-1)


def control_terms(u: Tensor, a: Tensor, s: Tensor) -> Tensor:
    """``g_j(u_j) = u_j a_j - |u_j| s_j``: control ``j``'s worst-case contribution to ``<p, f>``, ``(B, m)``.

    Concave and piecewise linear in ``u_j`` (the minimising ``d2`` picks the sign of ``|u_j|``); the
    Hamiltonian is ``drift_term + max_u sum_j g_j(u_j)``. Broadcasts over leading axes.
    """
    return u * a - _xp(u).abs(u) * s


def optimal_control(a: Tensor, s: Tensor, u_lo: Tensor, u_hi: Tensor) -> Tensor:
    """The maximising control from the gains: ``u_hi`` if ``a - s > 0``, ``u_lo`` if ``a + s < 0``, else 0."""
    xp = _xp(a)
    # ``where`` broadcasts the (m,) bounds itself; explicit broadcast_to costs the filter's hot path.
    return xp.where(a - s > 0, u_hi, xp.where(a + s < 0, u_lo, xp.zeros_like(a)))


def robust_hamiltonian(p: Tensor, f1: Tensor, f2: Tensor, D1: Tensor, D2: Tensor,
                       u_lo: Tensor, u_hi: Tensor) -> GameSolution:
    """Closed-form ``max_u min_{d1, d2} <p, f1 + d1 + (f2 + d2) u>`` and its saddle strategies.

    Shapes: ``p, f1, D1: (..., n)``; ``f2, D2: (..., n, m)``; ``u_lo, u_hi: (m,)`` or broadcastable to
    ``(..., m)``. Half-widths must be non-negative. Torch tensors on any device and dtype (differentiable
    in ``p``), or numpy arrays (same formulas).
    """
    xp = _xp(p)
    a, s = control_gains(p, f2, D2)
    u = optimal_control(a, s, u_lo, u_hi)
    H = drift_term(p, f1, D1) + control_terms(u, a, s).sum(-1)
    d1 = -D1 * xp.sign(p)
    d2 = -D2 * xp.sign(p[..., :, None] * u[..., None, :])
    return GameSolution(H, u, d1, d2)


def hamiltonian_value(p: Tensor, f1: Tensor, f2: Tensor, D1: Tensor, D2: Tensor,
                      u_lo: Tensor, u_hi: Tensor) -> Tensor:
    """Only ``H`` (no strategies): the lean path for solver inner loops."""
    xp = _xp(p)
    a, s = control_gains(p, f2, D2)
    # Best of the three candidate controls, per component; avoids building u, d1, d2.
    best = xp.maximum(xp.maximum(u_hi * (a - s), u_lo * (a + s)), xp.zeros_like(a))
    return drift_term(p, f1, D1) + best.sum(-1)


def dynamics_magnitude(f1: Tensor, f2: Tensor, D1: Tensor, D2: Tensor, u_lo: Tensor, u_hi: Tensor) -> Tensor:
    """``max |f_i|`` over the control box and both uncertainty boxes, per state component ``(..., n)``.

    This is the exact maximum (the Lax-Friedrichs dissipation coefficient): for each sign ``s`` of the
    component, ``s f1_i + D1_i + sum_j max over u_j in {lo_j, hi_j} of (s f2_ij u_j + D2_ij |u_j|)``.
    """
    xp = _xp(f1)

    def one_sign(sign: float) -> Tensor:
        g = sign * f2
        per_control = xp.maximum(g * u_hi[..., None, :] + D2 * xp.abs(u_hi)[..., None, :],
                                 g * u_lo[..., None, :] + D2 * xp.abs(u_lo)[..., None, :])
        return sign * f1 + D1 + per_control.sum(-1)

    return xp.maximum(one_sign(1.0), one_sign(-1.0))
