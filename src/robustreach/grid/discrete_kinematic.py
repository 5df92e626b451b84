"""Kinematic rows of the tabulated model, integrated exactly in the held-step boxes.

A row ``i`` whose tabulated rate is the state ``x_j`` itself (``f1_i = x_j`` on every node, ``f2_i``,
``D1_i``, ``D2_i`` zero, ``j`` a non-periodic axis that is not kinematic itself: a position and its
velocity) has the rate ``y_j + e`` with ``|e| <= slack`` (what the float storage lost of ``x_j`` on the
nodes; multilinear interpolation of the linear ``x_j`` is exact inside the grid). During a sub-step of
``h`` the velocity stays in its tube ``c_j + t G_j +- (r_j + t E_j)`` (``G_j`` its rate at the anchor,
``E_j = delta_j + (M rho)_j``, :func:`~robustreach.grid.discrete_boxes.hold_boxes`), so integrating it

    ``y_i(t) in c_i + t c_j + (t^2 / 2) G_j +- (r_i + t r_j + (t^2 / 2) E_j + t slack)``

is exact in the tube: the position's box grows by the velocity's uncertainty only, not by a Lipschitz
bound times the sub-step's motion (for the cart-pole at 0.04 s and full force: the hinge's box shrinks
from about a cell to a fraction of one). The a priori enclosure of row ``i`` obeys the same bound, which
is linear in ``rho``: row ``i`` of the enclosure's matrix is ``(h^2 / 2) M_j`` instead of ``h M_i``.
Beyond a non-periodic edge the tabulated velocity is clamped, not ``y_j``: a hold whose velocity tube
leaves the grid there gets no kinematic bound and is reported unenclosed (failure under either edge rule;
under ``conservative`` it is failure anyway).
"""
from __future__ import annotations

import torch
from torch import Tensor

from .grid import Grid


class Kinematics:
    """The kinematic rows ``rows`` (``x_rows' = x_cols``) and their ``slack`` ``(k,)`` float64."""

    def __init__(self, rows: Tensor, cols: Tensor, slack: Tensor) -> None:
        self.rows, self.cols, self.slack = rows, cols, slack

    @classmethod
    def detect(cls, grid: Grid, f1: Tensor, f2: Tensor, D1: Tensor, D2: Tensor) -> "Kinematics | None":
        """The kinematic rows of node tables ``f1, D1 (N, n)``, ``f2, D2 (N, n, m)`` (float64), or None."""
        x = grid.points(f1.device, torch.float64)
        pairs, slack = [], []
        for i in range(grid.ndim):
            if f2[:, i].any() or D1[:, i].any() or D2[:, i].any():
                continue
            for j in range(grid.ndim):
                if j == i or grid.periodic[j]:
                    continue
                top = float(x[:, j].abs().max())
                err = float((f1[:, i] - x[:, j]).abs().max())
                if err <= 1e-6 * (1.0 + top):
                    pairs.append((i, j))
                    slack.append(err + 1e-12 * (1.0 + top))  # node storage, and float64 interpolation
                    break
        kin = {i for i, _ in pairs}
        pairs_ok = [(k, p) for k, p in enumerate(pairs) if p[1] not in kin]  # no chains of positions
        if not pairs_ok:
            return None
        dev = f1.device
        return cls(torch.tensor([p[0] for _, p in pairs_ok], device=dev),
                   torch.tensor([p[1] for _, p in pairs_ok], device=dev),
                   torch.tensor([slack[k] for k, _ in pairs_ok], dtype=torch.float64, device=dev))

    def matrix(self, M: Tensor, h: float) -> Tensor:
        """The enclosure's matrix ``(B, n, n)``: ``h M`` with the kinematic rows ``(h^2 / 2) M_j``."""
        K = h * M
        K[:, self.rows] = 0.5 * h * h * M[:, self.cols]
        return K

    def anchor(self, a: Tensor, c: Tensor, g_est: Tensor, h: float) -> Tensor:
        """``a`` with the kinematic rows at the predicted path's midpoint."""
        i, j = self.rows, self.cols
        a = a.clone()
        a[:, i] = c[:, i] + 0.5 * h * c[:, j] + 0.125 * h * h * g_est[:, j]
        return a

    def _path(self, c: Tensor, g: Tensor, h: float) -> tuple[Tensor, Tensor, Tensor]:
        """Ends and extreme ``(B, k)`` of ``p(t) = c_i + t c_j + (t^2/2) g_j`` on ``[0, h]``: (p(h), min, max)."""
        i, j = self.rows, self.cols
        ci, cj, gj = c[:, i], c[:, j], g[:, j]
        end = ci + h * cj + 0.5 * h * h * gj
        t = torch.where(gj != 0, -cj / torch.where(gj != 0, gj, torch.ones_like(gj)), torch.zeros_like(gj))
        t = t.clamp(0.0, h)  # the stationary point, if inside the sub-step (else an end)
        mid = ci + t * cj + 0.5 * t * t * gj
        return end, torch.minimum(torch.minimum(ci, end), mid), torch.maximum(torch.maximum(ci, end), mid)

    def offsets(self, b: Tensor, a: Tensor, c: Tensor, r: Tensor, g: Tensor, delta: Tensor, h: float) -> Tensor:
        """``b`` of the enclosure with the kinematic rows' terms: ``max_t |p(t) - a_i| + r_i + h r_j +
        (h^2/2) delta_j + h slack``."""
        i, j = self.rows, self.cols
        _, lo, hi = self._path(c, g, h)
        b = b.clone()
        b[:, i] = (torch.maximum(hi - a[:, i], a[:, i] - lo) + r[:, i] + h * r[:, j]
                   + 0.5 * h * h * delta[:, j] + h * self.slack)
        return b

    def advance(self, c: Tensor, r: Tensor, g: Tensor, e: Tensor, c_end: Tensor, r_end: Tensor,
                low: Tensor, high: Tensor, h: float) -> None:
        """Overwrite the kinematic rows of the sub-step's end ``c_end, r_end`` and of the hull ``low, high``
        (in place); ``e = delta + M rho`` bounds the velocity tube's growth rate."""
        i, j = self.rows, self.cols
        end, lo, hi = self._path(c, g, h)
        r_i = r[:, i] + h * r[:, j] + 0.5 * h * h * e[:, j] + h * self.slack
        c_end[:, i], r_end[:, i] = end, r_i
        low[:, i] = torch.minimum(low[:, i], lo - r_i)
        high[:, i] = torch.maximum(high[:, i], hi + r_i)


__all__ = ["Kinematics"]
