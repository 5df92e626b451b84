"""The sample-and-hold safety filter: look one held step ahead on the worst-case box of next states.

A :class:`DiscreteSafetyFilter` wraps a grid value with a hold ``dt`` (a
:class:`~robustreach.grid.discrete_value.DiscreteGridValue`, or a continuous-time
:class:`~robustreach.grid.value.GridValue` with ``dt=`` for a one-step look-ahead on it), or a neural value
with ``dt=`` where no grid can go (:mod:`.neural_held`: the worst next value is then estimated by the
gradient-sign adversary, not enclosed in a box; what holds is what its level was certified for). At a state
``x`` it computes, for the nominal control held for ``dt``, a box holding every next state of the
value's tabulated uncertain model (any uncertainty inside its bounds, varying in time during the hold),
and the lowest value ``W`` over that box (``W`` at most the interpolated ``V`` anywhere in it):

- ``W(x, u_nominal) > level``: the nominal control is applied (every next state is inside ``{V > level}``);
- otherwise the candidate control with the highest ``W`` is applied (``intervened``); ``certified``
  says whether even that one keeps every next state inside;
- reserves (opt-in, ``reserves=True``): where no candidate is certified on ``V_K`` and the value stores
  earlier snapshots ``V_k`` (solved with ``save_every``), the candidate with the highest worst-case next
  value on the longest shorter horizon that certifies one is applied instead (``horizon`` says which:
  ``K dt`` when certified on ``V_K``, ``k dt`` on a reserve, 0 when none). A finite horizon's set is not
  invariant; the reserves keep a certified hold, for fewer holds, where the ``V_K`` check alone gives
  only its best effort. Measured on the cart-pole study (same 200 starts and seeds a row): no change for
  ours or mean dynamics, 107 against 103 failing calibrated episodes; hence off by default.

``level = value.level + threshold``. Inputs are checked by :class:`~robustreach.filter.inputs.InputChecker`
exactly as in :class:`~robustreach.filter.SafetyFilter`: bad states always raise; ``outside="safe"``
moves a finite state beyond the solved box to the nearest solved state and applies the best control
there (flagged); ``on_invalid="safe"`` replaces a NaN/inf/out-of-box nominal control by the best control.
Answers come back in the input's kind (numpy or torch, one state or a batch).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from ..checkpoints import check_system, load_value
from ..grid.discrete_boxes import candidate_controls
from ..grid.discrete_value import DiscreteGridValue, HeldStep
from ..grid.value import GridValue
from .inputs import InputChecker, InputKind


def _is_neural(value: Any) -> bool:
    """Whether ``value`` is a NeuralValue (imported only then: a grid filter never loads the neural code)."""
    if type(value).__name__ != "NeuralValue":
        return False
    from ..neural.value import NeuralValue
    return isinstance(value, NeuralValue)


def _number(name: str, value: Any, positive: bool = False) -> float:
    """A finite real setting, or an error that names the argument."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not np.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name} must be a finite{' positive' if positive else ''} number, got {value!r}")
    return v


class DiscreteDecision(NamedTuple):
    """The full answer of :meth:`DiscreteSafetyFilter.decide` (same kind as the input state).

    control: applied; intervened: the nominal control was not applied; value: ``V(x)``; next_value: the
    worst-case next value of the applied control; certified: ``next_value > level`` (every next state of
    the model stays in the set); invalid_nominal, outside: as in :class:`~robustreach.filter.FilterDecision`.
    horizon: the time-to-go of the value whose set the applied control's worst-case next box stays in
    (``V_K``'s horizon, inf for a converged value, when certified; a reserve's when only that certifies;
    0 when none; module docstring).
    """

    control: Any
    intervened: Any
    value: Any
    next_value: Any
    certified: Any
    invalid_nominal: Any
    outside: Any
    horizon: Any


class DiscreteSafetyFilter:
    """Filter a nominal controller whose actions are held for ``dt``, with a grid value.

    value: a :class:`DiscreteGridValue` (its own ``dt``, candidates and box settings), or a
    :class:`GridValue` plus ``dt`` (then ``candidates`` default to each control's bounds and 0, and
    ``substeps``/``interpolation``/``edges`` to 4/``separable``/``conservative``), or a
    :class:`~robustreach.neural.value.NeuralValue` plus ``dt`` (where no grid can go: the look-ahead of
    :class:`~robustreach.filter.neural_held.NeuralHeldStep`, an estimate of the worst next value; candidates
    default to 9 a control; ``model``: the uncertain model to step, default the checkpoint's). threshold: added to
    ``value.level``. outside, on_invalid: ``"raise"`` or ``"safe"`` (module docstring). reserves: fall back
    to the value's stored shorter-horizon snapshots where ``V_K`` certifies no candidate (module docstring).
    """

    def __init__(self, value: GridValue, threshold: float = 0.0, outside: Literal["raise", "safe"] = "raise",
                 on_invalid: Literal["raise", "safe"] = "raise", dt: float | None = None,
                 candidates: Any = None, substeps: int | None = None, interpolation: str | None = None,
                 edges: str | None = None, reserves: bool = False, model: Any = None) -> None:
        self.reserves: list = []
        if model is not None and not _is_neural(value):
            raise ValueError("model= is for a NeuralValue; a grid value steps the fields it tabulates")
        if isinstance(value, DiscreteGridValue):
            if any(a is not None for a in (dt, candidates, substeps, interpolation, edges)):
                raise ValueError("a DiscreteGridValue carries its own dt, candidates and box settings; "
                                 "its guarantee holds for those only")
            self.step = value.held_step()
            self.reserves = value.reserve_steps() if reserves else []
        elif isinstance(value, GridValue):
            if dt is None:
                raise ValueError("a continuous-time GridValue needs dt= (the hold) for a one-step look-ahead")
            cand = candidates if candidates is not None else candidate_controls(value.controls, 3).numpy()
            self.step = HeldStep(value, _number("dt", dt, positive=True), np.asarray(cand, np.float64),
                                 substeps or 4, interpolation or "separable", edges or "conservative")
        elif _is_neural(value):
            if dt is None or interpolation is not None or edges is not None or reserves:
                raise ValueError("a NeuralValue needs dt= (the hold) and takes no interpolation, edges or reserves")
            from .neural_held import NeuralHeldStep
            cand = candidates if candidates is not None else candidate_controls(value.controls, 9).numpy()
            self.step = NeuralHeldStep(value, _number("dt", dt, positive=True), cand, substeps or 4, model)
        else:
            raise TypeError(f"value must be a GridValue, DiscreteGridValue or NeuralValue, got {type(value).__name__}")
        self.value_function, self.threshold = value, _number("threshold", threshold)
        self.inputs = InputChecker(value, outside, on_invalid)
        self.outside, self.on_invalid = outside, on_invalid
        _number("the value function's level", value.level)

    @classmethod
    def from_checkpoint(cls, path: str | Path, system: Any = None, **kwargs: Any) -> "DiscreteSafetyFilter":
        """A filter from a grid checkpoint (:func:`robustreach.checkpoints.load_value`); ``system`` as in
        :meth:`robustreach.filter.SafetyFilter.from_checkpoint`; ``kwargs`` go to the constructor."""
        value = load_value(path)
        if system is not None:
            check_system(value, system, str(path))
        return cls(value, **kwargs)

    @property
    def dt(self) -> float:
        return self.step.dt

    @property
    def level(self) -> float:
        """Next states must stay above this: ``value.level + threshold``."""
        return float(self.value_function.level) + self.threshold

    def value(self, x: Any) -> Any:
        """``V(x)``: a float (numpy single), 0-d tensor (torch single), ``(B,)`` array or tensor."""
        xs, kind, _ = self.inputs.states(x)
        return kind.out(np.atleast_1d(self.value_function.value_np(xs)))

    def safe_control(self, x: Any) -> Any:
        """The candidate control with the highest worst-case next value, ``(m,)`` or ``(B, m)``."""
        xs, kind, _ = self.inputs.states(x)
        return kind.out(self.step.best(xs)[0])

    def next_value(self, x: Any, u: Any) -> Any:
        """The worst-case next value of ``u`` held for ``dt`` from ``x`` (``u`` clamped into the box)."""
        xs, kind, _ = self.inputs.states(x)
        un = self.inputs.nominal(u, xs.shape[0], kind.single)
        un = np.minimum(np.maximum(un, self.inputs.u_lo), self.inputs.u_hi)
        return kind.out(self.step.worst_next(xs, un))

    def filter(self, x: Any, u_nominal: Any) -> tuple[Any, Any]:
        """``(u, intervened)``: the control to apply and whether the filter changed ``u_nominal``."""
        d, kind = self._decide(x, u_nominal)
        return kind.out(d.control), kind.out(d.intervened, boolean=True)

    def decide(self, x: Any, u_nominal: Any) -> DiscreteDecision:
        """:meth:`filter` plus ``V(x)``, the worst-case next value, whether it is certified, invalid nominal
        controls and states that were outside."""
        d, kind = self._decide(x, u_nominal)
        return DiscreteDecision(kind.out(d.control), kind.out(d.intervened, boolean=True), kind.out(d.value),
                                kind.out(d.next_value), kind.out(d.certified, boolean=True),
                                kind.out(d.invalid_nominal, boolean=True), kind.out(d.outside, boolean=True),
                                kind.out(d.horizon))

    def _decide(self, x: Any, u_nominal: Any) -> tuple[DiscreteDecision, InputKind]:
        xs, kind, beyond = self.inputs.states(x)
        B = xs.shape[0]
        un = self.inputs.nominal(u_nominal, B, kind.single)
        invalid = self.inputs.invalid_nominal(un, kind.single)
        un = np.where(invalid[:, None], 0.0, un)  # only to compute; an invalid nominal is never applied
        un = np.minimum(np.maximum(un, self.inputs.u_lo), self.inputs.u_hi)  # absorb the admitted float slack
        beyond = np.zeros(B, bool) if beyond is None else beyond
        v = np.atleast_1d(self.value_function.value_np(xs)).astype(np.float64)
        nxt = self.step.worst_next(xs, un)
        passes = (nxt > self.level) & ~invalid & ~beyond  # False for NaN
        u = np.array(un, dtype=np.float64)
        if not passes.all():
            rows = np.flatnonzero(~passes)
            u_best, best = self.step.best(xs[rows])
            u[rows], nxt[rows] = u_best, best
        certified = nxt > self.level
        main = self.value_function.horizon
        horizon = np.where(certified, np.inf if main is None else float(main), 0.0)
        for t, step in self.reserves:  # longest first; only rows that nothing has certified yet
            rows = np.flatnonzero(horizon == 0.0)
            if not len(rows):
                break
            u_r, best_r = step.best(xs[rows])
            ok = best_r > self.level
            u[rows[ok]], horizon[rows[ok]] = u_r[ok], t
        return DiscreteDecision(u, ~passes, v, nxt, certified, invalid, beyond, horizon), kind

    def __repr__(self) -> str:
        name = self.value_function.system.get("name")
        return (f"DiscreteSafetyFilter({type(self.value_function).__name__}, system={name!r}, dt={self.dt:g}, "
                f"level={self.level:g}, outside={self.outside!r}, on_invalid={self.on_invalid!r})")


__all__ = ["DiscreteSafetyFilter", "DiscreteDecision"]
