"""Discrete-time (sample-and-hold) robust reachability on a grid: the robust Bellman recursion.

The plant holds each control for ``dt`` (an env step). With ``Box(x, u)`` a box that holds every state
the grid-tabulated uncertain model reaches from ``x`` in ``dt`` with ``u`` held, against any
uncertainty inside its bounds (:func:`~robustreach.grid.discrete_boxes.hold_boxes`), the solver iterates
on the grid nodes

    ``V_0 = l``,   ``V_{k+1}(x) = min( l(x), max_{u in candidates} min_{y in Box(x, u)} W_k(y) )``

where ``W_k`` is the multilinear interpolant of ``V_k`` and the inner minimum is taken over the whole
box, never above ``W_k`` anywhere in it (:func:`~robustreach.grid.discrete_minimum.box_minimum`:
``separable`` by default, ``multilinear`` exact, ``nodes`` the minimum over the touched cells' nodes).
Candidates are a finite set of the control box (its vertices, 0 and a per-component grid), so the
maximum is a lower bound of the maximum over the box. The boxes do not depend on ``V``: they are
computed once, then every iteration is one gather-and-minimum pass over (node, candidate) pairs, in
chunks of bounded memory.

Edges (``edges="conservative"``, default): a hold whose states leave a non-periodic edge of the grid
at any moment (the boxes bound the states between samples too) counts as failure: that candidate's
value is ``edge_value - excess`` with ``edge_value = min(min l, 0)`` and ``excess`` how far it left,
below every value the failure function takes on the grid. ``"clip"`` clamps the boxes into the grid
instead (optimistic at the edges; flagged in the caveats).

The recursion is monotone (``V_{k+1} <= V_k``) in exact arithmetic; the largest rise that round-off
produced is recorded as ``max_increase`` and removed (``V_{k+1} = min(V_{k+1}, V_k)``), so the safe set
never grows with the horizon. It stops at ``steps`` or, with ``steps=None``, when the largest change
is at most ``tolerance``.

What holds. Everything is about the *tabulated model* (the learned model's ``f1, f2, D1, D2`` on the
nodes, interpolated multilinearly: what the checkpoint stores) with its bounds, the control held for
``dt``, and the disturbance any signal inside the bounds. (1) Each box holds every state that model
reaches in one hold, and the hold's states in between (rigorous, round-off covered outward). (2) At a
node, ``V_{k+1}(x) > c`` means ``l(x) > c`` and some candidate, held for ``dt``, keeps every next state
inside the grid and in ``{W_k > c}``. (3) The filter (:mod:`robustreach.filter.discrete`) checks (2) at
the actual state: when it reports ``certified``, every next state lies in ``{V > level}``. Not implied:
that every non-node state in ``{V > level}`` has a certified control (where ``V`` is convex across a
cell the interpolant is above the true value; the filter then says so and applies its best candidate);
that the failure set is avoided between samples (only the grid's edges are checked there); anything
about the plant beyond the learned bounds, or about the learned model where it differs from its
interpolation (:func:`~robustreach.grid.discrete_boxes.interpolation_gap` measures that). For linear
dynamics and a concave ``l`` (keep-in boxes) the true discrete-time value is concave, the interpolant is
below it, and ``{V_K > 0}`` lies inside the exact ``K``-step safe set (``tests/test_discrete.py``).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Literal, Sequence

import torch
from torch import Tensor

from ..uncertainty.model import ModelFields, UncertainModel
from .discrete_boxes import FieldTable, candidate_controls, hold_boxes, hold_matrices
from .discrete_minimum import MODES, PaddedGrid, block_minimum, cell_span, index_boxes
from .grid import Grid
from .settings import LATE_SHARE, late_set_change

EDGES = ("conservative", "clip")
# Outward widening (cells) of the boxes when stored in float32 index coordinates.
INDEX_PAD = 1e-5


@dataclass(frozen=True)
class DiscreteSettings:
    """Settings of :func:`solve_discrete`.

    dt: the hold (seconds). substeps: sub-steps of the box integration over the hold; the box's centre is
    integrated to first order and that error is part of its radius, so more sub-steps give tighter boxes and a
    larger (still enclosed) set (the learned robust pendulum, 201^2, 14 holds of 0.05 s: 7.2% of the box at 4,
    8.0% at 16, 8.2% at 32; README, session 9, for what that does in closed loop). controls_per_axis:
    candidate values per control component (``lo .. hi`` evenly, plus 0). interpolation: ``separable``,
    ``multilinear`` or ``nodes`` (see :mod:`.discrete_minimum`). edges: ``conservative`` or ``clip``. lipschitz:
    the field bounds of the boxes, ``local`` (over a window of cells around each sub-step, the global ones
    where that does not verify; :mod:`.discrete_lipschitz`) or ``global`` (one constant per field, component
    and axis: a sharp feature anywhere widens every box, and may leave no enclosure). tolerance: the
    largest change that ends a convergence run. The conservative boxes keep lowering ``V`` slightly after the set has
    settled (the double integrator, 41^2, holds of 0.1 s: about 1.05e-6 a hold after 40 holds, in float32 and float64
    alike), so a tolerance below that never ends a run. max_steps: cap of a convergence run. dtype: of ``V``
    during the iteration (float32: its own round-off, about 1e-7 of ``|V|``, is not covered outward). memory: bytes one chunk of the iteration may use (boxes are stored beside it:
    about ``4 (2 n + 3)`` bytes per node and candidate).
    """

    dt: float
    substeps: int = 4
    controls_per_axis: int | tuple[int, ...] = 3
    interpolation: Literal["separable", "multilinear", "nodes"] = "separable"
    edges: Literal["conservative", "clip"] = "conservative"
    lipschitz: Literal["local", "global"] = "local"
    tolerance: float = 1e-5
    max_steps: int = 2000
    dtype: Literal["float32", "float64"] = "float32"
    memory: int = 256 * 2 ** 20

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0 and self.substeps >= 1):
            raise ValueError(f"need dt > 0 and substeps >= 1, got dt={self.dt}, substeps={self.substeps}")
        if self.interpolation not in MODES:
            raise ValueError(f"interpolation must be one of {MODES}, got {self.interpolation!r}")
        if self.edges not in EDGES:
            raise ValueError(f"edges must be one of {EDGES}, got {self.edges!r}")
        if self.lipschitz not in ("local", "global"):
            raise ValueError(f"lipschitz must be 'local' or 'global', got {self.lipschitz!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype!r}")

    def caveats(self) -> list[str]:
        """Ways this solve is less than the documented guarantee."""
        if self.edges == "clip":
            return [("edges=clip: a hold that leaves the grid through a non-periodic edge is clamped into it, not "
                     "counted as failure; the safe set may be optimistic near the edges")]
        return []

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class DiscreteSolution:
    """The result of :func:`solve_discrete` (tensors on the solve device).

    value: ``V_K`` (grid shape) after ``steps`` iterations of ``dt``. changes: ``max |V_{k+1} - V_k|`` per
    iteration; max_increase: the largest ``V_{k+1} - V_k`` seen (0 or below: monotone). converged: a fixed
    point (the last hold changed nothing: the set holds for ever, ``horizon`` None). settled: a convergence run
    ended with a change at most the tolerance (or at a fixed point); short of a fixed point the value still
    covers ``steps * dt`` seconds only. box_time: seconds to compute the held-step boxes; wall_time:
    seconds of iterating; values, times: optional snapshots ``V_k`` at ``k dt`` (time-to-go). info:
    ``unenclosed_share`` (pairs whose hold had no verified enclosure at all: charged as failure) and ``window``
    (the local Lipschitz bounds' half-widths in cells; None with global ones). late_from, late_change: for a
    fixed number of holds, the share of the safe set at time-to-go ``late_from`` (the first hold past 80% of
    them) that changed by the last hold, as :class:`~robustreach.grid.solver.GridSolution` reports it.
    """

    value: Tensor
    failure: Tensor
    fields: ModelFields
    candidates: Tensor
    settings: DiscreteSettings
    steps: int
    converged: bool
    changes: list[float]
    max_increase: float
    edge_value: float
    box_time: float
    wall_time: float
    leaving_share: float
    span: tuple[int, ...]
    values: Tensor | None = None
    times: Tensor | None = None
    info: dict = field(default_factory=dict)
    settled: bool = False
    late_from: float | None = None
    late_change: float | None = None

    @property
    def dt(self) -> float:
        return self.settings.dt

    @property
    def horizon(self) -> float | None:
        """Seconds solved for; None when the iteration reached a fixed point (the set holds for ever)."""
        return None if self.converged else self.steps * self.settings.dt

    @property
    def time_per_step(self) -> float:
        return self.wall_time / max(self.steps, 1)

    def diagnostics(self) -> dict:
        """A JSON-ready record of how the solve ran (for a checkpoint's config)."""
        return {"dt": self.dt, "steps": self.steps, "converged": self.converged, "settled": self.settled,
                "final_change": self.changes[-1] if self.changes else None, "max_increase": self.max_increase,
                "leaving_share": self.leaving_share, "unenclosed_share": self.info.get("unenclosed_share"),
                "late_from": self.late_from, "late_change": self.late_change, "caveats": self.settings.caveats()}


class HeldPairs:
    """Every (node, candidate) pair's held-step box, as the block of nodes it spans and its end fractions.

    Built once per solve (the boxes do not depend on ``V``). A pair whose hold leaves the grid (edges
    ``conservative``) has a fixed value, ``edge_value - excess``; the others are grouped by the number of
    nodes their box spans per axis, so :meth:`candidate_values` is one padding-free gather pass per group.
    Stored per pair: the edge charge (4 bytes); per pair inside: a flat base index and its pair id (16)
    and the end fractions (``8 n``).
    """

    def __init__(self, grid: Grid, table: FieldTable, candidates: Tensor, settings: DiscreteSettings,
                 edge_value: float, device: torch.device) -> None:
        self.grid, self.settings = grid, settings
        n, C, N = grid.ndim, candidates.shape[0], grid.num_points
        self.num_candidates = C
        size = torch.tensor(grid.shape, device=device)
        per = torch.tensor(grid.periodic, device=device)
        points = grid.points(device, torch.float64)
        first = torch.empty(N * C, n, dtype=torch.int16, device=device)
        span = torch.empty(N * C, n, dtype=torch.int16, device=device)
        ta = torch.empty(N * C, n, dtype=torch.float32, device=device)
        tb = torch.empty_like(ta)
        cap = torch.full((N * C,), float("inf"), dtype=torch.float32, device=device)
        leaving = unenclosed = 0
        chunk = 65536
        h = settings.dt / settings.substeps
        local = (table.local_lipschitz(h, candidates.abs().amax(0)) if settings.lipschitz == "local" else None)
        self.window = None if local is None else local.window
        for c in range(C):  # pair p = node * C + c
            u = candidates[c].to(device, torch.float64)
            rates = table.rate_table(u)
            lookup = table.rate_lookup(u, rates)
            M, Ainv = hold_matrices(table, u.abs()[None], h, strict=local is None)
            for a in range(0, N, chunk):
                b = min(N, a + chunk)
                box = hold_boxes(table, points[a:b], u.expand(b - a, -1), settings.dt, settings.substeps,
                                 start_rates=rates[a:b], rates=lookup, matrices=(M, Ainv), local=local)
                sl, sh = index_boxes(box.lo, box.hi, table.lo, table.h, size, per, pad=INDEX_PAD)
                f, q, fa, fb = cell_span(sl, sh, size, per)
                rows = torch.arange(a, b, device=device) * C + c
                first[rows], span[rows], ta[rows], tb[rows] = f.to(torch.int16), q.to(torch.int16), fa.float(), fb.float()
                out = box.excess > 0
                leaving += int(out.sum())
                # An unenclosed hold is charged as failure under either edge rule.
                charged = out if settings.edges == "conservative" else ~box.enclosed
                unenclosed += int((box.excess >= table.unenclosed).sum())
                cap[rows] = torch.where(charged, edge_value - box.excess, torch.full_like(box.excess, float("inf"))).float()
        self.leaving_share = leaving / (N * C)
        self.unenclosed_share = unenclosed / (N * C)
        self.cap = cap
        inside = torch.isinf(cap).nonzero().squeeze(1)
        span = span[inside]
        self.span = tuple(int(v) for v in span.amax(0).tolist()) if inside.numel() else (2,) * n
        self.padded = PaddedGrid(grid.shape, grid.periodic, self.span)
        key = torch.zeros(inside.shape[0], dtype=torch.int64, device=device)
        for d in range(n):
            key = key * 4096 + span[:, d].long()
        key, order = torch.sort(key, stable=True)
        self.ids = inside[order]
        del inside
        self.base = self.padded.base(first[self.ids].long())
        del first
        self.ta, self.tb = ta[self.ids].T.contiguous(), tb[self.ids].T.contiguous()  # (n, P): rows read whole
        spans = span[order]
        del ta, tb, span, order
        _, counts = torch.unique_consecutive(key, return_counts=True)
        self.chunks: list[tuple[int, int, tuple[int, ...]]] = []
        start = 0
        for cnt in counts.tolist():
            sp = tuple(int(v) for v in spans[start].tolist())
            block = 1
            for v in sp:
                block *= v
            per_chunk = max(1, settings.memory // (block * 48))  # index (8), values and temporaries (~40)
            for c0 in range(start, start + cnt, per_chunk):
                self.chunks.append((c0, min(start + cnt, c0 + per_chunk), sp))
            start += cnt

    def candidate_values(self, v_flat: Tensor) -> Tensor:
        """``min over Box(x, u) of W`` for every pair (``edge_value - excess`` where the hold leaves), ``(N, C)``."""
        v_pad = self.padded.values(v_flat)
        out = torch.empty(self.ids.shape[0], dtype=v_flat.dtype, device=v_flat.device)
        mode = self.settings.interpolation
        for a, b, span in self.chunks:
            out[a:b] = block_minimum(v_pad, self.padded.offsets(span), self.base[a:b],
                                     self.ta[:, a:b], self.tb[:, a:b], span, mode)
        vals = self.cap.to(v_flat.dtype, copy=True)
        vals[self.ids] = out
        return vals.reshape(-1, self.num_candidates)


def hold_count(horizon: float | None, dt: float) -> int | None:
    """Holds of ``dt`` covering ``horizon`` seconds (None: to convergence); refuses a horizon that is not a whole
    number of holds, naming the nearest."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"the hold must be a finite positive number of seconds, got {dt}")
    if horizon is None:
        return None
    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"the horizon must be a finite positive number of seconds (or null), got {horizon}")
    count = round(horizon / dt)
    if count < 1 or abs(count * dt - horizon) > 1e-6 * max(1.0, horizon):
        raise ValueError(f"horizon {horizon} s is not a whole number of holds of {dt} s "
                         f"(nearest: {max(count, 1)} holds = {max(count, 1) * dt:g} s)")
    return count


def _resolve_device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@torch.no_grad()
def solve_discrete(model: UncertainModel | ModelFields, failure: Callable[[Tensor], Tensor], grid: Grid,
                   settings: DiscreteSettings, steps: int | None, save_every: int | None = None,
                   candidates: Tensor | Sequence[Sequence[float]] | None = None,
                   device: str | torch.device | None = None, progress: bool = False) -> DiscreteSolution:
    """The discrete-time robust safe set ``{V_K > 0}`` of ``{failure < 0}`` under holds of ``settings.dt``.

    model: the uncertain model (evaluated once on the grid nodes) or its node fields. steps: number of
    holds (the horizon is ``steps * dt``), or None to iterate until the largest change is at most
    ``settings.tolerance`` (at most ``settings.max_steps``). save_every: keep ``V_k`` every this many
    steps (and the last). candidates: held controls ``(C, m)`` (default: :func:`candidate_controls`).
    """
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be at least 1 (or None for convergence), got {steps}")
    device = _resolve_device(device)
    dtype = getattr(torch, settings.dtype)
    points = grid.points(device, torch.float32)
    if isinstance(model, UncertainModel):
        if grid.ndim != model.state_dim or tuple(grid.periodic) != tuple(model.domain.periodic):
            raise ValueError("the grid's dimensions or periodic axes differ from the model's domain")
        fields = model.fields(points)
        controls = model.controls
    else:
        fields, controls = model, None
    # The tabulated model is the float32 node tables (what the checkpoint stores), read in float64.
    fields = fields.map(lambda t: t.to(device=device, dtype=torch.float32))
    t0 = time.perf_counter()
    table = FieldTable(grid, fields, device)
    if candidates is None:
        if controls is None:
            raise ValueError("pass candidates when the model is given as fields")
        candidates = candidate_controls(controls, settings.controls_per_axis)
    candidates = torch.as_tensor(candidates, dtype=torch.float64).reshape(-1, table.m)
    l_values = failure(points.to(torch.float64) if settings.dtype == "float64" else points).to(device, dtype)
    if l_values.shape != (grid.num_points,) or not torch.isfinite(l_values).all():
        raise ValueError("the failure function must give one finite value per grid node")
    edge_value = min(float(l_values.min()), 0.0)
    pairs = HeldPairs(grid, table, candidates, settings, edge_value, device)
    box_time = time.perf_counter() - t0

    from tqdm.auto import tqdm

    v = l_values.clone()
    changes: list[float] = []
    max_increase = float("-inf")
    saved: list[tuple[float, Tensor]] = [(0.0, v.clone())] if save_every else []
    limit = steps if steps is not None else settings.max_steps
    late_at = None if steps is None else math.ceil((1 - LATE_SHARE) * steps - 1e-9)  # the first hold past 80%
    late_at = None if late_at is None or late_at >= steps else late_at  # 1-4 holds: no late share to report
    late_before: Tensor | None = None
    converged = settled = False
    bar = tqdm(total=limit, unit="hold", desc="held-step solve", disable=not progress, leave=False, mininterval=0.5)
    t1 = time.perf_counter()
    k = 0
    for k in range(1, limit + 1):
        new = torch.minimum(l_values, pairs.candidate_values(v).amax(1))
        diff = new - v
        max_increase = max(max_increase, float(diff.max()))  # 0 in exact arithmetic; round-off otherwise
        new = torch.minimum(new, v)  # so the set never grows, even by round-off
        change = float((v - new).max())
        changes.append(change)
        v = new
        if k == late_at:
            late_before = v > 0
        if save_every and (k % save_every == 0 or k == limit):
            saved.append((k * settings.dt, v.clone()))
        bar.update(1)
        bar.set_postfix_str(f"max change {change:.3g}", refresh=False)
        if change == 0.0:  # a fixed point: the set holds for ever
            converged = True
            break
        if steps is None and change <= settings.tolerance:  # settled, not a fixed point: the horizon is K dt
            settled = True
            break
    bar.close()
    wall = time.perf_counter() - t1
    if save_every and saved[-1][0] != k * settings.dt:
        saved.append((k * settings.dt, v.clone()))
    times = values = None
    if saved:
        times = torch.tensor([t for t, _ in saved], dtype=torch.float64)
        values = torch.stack([s.reshape(grid.shape) for _, s in saved])
    return DiscreteSolution(value=v.reshape(grid.shape), failure=l_values.reshape(grid.shape), fields=fields,
                            candidates=candidates, settings=settings, steps=k, converged=converged, changes=changes,
                            max_increase=max_increase, edge_value=edge_value, box_time=box_time, wall_time=wall,
                            leaving_share=pairs.leaving_share, span=pairs.span, values=values, times=times,
                            info={"unenclosed_share": pairs.unenclosed_share, "window": pairs.window},
                            settled=settled or converged,
                            late_from=None if late_before is None else late_at * settings.dt,
                            late_change=None if late_before is None else late_set_change(late_before, v > 0))


__all__ = ["DiscreteSettings", "DiscreteSolution", "HeldPairs", "solve_discrete", "hold_count", "EDGES"]
