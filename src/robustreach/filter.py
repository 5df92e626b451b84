"""The safety filter a robot runs: least-restrictive switching or a smooth minimal correction.

A :class:`SafetyFilter` wraps a solved :class:`~robustreach.value.ValueFunction` (grid or neural) and
answers three questions about one state ``(n,)`` or a batch ``(B, n)``, numpy or torch, returning the
same kind it was given: ``value(x)``, ``safe_control(x)`` (the robust ``u*``) and
``filter(x, u_nominal) -> (u, intervened)``.

Modes (``h(x) = V(x) - threshold``, ``threshold = value.level + SafetyFilter.threshold``):

- ``switch`` (least restrictive): ``u = u_nominal`` while ``h > 0``, else ``u = u*``.
- ``smooth``: the control closest to ``u_nominal`` (Euclidean) whose worst-case rate of the value is no
  worse than a class-K margin, ``min_d <grad V, f1 + d1 + (f2 + d2) u> >= -gamma(h)``. With box
  uncertainty the left side is ``b + sum_j g_j(u_j)``, ``b = p.f1 - sum_i |p_i| D1_i`` and
  ``g_j(u) = u a_j - |u| s_j`` (``a, s`` from :func:`~robustreach.hamiltonian.control_gains`): concave,
  piecewise linear and separable in ``u``, so the projection is solved exactly by a search over the
  multiplier's breakpoints (:func:`closest_feasible_control`). When no control satisfies the
  constraint the filter returns ``u*``, the maximiser of the left side.

Bad input never becomes a silent wrong control. Every problem raises :class:`FilterInputError` (a
``ValueError``) naming what is wrong, except that with ``on_invalid="safe"`` a bad *value* of the
nominal control (NaN, inf, outside the control box) is replaced by ``u*`` and flagged:

============================================  ==========================================
always raises                                 falls back to ``u*`` with ``on_invalid="safe"``
============================================  ==========================================
NaN / inf in the state                        NaN / inf in the nominal control
state of the wrong shape or dimension         nominal control outside the control box
state outside the solved domain (a            
non-periodic dimension)                       
nominal control of the wrong shape            
missing, truncated or foreign checkpoint      
checkpoint for another system                 
value function non-finite at a valid state    
============================================  ==========================================

A state is never guessed at: without a trustworthy state there is no safe control to fall back to.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Literal, NamedTuple, Union

import numpy as np
import torch
from torch import Tensor

from .hamiltonian import control_gains, hamiltonian_value, optimal_control
from .value import PointQuery, ValueFunction, load_value

Margin = Union[float, Callable[[np.ndarray], np.ndarray]]

# Slack on box and domain checks, relative to the box width: a float32 nominal controller that
# outputs exactly ``u_hi`` reads back as ``u_hi * (1 + 1e-8)``, which is not a bad control.
_RELATIVE_SLACK = 1e-6
_HUGE = np.finfo(np.float64).max


class FilterInputError(ValueError):
    """A state, nominal control or checkpoint the filter cannot safely act on; the message says which."""


class CheckpointError(FilterInputError):
    """A checkpoint that is missing, unreadable (truncated, foreign) or for another system."""


class FilterDecision(NamedTuple):
    """The full answer of :meth:`SafetyFilter.decide` (same kind as the input state).

    control: the control to apply; intervened: the filter changed the nominal control (or replaced an
    invalid one); value: ``V(x)``; invalid_nominal: the nominal control was NaN/inf/outside the box
    and ``u*`` was used instead (only with ``on_invalid="safe"``).
    """

    control: Any
    intervened: Any
    value: Any
    invalid_nominal: Any


class _Kind(NamedTuple):
    """How the caller's state arrived, so answers go back in the same form."""

    torch: bool
    single: bool
    dtype: Any
    device: Any

    def out(self, a: np.ndarray, boolean: bool = False):
        if self.single:
            a = a[0]
        if self.torch:  # from_numpy + .to is the cheapest route; the arrays here are never reused
            t = torch.from_numpy(np.asarray(a))
            return t.to(device=self.device, dtype=torch.bool if boolean else self.dtype)
        if boolean:
            return bool(a) if self.single else a
        a = a.astype(self.dtype, copy=False)
        return a.item() if self.single and a.ndim == 0 else a


def _to_numpy(x: Any) -> tuple[np.ndarray, bool, Any, Any]:
    """``(array float64, is_torch, dtype, device)``; dtype is what answers are returned in."""
    if isinstance(x, Tensor):
        dtype = x.dtype if x.is_floating_point() else torch.float32
        return x.numpy(force=True).astype(np.float64, copy=False), True, dtype, x.device
    try:
        a = np.asarray(x)
    except ValueError as err:  # ragged nested lists
        raise FilterInputError(f"could not read {type(x).__name__} as an array: {err}") from err
    dtype = a.dtype if a.dtype.kind == "f" else np.dtype(np.float64)
    if a.dtype.kind not in "fiub":
        raise FilterInputError(f"expected a numeric array or tensor, got {a.dtype} ({type(x).__name__})")
    return a.astype(np.float64, copy=False), False, dtype, None


def _rows(mask: np.ndarray, single: bool) -> str:
    if single:
        return "the state"
    idx = np.flatnonzero(mask)
    shown = ", ".join(str(i) for i in idx[:5]) + (", ..." if idx.size > 5 else "")
    return f"{idx.size} of {mask.size} states (rows {shown})"


def constraint_gains(u: np.ndarray, a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``g_j(u_j) = u_j a_j - |u_j| s_j``: control ``j``'s worst-case contribution to ``<p, f>``.

    This is the per-control term of the closed-form Hamiltonian (:mod:`robustreach.hamiltonian`)
    evaluated at a given ``u`` instead of maximised; broadcasts over leading axes.
    """
    return u * a - np.abs(u) * s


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
    best = constraint_gains(u_star, a, s).sum(-1)
    feasible = best >= c
    u = np.clip(v, lo, hi)
    need = feasible & (constraint_gains(u, a, s).sum(-1) < c)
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
    G = constraint_gains(U, aa[:, None, :], ss[:, None, :]).sum(-1)     # (b, K), non-decreasing
    reached = G >= cc[:, None]
    k = np.maximum(np.argmax(reached, -1), 1)  # first breakpoint that satisfies the constraint (G(0) < c)
    rows = np.arange(len(vv))
    lam0, lam1, g0, g1 = lam[rows, k - 1], lam[rows, k], G[rows, k - 1], G[rows, k]
    frac = np.where(g1 > g0, (cc - g0) / np.where(g1 > g0, g1 - g0, 1.0), 1.0)
    lam_star = lam0 + np.clip(frac, 0.0, 1.0) * (lam1 - lam0)
    sol = _prox(vv, lam_star[:, None], aa, ss, lo, hi)
    # Interpolation is exact up to rounding (a miss of ~1e-16 is accepted); should it ever miss by more,
    # hand back the feasible breakpoint rather than a control that violates the constraint.
    short = constraint_gains(sol, aa, ss).sum(-1) < cc - 1e-9 * (1.0 + np.abs(cc))
    sol = np.where(short[:, None], U[rows, k], sol)
    # G(last breakpoint) = max G >= c in exact arithmetic; if rounding says otherwise, take u*.
    sol = np.where(reached.any(-1)[:, None], sol, u_star[need])
    u[need] = sol
    return u, feasible


class SafetyFilter:
    """Filter a nominal controller with a solved robust value function.

    value: the value function (grid or neural). threshold: added to ``value.level``; the filter acts
    when ``V(x) <= value.level + threshold`` (a small positive threshold leaves a reaction margin).
    mode: ``"switch"`` (least restrictive) or ``"smooth"`` (closest control meeting the class-K rate
    constraint). margin: the class-K function ``gamma`` of the smooth mode, a positive gain
    (``gamma(h) = margin * h``) or a callable on numpy arrays. on_invalid: ``"raise"`` or ``"safe"``:
    what to do with a NaN/inf/out-of-box nominal control (see the module docstring for the cases that
    always raise).
    """

    def __init__(self, value: ValueFunction, threshold: float = 0.0, mode: Literal["switch", "smooth"] = "switch",
                 margin: Margin = 1.0, on_invalid: Literal["raise", "safe"] = "raise") -> None:
        if not isinstance(value, ValueFunction):
            raise TypeError(f"value must be a ValueFunction, got {type(value).__name__}")
        if mode not in ("switch", "smooth"):
            raise ValueError(f"mode must be 'switch' or 'smooth', got {mode!r}")
        if on_invalid not in ("raise", "safe"):
            raise ValueError(f"on_invalid must be 'raise' or 'safe', got {on_invalid!r}")
        if not np.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        if not callable(margin) and not (np.isfinite(margin) and margin > 0):
            raise ValueError(f"margin (the class-K gain) must be a positive number or a callable, got {margin!r}")
        self.value_function = value
        self.threshold = float(threshold)
        self.mode = mode
        self.margin = margin
        self.on_invalid = on_invalid
        dom, box = value.domain, value.controls
        self._n, self._m = dom.dim, box.dim
        self._names = dom.names
        self._u_lo, self._u_hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
        u_slack = _RELATIVE_SLACK * np.maximum(self._u_hi - self._u_lo, 1.0)
        self._u_lo_check, self._u_hi_check = self._u_lo - u_slack, self._u_hi + u_slack
        periodic = np.asarray(dom.periodic, bool)
        lo, hi = _solved_box(value)
        x_slack = _RELATIVE_SLACK * (hi - lo)
        # Periodic dimensions accept any finite number (they are wrapped); +-max keeps inf/NaN out.
        self._x_lo_check = np.where(periodic, -_HUGE, lo - x_slack)
        self._x_hi_check = np.where(periodic, _HUGE, hi + x_slack)
        self._periodic = periodic if periodic.any() else None
        self._periodic_cols = np.flatnonzero(periodic)
        self._x_lo, self._x_width = lo, hi - lo
        self._zeros_m = np.zeros(self._m)
        self._py_state = (self._x_lo_check.tolist(), self._x_hi_check.tolist(), lo.tolist(), (hi - lo).tolist(),
                          periodic.tolist())
        self._py_controls = (self._u_lo_check.tolist(), self._u_hi_check.tolist(), box.lo, box.hi)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(cls, path: str | Path, system: Any = None, **kwargs: Any) -> "SafetyFilter":
        """A filter from a grid ``.npz`` or neural ``.ckpt`` checkpoint.

        system: optional expected system, a name (``"inverted_pendulum"``) or a
        :class:`~robustreach.systems.ControlAffineSystem` (then its dimensions and control box must match
        too); a mismatch raises :class:`CheckpointError` naming both. ``kwargs`` go to the constructor.
        """
        path = Path(path)
        if not path.exists():
            raise CheckpointError(f"no value-function checkpoint at {path}")
        if not path.is_file():
            raise CheckpointError(f"{path} is not a file; expected a grid .npz or a neural .ckpt checkpoint")
        try:
            value = load_value(path)
        except FilterInputError:
            raise
        except ImportError as err:  # not the file's fault: say so rather than blame the checkpoint
            raise ImportError(f"cannot load {path}: the checkpoint loader failed to import ({err}); "
                              "the robustreach installation is incomplete") from err
        except Exception as err:  # noqa: BLE001  (zip, pickle, torch and key errors all mean "unreadable")
            raise CheckpointError(f"{path} is not a readable robustreach value-function checkpoint (truncated, "
                                  f"corrupt or written by something else): {type(err).__name__}: {err}") from err
        if not isinstance(value, ValueFunction):
            raise CheckpointError(f"{path} loaded as {type(value).__name__}, not a robustreach ValueFunction")
        if system is not None:
            check_system(value, system, str(path))
        return cls(value, **kwargs)

    # ------------------------------------------------------------------ input handling
    def _states(self, x: Any) -> tuple[np.ndarray, _Kind]:
        xs, is_torch, dtype, device = _to_numpy(x)
        single = xs.ndim == 1
        if single:
            xs = xs[None]
        if xs.ndim != 2 or xs.shape[1] != self._n:
            raise FilterInputError(f"expected a state of shape ({self._n},) or a batch (B, {self._n}) "
                                   f"({', '.join(self._names)}), got shape {tuple(np.shape(x))}")
        if xs.shape[0] == 1:
            return self._check_one(xs, single), _Kind(is_torch, single, dtype, device)
        # One pass catches NaN, inf and leaving the domain; the slow path below only names the culprit.
        if not ((xs >= self._x_lo_check) & (xs <= self._x_hi_check)).all():
            self._raise_bad_states(xs, single)
        if self._periodic is not None:
            xs = self._wrap(xs)
        return xs, _Kind(is_torch, single, dtype, device)

    def _wrap(self, xs: np.ndarray) -> np.ndarray:
        """Periodic coordinates into ``[lo, hi)``; only copies when some state needs it (usually none)."""
        cols = self._periodic_cols
        p = xs[:, cols]
        lo, width = self._x_lo[cols], self._x_width[cols]
        if ((p >= lo) & (p < lo + width)).all():
            return xs
        xs = xs.copy()
        xs[:, cols] = lo + np.mod(p - lo, width)
        return xs

    def _check_one(self, xs: np.ndarray, single: bool) -> np.ndarray:
        """The same checks and wrapping for one state in plain Python (numpy's per-call cost dominates)."""
        row = xs[0].tolist()
        changed = False
        for d, (v, lo, hi, base, width, periodic) in enumerate(zip(row, *self._py_state)):
            if not lo <= v <= hi:  # False for NaN as well
                self._raise_bad_states(xs, single)
            if periodic and not base <= v < base + width:
                row[d], changed = base + (v - base) % width, True
        return np.array([row]) if changed else xs

    def _raise_bad_states(self, xs: np.ndarray, single: bool) -> None:
        bad = ~np.isfinite(xs)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise FilterInputError(f"NaN or inf in {_rows(bad.any(1), single)} (first: {self._names[c]} = {xs[r, c]}); "
                                   "a non-finite state always raises: there is no safe control for an unknown state")
        out = (xs < self._x_lo_check) | (xs > self._x_hi_check)
        r, c = np.argwhere(out)[0]
        lo, hi = self._x_lo[c], self._x_lo[c] + self._x_width[c]
        raise FilterInputError(f"{_rows(out.any(1), single)}: outside the solved domain (first: {self._names[c]} = "
                               f"{xs[r, c]:.6g} not in [{lo:.6g}, {hi:.6g}]); the value function is unknown there")

    def _nominal(self, u: Any, batch: int, single: bool) -> np.ndarray:
        un = _to_numpy(u)[0]
        if single and un.ndim == 0 and self._m == 1:
            un = un.reshape(1)
        if single:
            if un.shape != (self._m,):
                raise FilterInputError(f"expected a nominal control of shape ({self._m},) for one state, "
                                       f"got {un.shape}")
            return un[None]
        if un.shape == (self._m,):  # one control for every state
            return np.broadcast_to(un, (batch, self._m))
        if un.shape != (batch, self._m):
            raise FilterInputError(f"expected nominal controls of shape ({batch}, {self._m}) (or ({self._m},)) "
                                   f"for {batch} states, got {un.shape}")
        return un

    def _query(self, xs: np.ndarray) -> PointQuery:
        try:
            q = self.value_function.query_np(xs)
        except ValueError as err:  # the value's own refusal (e.g. off its grid): say so in the filter's terms
            raise FilterInputError(f"the value function rejected the state: {err}") from err
        if not np.isfinite(q.value.sum()):  # a scalar sum is the cheapest finiteness test
            raise _corrupt("the value")
        return q

    # ------------------------------------------------------------------ public API
    @property
    def level(self) -> float:
        """The value at which the filter acts: ``value.level + threshold``."""
        return float(self.value_function.level) + self.threshold

    def value(self, x: Any) -> Any:
        """``V(x)``: a float (numpy single), 0-d tensor (torch single), ``(B,)`` array or tensor."""
        xs, kind = self._states(x)
        return kind.out(self._query(xs).value)

    def is_safe(self, x: Any) -> Any:
        """Whether ``V(x) > level`` (the filter would pass any valid nominal control in switch mode)."""
        xs, kind = self._states(x)
        return kind.out(self._query(xs).value > self.level, boolean=True)

    def safe_control(self, x: Any) -> Any:
        """The robust safety controller ``u*(x) = argmax_u min_d <grad V, f>``, ``(m,)`` or ``(B, m)``."""
        xs, kind = self._states(x)
        q = self._query(xs)
        return kind.out(self._u_star(q))

    def filter(self, x: Any, u_nominal: Any) -> tuple[Any, Any]:
        """``(u, intervened)``: the control to apply and whether the filter changed ``u_nominal``."""
        d, kind = self._decide(x, u_nominal)
        return kind.out(d.control), kind.out(d.intervened, boolean=True)

    def decide(self, x: Any, u_nominal: Any) -> FilterDecision:
        """:meth:`filter` plus ``V(x)`` and which nominal controls were invalid (replaced by ``u*``)."""
        d, kind = self._decide(x, u_nominal)
        return FilterDecision(kind.out(d.control), kind.out(d.intervened, boolean=True), kind.out(d.value),
                              kind.out(d.invalid_nominal, boolean=True))

    def _decide(self, x: Any, u_nominal: Any) -> tuple[FilterDecision, _Kind]:
        """The decision as numpy batch arrays, and how to hand it back."""
        xs, kind = self._states(x)
        un = self._nominal(u_nominal, xs.shape[0], kind.single)
        q = self._query(xs)
        if xs.shape[0] == 1 and self.mode == "switch":
            return self._decide_one(q, un, kind)
        a, s, u_star = self._gains_and_u_star(q)
        ok = (un >= self._u_lo_check) & (un <= self._u_hi_check)  # False for NaN too
        invalid = ~ok.all(1)
        if invalid.any():
            if self.on_invalid == "raise":
                self._raise_bad_nominal(un, kind.single)
            un = np.where(invalid[:, None], u_star, un)
        un = np.clip(un, self._u_lo, self._u_hi)  # absorb the float slack admitted above
        h = q.value - self.level
        if self.mode == "switch":
            act = h <= 0
            u = np.where(act[:, None], u_star, un)
        else:
            u, act = self._smooth(q, un, h, a, s)
        return FilterDecision(u, act | invalid, q.value, invalid), kind

    # ------------------------------------------------------------------ internals
    def _decide_one(self, q: PointQuery, un: np.ndarray, kind: _Kind) -> tuple[FilterDecision, _Kind]:
        """Switch mode for one state with Python scalars: the same decision as the batch path, faster
        (``u*`` is computed only when it is applied)."""
        lo_ok, hi_ok, lo, hi = self._py_controls
        row = un[0].tolist()
        invalid = not all(a <= v <= b for v, a, b in zip(row, lo_ok, hi_ok))  # NaN fails too
        if invalid and self.on_invalid == "raise":
            self._raise_bad_nominal(un, kind.single)
        act = invalid or float(q.value[0]) <= self.level
        # A corrupt value function is refused even when the nominal passes (as the batch path does).
        if not act and not np.isfinite(q.gradient.sum() + q.f2.sum() + q.D2.sum()):
            raise _corrupt("the gradient or the control fields")
        u = self._u_star(q) if act else np.array([[min(max(v, a), b) for v, a, b in zip(row, lo, hi)]])
        return FilterDecision(u, np.array([act]), q.value, np.array([invalid])), kind

    def _raise_bad_nominal(self, un: np.ndarray, single: bool) -> None:
        ok = (un >= self._u_lo_check) & (un <= self._u_hi_check)
        r, c = np.argwhere(~ok)[0]
        raise FilterInputError(
            f"nominal control NaN, inf or outside the control box for {_rows(~ok.all(1), single)} "
            f"(first: u[{c}] = {un[r, c]} not in [{self._u_lo[c]}, {self._u_hi[c]}]); "
            "pass on_invalid='safe' to apply the safety control instead")

    def _u_star(self, q: PointQuery) -> np.ndarray:
        return self._gains_and_u_star(q)[2]

    def _gains_and_u_star(self, q: PointQuery) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, s = control_gains(q.gradient, q.f2, q.D2)
        # NaN gains would make u* silently 0 (every comparison is False): refuse them instead.
        if not np.isfinite(a.sum() + s.sum()):
            raise _corrupt("the gradient or the control fields")
        return a, s, optimal_control(a, s, self._u_lo, self._u_hi)

    def _smooth(self, q: PointQuery, un: np.ndarray, h: np.ndarray, a: np.ndarray,
                s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The control-free part of the robust rate, p.f1 - sum |p| D1: the Hamiltonian over the box {0}.
        drift = hamiltonian_value(q.gradient, q.f1, q.f2, q.D1, q.D2, self._zeros_m, self._zeros_m)
        if not np.isfinite(drift.sum()):
            raise _corrupt("the drift fields")
        gamma = self.margin(h) if callable(self.margin) else self.margin * h
        c = -np.asarray(gamma, np.float64) - drift  # need sum_j g_j(u_j) >= c
        u, feasible = closest_feasible_control(un, a, s, c, self._u_lo, self._u_hi)
        return u, np.any(u != un, axis=1) | ~feasible

    def __repr__(self) -> str:
        name = self.value_function.system.get("name")
        return (f"SafetyFilter({type(self.value_function).__name__}, system={name!r}, "
                f"mode={self.mode!r}, level={self.level:g}, on_invalid={self.on_invalid!r})")


def _solved_box(value: ValueFunction) -> tuple[np.ndarray, np.ndarray]:
    """Where the value is known: its domain, narrowed to its grid where it has one (a grid may cover less)."""
    lo, hi = np.asarray(value.domain.lo, np.float64), np.asarray(value.domain.hi, np.float64)
    grid = getattr(value, "grid", None)
    if grid is not None and len(getattr(grid, "lo", ())) == len(lo):
        bounded = ~np.asarray(value.domain.periodic, bool)
        lo = np.where(bounded, np.maximum(lo, np.asarray(grid.lo, np.float64)), lo)
        hi = np.where(bounded, np.minimum(hi, np.asarray(grid.hi, np.float64)), hi)
    return lo, hi


def _corrupt(what: str) -> FilterInputError:
    return FilterInputError(f"{what} of the value function is NaN/inf at a valid state; the checkpoint is corrupt "
                            "or its model overflows there")


def check_system(value: ValueFunction, system: Any, where: str = "the checkpoint") -> None:
    """Raise :class:`CheckpointError` unless ``value`` was solved for ``system`` (a name or a system)."""
    stored = value.system if isinstance(value.system, dict) else {}
    have = stored.get("name")
    want = system if isinstance(system, str) else getattr(system, "name", None)
    if want is None:
        raise TypeError(f"system must be a system name or a ControlAffineSystem, got {type(system).__name__}")
    if have != want:
        raise CheckpointError(f"{where} was solved for system {have!r}, but {want!r} was asked for")
    if isinstance(system, str):
        return
    if (value.domain.dim, value.controls.dim) != (system.state_dim, system.control_dim):
        raise CheckpointError(f"{where} has {value.domain.dim} states and {value.controls.dim} controls; system "
                              f"{want!r} has {system.state_dim} and {system.control_dim}")
    if not (np.allclose(value.controls.lo, system.controls.lo) and np.allclose(value.controls.hi, system.controls.hi)):
        raise CheckpointError(f"{where} was solved for controls in [{value.controls.lo}, {value.controls.hi}], "
                              f"system {want!r} has [{system.controls.lo}, {system.controls.hi}]")


__all__ = ["SafetyFilter", "FilterDecision", "FilterInputError", "CheckpointError", "closest_feasible_control",
           "constraint_gains", "check_system"]
