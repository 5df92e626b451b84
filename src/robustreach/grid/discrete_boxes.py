"""One held control step of the grid-tabulated uncertain model, bounded by a box (sample-and-hold).

The model is ``xdot = f1(x) + d1 + (f2(x) + d2) u`` with ``|d1| <= D1(x)``, ``|d2| <= D2(x)``, the four
fields given on the grid nodes and interpolated multilinearly between them (exactly what a grid
checkpoint stores and the filters query): the *tabulated model*. The control ``u`` is held for ``dt``;
``d1, d2`` may vary arbitrarily in time (any measurable signal inside the state-dependent boxes).

:func:`hold_boxes` returns, for each state ``x`` and control ``u``, an axis-aligned box that holds every
state the tabulated model can reach at ``dt``. How (an interval midpoint method with a priori
enclosures, in float64): split ``dt`` into ``substeps`` of ``h``. With every state at the sub-step's
start inside ``c +- r``, the rate at ``y`` is ``g(y) + d`` with ``g = f1 + f2 u`` and
``|d| <= delta(y) = D1 + D2 |u|``. The tabulated fields are Lipschitz with the per-axis constants of
:class:`FieldTable` (the largest node difference along each axis over the spacing: exact constants of a
multilinear interpolant), so ``|g(y) - g(a)| <= Lg |y - a|`` and ``delta(y) <= delta(a) + Ld |y - a|``
componentwise, at the anchor ``a = c + (h/2) g_est`` (the predicted midpoint; ``g_est`` the previous
rate). With ``off = max(|(h/2) g_est|, |h g(a) - (h/2) g_est|)`` and ``M = Lg + Ld``,
``rho = (I - h M)^{-1} (r + off + h delta(a) + eta)`` (``eta > 0`` tiny) satisfies
``rho > r + off + h (delta(a) + M rho)``, so no trajectory leaves ``a +- rho`` during the sub-step
(first-exit argument); the rate stays within ``g(a) +- (delta(a) + M rho)`` and the state at time ``t``
of the sub-step lies in ``c + t g(a) +- (r + t (delta(a) + M rho))``. Any ``rho`` with that strict
inequality will do, so with ``local`` (:class:`~robustreach.grid.discrete_lipschitz.LocalLipschitz`) ``M``
is the bound over a window of cells around the anchor, ``rho`` is found by a fixed-point iteration, and
both the inequality and ``a +- rho`` lying inside the window are checked; where either fails the global
constants are used, and where those admit no enclosure either (``I - h M`` not an M-matrix) the hold is
*unenclosed*: ``enclosed`` False and ``excess`` :attr:`FieldTable.unenclosed`, charged as failure by the
solver and the filters. What is over-approximated: the field variation over each sub-step (Lipschitz
bounds, not the exact range) and the shape of the reachable set (its box hull). These boxes also cover the states *between* samples; how
far their hull reaches beyond a non-periodic edge of the grid is recorded as ``excess``.
Not covered: the learned model between grid nodes where it differs from its interpolation
(:func:`interpolation_gap` measures that gap on samples).
"""
from __future__ import annotations

import itertools
import math
from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from ..systems.base import ControlBox
from ..uncertainty.model import ModelFields, UncertainModel
from .discrete_kinematic import Kinematics
from .discrete_lipschitz import LocalLipschitz, auto_window
from .discrete_minimum import PaddedGrid, gather_block
from .grid import Grid

_FIELDS = ("f1", "f2", "D1", "D2")


class RateTable(NamedTuple):
    """``[g, delta]`` on the (padded) nodes for one held control, float32, and the slack ``(n,)`` float64
    that bounds what float32 storage and interpolation can lose of ``g`` and ``delta``."""

    padded: Tensor
    slack: Tensor


class HoldBox(NamedTuple):
    """Boxes of next states ``[lo, hi]`` ``(B, n)`` (float64) and ``excess`` ``(B,)``: how far (state units,
    largest over the non-periodic axes) any enclosure of the hold reached beyond the grid; 0 if none.
    enclosed ``(B,)``: False where no enclosure could be verified (``excess`` is then
    :attr:`FieldTable.unenclosed`) or a kinematic row's velocity left the grid (``excess`` > 0); then
    ``lo = hi = x`` and the hold must count as failure."""

    lo: Tensor
    hi: Tensor
    excess: Tensor
    enclosed: Tensor | None = None


def candidate_controls(controls: ControlBox, per_axis: int | Sequence[int] = 3) -> Tensor:
    """Held-control candidates ``(C, m)`` float64: per component ``per_axis`` evenly spaced values from
    ``lo`` to ``hi`` (the box's vertices included) plus 0, and every combination of them."""
    m = controls.dim
    counts = (int(per_axis),) * m if isinstance(per_axis, int) else tuple(int(k) for k in per_axis)
    if len(counts) != m or min(counts) < 2:
        raise ValueError(f"per_axis needs one count >= 2 per control component ({m}), got {per_axis}")
    axes = []
    for lo, hi, k in zip(controls.lo, controls.hi, counts):
        vals = torch.linspace(lo, hi, k, dtype=torch.float64)
        axes.append(torch.unique(torch.cat([vals, torch.zeros(1, dtype=torch.float64)])))
    return torch.tensor(list(itertools.product(*[a.tolist() for a in axes])), dtype=torch.float64)


def _np_like(t) -> Tensor:
    return t if isinstance(t, Tensor) else torch.as_tensor(t)


class FieldTable:
    """The four fields on the grid nodes (float64 torch), their multilinear interpolation and Lipschitz bounds.

    fields: ``ModelFields`` or a dict of ``f1, D1 (N, n)``, ``f2, D2 (N, n, m)`` (C-order nodes; leading
    grid-shaped axes are flattened). ``lipschitz[k]``: per field ``k``, ``(..., n)`` with the last axis the
    state axis ``d`` along which the constant holds (``f1, D1: (n, n)``, ``f2, D2: (n, m, n)``).
    """

    def __init__(self, grid: Grid, fields: ModelFields | dict, device: str | torch.device = "cpu") -> None:
        self.grid, self.device = grid, torch.device(device)
        n, num = grid.ndim, grid.num_points
        raw = {k: getattr(fields, k) for k in _FIELDS} if isinstance(fields, ModelFields) else fields
        f = {k: _np_like(raw[k]).to(self.device, torch.float64) for k in _FIELDS}
        f = {"f1": f["f1"].reshape(num, n), "D1": f["D1"].reshape(num, n),
             "f2": f["f2"].reshape(num, n, -1), "D2": f["D2"].reshape(num, n, -1)}
        if not all(torch.isfinite(v).all() for v in f.values()):
            raise ValueError("the model's fields are not finite on the whole grid")
        if (f["D1"] < 0).any() or (f["D2"] < 0).any():
            raise ValueError("uncertainty half-widths D1, D2 must be non-negative")
        self.n, self.m = n, f["f2"].shape[-1]
        self.table = torch.cat([f["f1"], f["f2"].reshape(num, -1), f["D1"], f["D2"].reshape(num, -1)], 1).contiguous()
        self.lipschitz = {k: self._lipschitz(v) for k, v in f.items()}
        # Rows whose rate is a state (a position's velocity): integrated exactly (.discrete_kinematic).
        self.kinematics = Kinematics.detect(grid, f["f1"], f["f2"], f["D1"], f["D2"])
        self.lo = torch.tensor(grid.lo, dtype=torch.float64, device=self.device)
        self.hi = torch.tensor(grid.hi, dtype=torch.float64, device=self.device)
        self.h = torch.tensor(grid.spacing, dtype=torch.float64, device=self.device)
        self.size = torch.tensor(grid.shape, dtype=torch.int64, device=self.device)
        self.periodic = torch.tensor(grid.periodic, dtype=torch.bool, device=self.device)
        # The excess reported for an unenclosed hold: farther than any box on the grid can reach beyond it.
        self.unenclosed = float((self.hi - self.lo).sum()) + 1.0
        self._local: dict[tuple[int, ...], LocalLipschitz] = {}
        self._pad = PaddedGrid(grid.shape, grid.periodic, (2,) * n)  # so the 2^n corners never wrap
        self._corners = self._pad.offsets((2,) * n)
        self._table_padded = self.padded(self.table)

    def _lipschitz(self, values: Tensor) -> Tensor:
        """Largest ``|difference| / spacing`` between neighbouring nodes along each axis (wrapping on periodic
        axes): the interpolant's exact per-axis Lipschitz constants, ``(*value_shape, n)``."""
        shaped = values.reshape(*self.grid.shape, *values.shape[1:])
        out = []
        for d, (h, periodic) in enumerate(zip(self.grid.spacing, self.grid.periodic)):
            diff = (torch.roll(shaped, -1, d) - shaped) if periodic else torch.diff(shaped, dim=d)
            out.append(diff.abs().amax(dim=tuple(range(self.grid.ndim))) / h)
        return torch.stack(out, -1)

    @classmethod
    def from_model(cls, model: UncertainModel, grid: Grid, device: str | torch.device = "cpu") -> "FieldTable":
        """Evaluate ``model`` on the grid nodes and tabulate it."""
        points = grid.points(device, torch.float64)
        with torch.no_grad():
            return cls(grid, model.fields(points.to(torch.float32)).map(lambda t: t.to(torch.float64)), device)

    def node_fields(self) -> ModelFields:
        """The node tables as ``ModelFields`` (``(N, n)`` / ``(N, n, m)``, float64)."""
        return self.split(self.table)

    def split(self, rows: Tensor) -> ModelFields:
        n, m = self.n, self.m
        a, b, c = n, n + n * m, 2 * n + n * m
        lead = rows.shape[:-1]
        return ModelFields(rows[..., :a], rows[..., a:b].reshape(*lead, n, m), rows[..., b:c],
                           rows[..., c:].reshape(*lead, n, m))

    def interpolate(self, table: Tensor, x: Tensor) -> Tensor:
        """Multilinear interpolation of a node table ``(N, F)`` at states ``(B, n)``: ``(B, F)`` (clamped at
        non-periodic edges, wrapped on periodic axes). ``table`` may be given already :meth:`padded`."""
        padded = table if table.shape[0] != self.grid.num_points else self.padded(table)
        s = (x - self.lo) / self.h
        last = (self.size - 1).to(s.dtype)
        s = torch.where(self.periodic, s, torch.minimum(torch.maximum(s, torch.zeros_like(last)), last))
        i0 = torch.floor(s)
        i0 = torch.where(self.periodic, i0, torch.minimum(i0, last - 1))
        frac = s - i0
        first = torch.remainder(i0.long(), self.size)
        block = gather_block(padded, self._corners, self._pad.base(first))      # (2, .., 2, B, F)
        block = block.reshape(*([2] * self.n), *block.shape[1:])
        frac = frac.to(block.dtype)  # located in the states' precision, weights in the table's
        for d in range(self.n):  # one axis at a time: lerp between its two corners
            block = (block[1] - block[0]).mul_(frac[:, d, None]).add_(block[0])
        return block

    def padded(self, table: Tensor) -> Tensor:
        """A node table with periodic axes extended by one node, for :meth:`interpolate`."""
        return self._pad.values(table)

    def at(self, x: Tensor) -> ModelFields:
        """The interpolated fields at states ``(B, n)``."""
        return self.split(self.interpolate(self._table_padded, x))

    def rate_table(self, u: Tensor) -> Tensor:
        """``[g, delta]`` ``(N, 2n)`` on the nodes for one held control ``u`` ``(m,)``: ``g = f1 + f2 u``,
        ``delta = D1 + D2 |u|`` (interpolating this table is interpolating the fields, as both are linear)."""
        f = self.node_fields()
        u = u.to(self.device, torch.float64)
        return torch.cat([f.f1 + f.f2 @ u, f.D1 + f.D2 @ u.abs()], 1).contiguous()

    def rate_lookup(self, u: Tensor, rates: Tensor | None = None) -> "RateTable":
        """:meth:`rate_table` (``rates`` if already computed) stored compactly for :func:`hold_boxes`:
        float32, padded, and the slack that covers the float32 storage and interpolation round-off
        (added to ``delta``: still rigorous)."""
        rates = self.rate_table(u) if rates is None else rates
        top = rates.abs().amax(0)
        # Storage (half an ulp) plus n lerps: a float32 weight (|b - a| <= 2 top) and three roundings each.
        err = (6 * self.n + 2) * 2.0 ** -24 * top
        return RateTable(self.padded(rates.float()).contiguous(), err[:self.n] + err[self.n:])

    def local_lipschitz(self, h: float, u_max: Tensor, window: Sequence[int] | None = None) -> LocalLipschitz:
        """The windowed per-cell bounds of :mod:`.discrete_lipschitz` for sub-steps of ``h`` and controls up to
        ``u_max`` ``(m,)`` in magnitude (``window``: per-axis half-widths in cells; default from the rates).
        Built once per window and kept."""
        f = self.node_fields()
        if window is None:
            window = auto_window(self.grid, f.f1, f.f2, f.D1, f.D2, u_max.to(self.device, torch.float64), h)
        key = tuple(int(w) for w in window)
        if key not in self._local:
            self._local[key] = LocalLipschitz(self.grid, f.f1, f.f2, f.D1, f.D2, key)
        return self._local[key]

    def rate_lipschitz(self, u_abs: Tensor) -> Tensor:
        """``M = Lg + Ld`` ``(B, n, n)`` for ``|u|`` ``(B, m)``: row ``i`` bounds the change of rate component
        ``i``'s nominal part and of its uncertainty half-width per unit move along each axis."""
        L = self.lipschitz
        Lg = L["f1"] + torch.einsum("ijd,bj->bid", L["f2"], u_abs)
        Ld = L["D1"] + torch.einsum("ijd,bj->bid", L["D2"], u_abs)
        return Lg + Ld

    def beyond(self, lo: Tensor, hi: Tensor) -> Tensor:
        """How far ``[lo, hi]`` ``(B, n)`` reaches beyond the grid on non-periodic axes, ``(B,)`` (0 inside;
        a round-off tolerance of 1e-9 of the axis length is forgiven)."""
        tol = 1e-9 * (self.hi - self.lo)
        out = torch.maximum(self.lo - tol - lo, hi - self.hi - tol).clamp(min=0.0)
        return torch.where(self.periodic, torch.zeros_like(out), out).amax(-1)


def hold_matrices(table: FieldTable, u_abs: Tensor, h: float, strict: bool = True) -> tuple[Tensor, Tensor]:
    """``M`` and ``(I - h M)^{-1}`` ``(B, n, n)`` for controls ``|u|`` ``(B, m)`` and sub-steps of ``h``, with
    the global Lipschitz constants. ``strict``: raise where no enclosure exists; otherwise those rows of the
    inverse are NaN (and :func:`hold_boxes` needs local bounds there)."""
    M = table.rate_lipschitz(u_abs)
    eye = torch.eye(table.n, dtype=torch.float64, device=table.device)
    Ainv = torch.linalg.inv(eye - enclosure_matrix(table, M, h))
    # I - hM is a non-singular M-matrix (a valid enclosure exists) exactly when its inverse is >= 0.
    valid = (torch.isfinite(Ainv) & (Ainv >= 0)).flatten(1).all(1)
    if not strict:
        return M, torch.where(valid[:, None, None], Ainv, torch.full_like(Ainv, math.nan))
    if not valid.all():
        raise ValueError(f"a sub-step of {h:.3g} s is too long for the model's Lipschitz constants "
                         f"(largest {float(M.amax()):.3g} per second): use more substeps")
    return M, Ainv


def _apply(A: Tensor, v: Tensor) -> Tensor:
    """``A v`` per row: ``A`` ``(B, n, n)`` or ``(1, n, n)`` (shared), ``v`` ``(B, n)``."""
    return v @ A[0].T if A.shape[0] == 1 else (A @ v.unsqueeze(-1)).squeeze(-1)


def enclosure_matrix(table: FieldTable, M: Tensor, h: float) -> Tensor:
    """``K`` of the a priori enclosure ``rho > b + K rho``: ``h M``, kinematic rows ``(h^2 / 2) M_j``."""
    return h * M if table.kinematics is None else table.kinematics.matrix(M, h)


def _local_enclosure(hM: Tensor, target: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """``rho`` ``(B, n)`` and ``ok``: where ``ok``, ``rho > 0`` and ``rho > b + K rho`` (checked, ``K = hM``
    the enclosure's matrix): the solution of ``(I - K) rho = target`` (``target`` a little above ``b``),
    raised by 1e-6."""
    eye = torch.eye(hM.shape[-1], dtype=hM.dtype, device=hM.device)
    rho, info = torch.linalg.solve_ex(eye - hM, target)
    rho = rho * (1 + 1e-6)
    ok = ((info == 0) & torch.isfinite(rho).all(1) & (rho > 0).all(1)
          & (rho > b + (hM @ rho.unsqueeze(-1)).squeeze(-1)).all(1))
    return rho, ok


@torch.no_grad()
def hold_boxes(table: FieldTable, x: Tensor, u: Tensor, dt: float, substeps: int = 4,
               start_rates: Tensor | None = None, rates: RateTable | None = None,
               matrices: tuple[Tensor, Tensor] | None = None, local: LocalLipschitz | None = None) -> HoldBox:
    """A box holding every state the tabulated model reaches from ``x`` ``(B, n)`` with ``u`` ``(B, m)``
    held for ``dt`` against any uncertainty inside its bounds (see the module docstring for the method).

    rates: :meth:`FieldTable.rate_lookup` when every row holds the same control (faster look-ups);
    start_rates: ``[g, delta]`` ``(B, 2n)`` at ``x`` if already known (grid nodes need no interpolation).
    matrices: :func:`hold_matrices` for these controls (rows, or one row for all), if already known.
    local: windowed Lipschitz bounds (:meth:`FieldTable.local_lipschitz`; the global ones where they do
    not verify). Without ``local``, raises ``ValueError`` when a sub-step is too long for the fields'
    global Lipschitz constants (``h M`` must have spectral radius below 1): pass more ``substeps``; with
    it, such holds come back unenclosed (``enclosed`` False).
    """
    if not (dt > 0 and substeps >= 1):
        raise ValueError(f"need dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
    n = table.n
    c = x.to(table.device, torch.float64)
    u = u.to(table.device, torch.float64)
    h = dt / substeps
    u_abs = u.abs()
    M, Ainv = matrices if matrices is not None else hold_matrices(table, u_abs, h, strict=local is None)
    enclosed = torch.ones(c.shape[0], dtype=torch.bool, device=table.device)
    kin = table.kinematics

    def rates_at(z: Tensor) -> Tensor:
        if rates is not None:
            gd = table.interpolate(rates.padded, z).double()
            gd[:, n:] += rates.slack
            return gd
        f = table.at(z)
        return torch.cat([f.f1 + (f.f2 @ u.unsqueeze(-1)).squeeze(-1),
                          f.D1 + (f.D2 @ u_abs.unsqueeze(-1)).squeeze(-1)], 1)

    r = torch.zeros_like(c)
    low, high = c.clone(), c.clone()  # the hull of the states during the whole hold
    g_est = (start_rates if start_rates is not None else rates_at(c))[:, :n]
    for _ in range(substeps):
        # Anchor the sub-step at its predicted midpoint a = c + (h/2) g_est, where the rate g(a) is read.
        a = c + 0.5 * h * g_est
        if kin is not None:
            a = kin.anchor(a, c, g_est, h)
        gd = rates_at(a)
        g, delta = gd[:, :n], gd[:, n:]
        # While the state stays in a +- rho: rate in g(a) +- (delta(a) + M rho), so
        # |y(t) - a| <= |t g(a) - (h/2) g_est| + r + h (delta(a) + M rho), largest at t = 0 or h.
        off = torch.maximum(0.5 * h * g_est.abs(), (h * g - 0.5 * h * g_est).abs())
        b = r + off + h * delta
        if kin is not None:
            b = kin.offsets(b, a, c, r, g, delta, h)
        target = b * (1 + 1e-9) + 1e-12
        rho = _apply(Ainv, target)  # strictly beyond the fixed point (NaN where the global M admits none)
        Mr = M
        if local is not None:
            s_a = (a - table.lo) / table.h
            M_loc = local.at(local.cell_of(s_a), u_abs)
            rho_loc, ok = _local_enclosure(enclosure_matrix(table, M_loc, h), target, b)
            lo_r, hi_r = local.reach(s_a)
            ok &= ((s_a - rho_loc / table.h >= lo_r) & (s_a + rho_loc / table.h <= hi_r)).all(1)
            rho = torch.where(ok[:, None], rho_loc, rho)
            Mr = torch.where(ok[:, None, None], M_loc, M.expand(M_loc.shape[0], -1, -1))
            enclosed &= torch.isfinite(rho).all(1)
            rho = torch.where(enclosed[:, None], rho, torch.zeros_like(rho))
        # During the sub-step the state is in c + t g(a) +- (r + t e), t in [0, h]: affine in t, so the
        # hull of its ends holds the whole tube.
        e = delta + _apply(Mr, rho)
        r_end = r + h * e
        c_end = c + h * g
        low = torch.minimum(low, torch.minimum(c - r, c_end - r_end))
        high = torch.maximum(high, torch.maximum(c + r, c_end + r_end))
        if kin is not None:
            kin.advance(c, r, g, e, c_end, r_end, low, high, h)
        r, c, g_est = r_end, c_end, g
    pad = r * 1e-12 + 1e-15  # float64 round-off of the sums, outward
    lo, hi = c - r - pad, c + r + pad
    excess = table.beyond(torch.minimum(low - pad, lo), torch.maximum(high + pad, hi))
    excess = torch.where(enclosed, excess, torch.full_like(excess, table.unenclosed))
    valid = enclosed
    if kin is not None:  # a velocity beyond the grid is clamped there: the exact integral no longer holds
        j, tol = kin.cols, 1e-9 * (table.hi - table.lo)[kin.cols]
        valid = valid & ~((low[:, j] < table.lo[j] - tol) | (high[:, j] > table.hi[j] + tol)).any(1)
    if bool(valid.all()):
        return HoldBox(lo, hi, excess, valid)
    start, keep = x.to(table.device, torch.float64), valid[:, None]
    return HoldBox(torch.where(keep, lo, start), torch.where(keep, hi, start), excess, valid)


@torch.no_grad()
def interpolation_gap(model: UncertainModel, table: FieldTable, samples: int = 4096, seed: int = 0) -> ModelFields:
    """Largest ``|model - tabulated model|`` per field component over random states in the grid box.

    A measurement, not a bound: the held-step boxes are exact for the tabulated model, and this says how
    far the learned model itself is from it between nodes (add it to ``D1``/``D2`` to cover it).
    """
    gen = torch.Generator().manual_seed(seed)
    x = table.lo + (table.hi - table.lo) * torch.rand(samples, table.n, generator=gen, dtype=torch.float64)
    exact = model.fields(x.to(torch.float32)).map(lambda t: t.to(torch.float64))
    approx = table.at(x)
    return ModelFields(*((getattr(exact, k) - getattr(approx, k)).abs().amax(0) for k in _FIELDS))


__all__ = ["HoldBox", "RateTable", "FieldTable", "hold_boxes", "hold_matrices", "enclosure_matrix", "candidate_controls",
           "interpolation_gap"]
