"""The safety filter a robot runs: least-restrictive switching or a smooth minimal correction.

A :class:`SafetyFilter` wraps a solved :class:`~robustreach.value.ValueFunction` (any solver) and
answers three questions about one state ``(n,)`` or a batch ``(B, n)``, numpy or torch, returning the
same kind it was given: ``value(x)``, ``safe_control(x)`` (the robust ``u*``) and
``filter(x, u_nominal) -> (u, intervened)``.

Modes (``h(x) = V(x) - threshold``, ``threshold = value.level + SafetyFilter.threshold``):

- ``switch`` (least restrictive): ``u = u_nominal`` while ``h > 0``, else ``u = u*``.
- ``smooth``: the control closest to ``u_nominal`` whose worst-case rate of the value is no worse than
  a class-K margin, ``min_d <grad V, f1 + d1 + (f2 + d2) u> >= -gamma(h)``, solved exactly by
  :func:`~robustreach.projection.closest_feasible_control`; ``u*`` where no control meets it.

Fail-safe rules: the nominal control is passed only when ``V(x)`` is a finite number above the level.
A NaN value gives ``u*`` and the flag. A NaN gradient or field raises (there is no safe control to give).
Inputs are checked by :class:`~robustreach.filter.inputs.InputChecker`: bad states always raise, except
that ``outside="safe"`` moves a finite state beyond the solved box to the nearest solved state, applies
``u*`` there and flags it; ``on_invalid="safe"`` replaces a NaN/inf/out-of-box nominal control by ``u*``.
"""
from __future__ import annotations

import math
from numbers import Real
from pathlib import Path
from typing import Any, Callable, Literal, NamedTuple, Union

import numpy as np

from ..checkpoints import CheckpointError, check_system, load_value
from ..hamiltonian import control_gains, drift_term, optimal_control
from ..projection import closest_feasible_control
from ..value import PointQuery, ValueFunction
from .inputs import FilterInputError, InputChecker, InputKind

DISCRETE_FORMAT = "robustreach-discrete-grid-v1"  # a sample-and-hold grid value (not imported here: torch)
Margin = Union[float, Callable[[np.ndarray], np.ndarray]]


def held_dt(value: Any) -> float | None:
    """The hold a value was solved for: a discrete-time grid value's ``dt``, or a neural fit of the discrete-time
    recursion (``ValueTrainingConfig.hold``, recorded as ``info["sample_and_hold"]``); None: continuous time."""
    if getattr(value, "format", None) == DISCRETE_FORMAT:
        return float(value.dt)
    held = (getattr(value, "info", None) or {}).get("sample_and_hold") if type(value).__name__ == "NeuralValue" else None
    return float(held["dt"]) if held else None


class FilterDecision(NamedTuple):
    """The full answer of :meth:`SafetyFilter.decide` (same kind as the input state).

    control: the control to apply; intervened: the filter changed the nominal control (or replaced an
    invalid one, or the state was outside the solved box); value: ``V(x)`` (at the nearest solved state
    when outside); invalid_nominal: the nominal control was NaN/inf/outside the box and ``u*`` was used
    instead (only with ``on_invalid="safe"``); outside: the state was beyond the solved box (only with
    ``outside="safe"``).
    """

    control: Any
    intervened: Any
    value: Any
    invalid_nominal: Any
    outside: Any


def _number(name: str, value: Any, positive: bool = False) -> float:
    """A finite real setting, or a ``ValueError``/``TypeError`` that names the argument."""
    if isinstance(value, bool) or not isinstance(value, (Real, np.number)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name} must be a finite{' positive' if positive else ''} number, got {value!r}")
    return v


def _corrupt(what: str) -> FilterInputError:
    return FilterInputError(f"{what} of the value function is NaN/inf at a valid state; the checkpoint is corrupt "
                            "or its model overflows there")


class SafetyFilter:
    """Filter a nominal controller with a solved robust value function.

    value: the value function. threshold: added to ``value.level``; the filter acts when
    ``V(x) <= value.level + threshold`` (a small positive threshold leaves a reaction margin).
    mode: ``"switch"`` (least restrictive) or ``"smooth"``. margin: the smooth mode's class-K function
    ``gamma``, a positive gain (``gamma(h) = margin * h``) or a callable on numpy arrays. on_invalid:
    ``"raise"`` or ``"safe"`` for a NaN/inf/out-of-box nominal control. outside: ``"raise"`` or ``"safe"``
    for a finite state beyond the solved box (see the module docstring).
    """

    def __init__(self, value: ValueFunction, threshold: float = 0.0, mode: Literal["switch", "smooth"] = "switch",
                 margin: Margin = 1.0, on_invalid: Literal["raise", "safe"] = "raise",
                 outside: Literal["raise", "safe"] = "raise") -> None:
        if not isinstance(value, ValueFunction):
            raise TypeError(f"value must be a ValueFunction, got {type(value).__name__}")
        if mode not in ("switch", "smooth"):
            raise ValueError(f"mode must be 'switch' or 'smooth', got {mode!r}")
        self.threshold = _number("threshold", threshold)
        self.margin = margin if callable(margin) else _number("margin (the class-K gain)", margin, positive=True)
        self.value_function, self.mode = value, mode
        self.inputs = InputChecker(value, outside, on_invalid)
        self.on_invalid, self.outside = on_invalid, outside
        _number("the value function's level", value.level)

    @classmethod
    def from_checkpoint(cls, path: str | Path, system: Any = None, **kwargs: Any) -> "SafetyFilter":
        """A filter from any value-function checkpoint (:func:`robustreach.checkpoints.load_value`).

        system: optional expected system, a name (``"inverted_pendulum"``) or a
        :class:`~robustreach.systems.ControlAffineSystem` (then its dimensions and control box must match
        too); a mismatch raises :class:`CheckpointError` naming both. ``kwargs`` go to the constructor.
        """
        value = load_value(path)
        if system is not None:
            check_system(value, system, str(path))
        hold = held_dt(value)
        if hold is not None:
            import warnings
            warnings.warn(f"{path} is a discrete-time value (holds of {hold:g} s); this continuous-time filter "
                          "does not check held steps. robustreach.filter.load_filter gives it the DiscreteSafetyFilter "
                          "its guarantee is stated for", stacklevel=2)
        return cls(value, **kwargs)

    # ------------------------------------------------------------------ public API
    @property
    def level(self) -> float:
        """The value at which the filter acts: ``value.level + threshold``."""
        return float(self.value_function.level) + self.threshold

    def value(self, x: Any) -> Any:
        """``V(x)``: a float (numpy single), 0-d tensor (torch single), ``(B,)`` array or tensor."""
        xs, kind, _ = self.inputs.states(x)
        return kind.out(self._query(xs).value)

    def is_safe(self, x: Any) -> Any:
        """Whether ``V(x) > level`` (the filter would pass any valid nominal control in switch mode)."""
        xs, kind, beyond = self.inputs.states(x)
        safe = self._query(xs).value > self.level  # False for NaN
        return kind.out(safe if beyond is None else safe & ~beyond, boolean=True)

    def safe_control(self, x: Any) -> Any:
        """The robust safety controller ``u*(x) = argmax_u min_d <grad V, f>``, ``(m,)`` or ``(B, m)``."""
        xs, kind, _ = self.inputs.states(x)
        return kind.out(self._gains_and_u_star(self._query(xs))[2])

    def filter(self, x: Any, u_nominal: Any) -> tuple[Any, Any]:
        """``(u, intervened)``: the control to apply and whether the filter changed ``u_nominal``."""
        d, kind = self._decide(x, u_nominal)
        return kind.out(d.control), kind.out(d.intervened, boolean=True)

    def decide(self, x: Any, u_nominal: Any) -> FilterDecision:
        """:meth:`filter` plus ``V(x)``, which nominal controls were invalid and which states were outside."""
        d, kind = self._decide(x, u_nominal)
        return FilterDecision(kind.out(d.control), kind.out(d.intervened, boolean=True), kind.out(d.value),
                              kind.out(d.invalid_nominal, boolean=True), kind.out(d.outside, boolean=True))

    # ------------------------------------------------------------------ the decision (one path, any batch)
    def _decide(self, x: Any, u_nominal: Any) -> tuple[FilterDecision, InputKind]:
        xs, kind, beyond = self.inputs.states(x)
        un = self.inputs.nominal(u_nominal, xs.shape[0], kind.single)
        q = self._query(xs)
        a, s, u_star = self._gains_and_u_star(q)
        invalid = self.inputs.invalid_nominal(un, kind.single)
        if invalid.any():
            un = np.where(invalid[:, None], u_star, un)
        un = np.minimum(np.maximum(un, self.inputs.u_lo), self.inputs.u_hi)  # absorb the admitted float slack
        h = q.value - self.level
        forced = invalid | ~np.isfinite(h)  # a NaN value never passes the nominal control
        if beyond is not None:
            forced |= beyond
        else:
            beyond = np.zeros_like(invalid)
        if self.mode == "switch":
            act = forced | ~(h > 0)
            u = np.where(act[:, None], u_star, un)
        else:
            u, act = self._smooth(q, un, h, a, s)
            u = np.where(forced[:, None], u_star, u)
            act |= forced
        return FilterDecision(u, act, q.value, invalid, beyond), kind

    def _query(self, xs: np.ndarray) -> PointQuery:
        try:
            return self.value_function.query_np(xs)
        except ValueError as err:  # the value's own refusal (e.g. off its grid): say so in the filter's terms
            raise FilterInputError(f"the value function rejected the state: {err}") from err

    def _gains_and_u_star(self, q: PointQuery) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, s = control_gains(q.gradient, q.f2, q.D2)
        # NaN gains would make u* silently 0 (every comparison is False): refuse them instead.
        if not np.isfinite(a.sum() + s.sum()):
            raise _corrupt("the gradient or the control fields")
        return a, s, optimal_control(a, s, self.inputs.u_lo, self.inputs.u_hi)

    def _smooth(self, q: PointQuery, un: np.ndarray, h: np.ndarray, a: np.ndarray,
                s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        drift = drift_term(q.gradient, q.f1, q.D1)
        if not np.isfinite(drift.sum()):
            raise _corrupt("the drift fields")
        hh = np.where(np.isfinite(h), h, 0.0)  # a NaN value is forced to u* by the caller
        gamma = self.margin(hh) if callable(self.margin) else self.margin * hh
        c = -np.asarray(gamma, np.float64) - drift  # need sum_j g_j(u_j) >= c
        u, feasible = closest_feasible_control(un, a, s, c, self.inputs.u_lo, self.inputs.u_hi)
        return u, np.any(u != un, axis=1) | ~feasible

    def __repr__(self) -> str:
        name = self.value_function.system.get("name")
        return (f"SafetyFilter({type(self.value_function).__name__}, system={name!r}, mode={self.mode!r}, "
                f"level={self.level:g}, on_invalid={self.on_invalid!r}, outside={self.outside!r})")


__all__ = ["SafetyFilter", "FilterDecision", "FilterInputError", "CheckpointError"]
