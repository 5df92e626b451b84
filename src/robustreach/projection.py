"""The smooth filter's projection: the control closest to a nominal one whose worst-case value rate meets
a bound. It lives beside the Hamiltonian because it solves the same separable game's constraint
``drift + sum_j g_j(u_j) >= -gamma`` with ``g_j`` = :func:`~robustreach.hamiltonian.control_terms`.
"""
from __future__ import annotations

import numpy as np

from .hamiltonian import control_terms, optimal_control


def _prox(v: np.ndarray, lam: np.ndarray, a: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``argmin_{u in [lo, hi]} (u - v)^2 / 2 - lam g(u)`` per component (exact: g is concave and 1-D)."""
    right = v + lam * (a - s)  # stationary point on the u > 0 piece
    left = v + lam * (a + s)   # ... on the u < 0 piece (right <= left since s >= 0)
    u = np.where(right > 0, right, np.where(left < 0, left, 0.0))
    return np.clip(u, lo, hi)


def closest_feasible_control(v: np.ndarray, a: np.ndarray, s: np.ndarray, c: np.ndarray,
                             lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``argmin ||u - v||^2`` over the box subject to ``sum_j g_j(u_j) >= c`` (batched).

    Shapes ``v, a, s: (B, m)``, ``c: (B,)``, ``lo, hi: (m,)``; ``s >= 0``. Returns ``(u, feasible)``; where
    infeasible, ``u`` is the maximiser of ``sum_j g_j`` (the robust ``u*``).

    The KKT solution is ``u(lam) = prox(v, lam)`` with the smallest multiplier ``lam >= 0`` for which
    ``G(lam) = sum_j g_j(u_j(lam)) >= c``. ``G`` is continuous, non-decreasing and linear between the
    multipliers where a component reaches 0 or a box bound on either linear piece, so evaluating ``G``
    at those breakpoints and interpolating linearly inside the crossing segment is exact.
    """
    u_star = optimal_control(a, s, lo, hi)
    best = control_terms(u_star, a, s).sum(-1)
    feasible = best >= c
    u = np.clip(v, lo, hi)
    need = feasible & (control_terms(u, a, s).sum(-1) < c)
    u = np.where(feasible[:, None], u, u_star)
    if not need.any():
        return u, feasible
    vv, aa, ss, cc = v[need], a[need], s[need], c[need]
    with np.errstate(divide="ignore", invalid="ignore"):
        slopes = np.stack([aa - ss, aa + ss], -1)[..., None]           # (b, m, 2, 1)
        targets = np.stack(np.broadcast_arrays(np.zeros_like(vv), lo + 0 * vv, hi + 0 * vv), -1)[..., None, :]
        lam = (targets - vv[..., None, None]) / slopes                 # (b, m, 2, 3)
    lam = np.where(np.isfinite(lam) & (lam > 0), lam, 0.0).reshape(len(vv), -1)
    lam = np.sort(np.concatenate([np.zeros((len(vv), 1)), lam], -1), -1)  # (b, K)
    U = _prox(vv[:, None, :], lam[..., None], aa[:, None, :], ss[:, None, :], lo, hi)
    G = control_terms(U, aa[:, None, :], ss[:, None, :]).sum(-1)     # (b, K), non-decreasing
    reached = G >= cc[:, None]
    k = np.maximum(np.argmax(reached, -1), 1)  # first breakpoint that satisfies the constraint (G(0) < c)
    rows = np.arange(len(vv))
    lam0, lam1, g0, g1 = lam[rows, k - 1], lam[rows, k], G[rows, k - 1], G[rows, k]
    frac = np.where(g1 > g0, (cc - g0) / np.where(g1 > g0, g1 - g0, 1.0), 1.0)
    lam_star = lam0 + np.clip(frac, 0.0, 1.0) * (lam1 - lam0)
    sol = _prox(vv, lam_star[:, None], aa, ss, lo, hi)
    # Interpolation is exact up to rounding (a miss of ~1e-16 is accepted); should it ever miss by more,
    # hand back the feasible breakpoint rather than a control that violates the constraint.
    short = control_terms(sol, aa, ss).sum(-1) < cc - 1e-9 * (1.0 + np.abs(cc))
    sol = np.where(short[:, None], U[rows, k], sol)
    # G(last breakpoint) = max G >= c in exact arithmetic; if rounding says otherwise, take u*.
    sol = np.where(reached.any(-1)[:, None], sol, u_star[need])
    u[need] = sol
    return u, feasible


__all__ = ["closest_feasible_control"]
