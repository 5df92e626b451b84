"""Declared systems: a robot described in YAML (states, controls, failure set) with no code.

The dynamics of a declared system are unknown by definition: only learned bounds apply, and asking for
``f1``/``f2`` (e.g. ``truth`` bounds) raises :class:`UnknownDynamicsError`. Rows declared with
``derivative_of`` are known kinematics (``d x / dt = xdot``), exact and without uncertainty.

Example (a cart-pole)::

    states:                          # the state vector, in order
      - {name: x,        lo: -1.0, hi: 1.0}
      - {name: theta,    lo: -0.3, hi: 0.3}
      - {name: xdot,     lo: -6.0, hi: 6.0, derivative_of: x}
      - {name: thetadot, lo: -8.0, hi: 8.0, derivative_of: theta}
    controls: {names: [force], lo: [-3.0], hi: [3.0]}
    keep_in:                         # failure = leaving any of these; l(x) = min of the margins
      - {state: theta, abs_le: 0.2}  # also le: c (x <= c), ge: c (x >= c); several in one entry
      - {state: x, abs_le: 0.9}
    keep_out:                        # failure = entering any of these
      - {states: [x, theta], center: [0.5, 0.0], radius: 0.1}

A state may be ``periodic: true`` (wrapped into ``[lo, hi)``). ``keep_in`` also takes a ball (stay
within ``radius`` of ``center``) and a chain of hinged links whose tip must stay high,
``{chain: [theta1, theta2], lengths: [0.6, 0.6], height_ge: 1.0}`` (``sum_k L_k cos(theta_1 + ... +
theta_k) >= c``, 0 = upright; MuJoCo's double pendulum's termination). ``name:`` optionally names the system (default ``declared``).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Mapping

from ..errors import ConfigError, UserError
from .base import ControlBox, FailureSetSystem, StateDomain
from .failure import Ball, Bound, ChainHeight, Margin

if TYPE_CHECKING:
    from torch import Tensor

DECLARATION_KEYS = ("name", "states", "controls", "keep_in", "keep_out")
_STATE_KEYS = {"name", "lo", "hi", "periodic", "derivative_of"}
_BOUND_KINDS = ("abs_le", "le", "ge")


class UnknownDynamicsError(UserError, ValueError):
    """A declared system's dynamics were asked for (they are unknown: learn them)."""


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _numbers(value: Any, where: str) -> list[float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where} must be a list of numbers, got {value!r}")
    return [_number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _mapping(value: Any, where: str, allowed: set[str]) -> Mapping:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where} must be a mapping, got {value!r}")
    unknown = set(value) - allowed
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    return value


class _Parser:
    """Validates a declaration and produces its normalised form plus the pieces the system needs."""

    def __init__(self, declaration: Any) -> None:
        decl = _mapping(declaration, "system declaration", set(DECLARATION_KEYS))
        self.name = str(decl.get("name") or "declared")
        self.states = self._states(decl.get("states"))
        self.names = [s["name"] for s in self.states]
        self.controls = self._controls(decl.get("controls"))
        self.keep_in = [m for i, e in enumerate(self._list(decl, "keep_in")) for m in self._keep_in(e, i)]
        self.keep_out = [self._ball(e, f"keep_out[{i}]", keep_out=True) for i, e in enumerate(self._list(decl, "keep_out"))]
        if not self.keep_in and not self.keep_out:
            raise ConfigError("system declaration has no failure set: add keep_in and/or keep_out entries")

    @staticmethod
    def _list(decl: Mapping, key: str) -> list:
        value = decl.get(key) or []
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"system declaration: {key} must be a list of entries, got {value!r}")
        return list(value)

    def _states(self, states: Any) -> list[dict]:
        if not isinstance(states, (list, tuple)) or not states:
            raise ConfigError(f"system declaration: states must be a non-empty list of {{name, lo, hi}}, got {states!r}")
        out: list[dict] = []
        for i, s in enumerate(states):
            s = _mapping(s, f"states[{i}]", _STATE_KEYS)
            if "name" not in s or not isinstance(s["name"], str) or not s["name"]:
                raise ConfigError(f"states[{i}] needs a name")
            name = s["name"]
            where = f"state {name!r}"
            if any(o["name"] == name for o in out):
                raise ConfigError(f"{where} is declared twice")
            for key in ("lo", "hi"):
                if key not in s:
                    raise ConfigError(f"{where} needs {key}")
            lo, hi = _number(s["lo"], f"{where} lo"), _number(s["hi"], f"{where} hi")
            if not lo < hi:
                raise ConfigError(f"{where}: lo must be below hi, got lo={lo:g} >= hi={hi:g}")
            if not isinstance(s.get("periodic", False), bool):
                raise ConfigError(f"{where}: periodic must be true or false, got {s['periodic']!r}")
            out.append({"name": name, "lo": lo, "hi": hi, "periodic": s.get("periodic", False),
                        "derivative_of": s.get("derivative_of")})
        names = [s["name"] for s in out]
        claimed: dict[str, str] = {}
        for s in out:
            target = s["derivative_of"]
            if target is None:
                continue
            if target not in names:
                raise ConfigError(f"state {s['name']!r}: derivative_of names unknown state {target!r}; "
                                  f"states are {names}")
            if target == s["name"]:
                raise ConfigError(f"state {s['name']!r} cannot be the derivative of itself")
            if target in claimed:
                raise ConfigError(f"state {target!r} has two derivatives declared ({claimed[target]!r} and {s['name']!r})")
            claimed[target] = s["name"]
        return out

    def _controls(self, controls: Any) -> dict:
        c = _mapping(controls, "controls", {"names", "lo", "hi"})
        for key in ("lo", "hi"):
            if key not in c:
                raise ConfigError(f"controls need {key} (a list, one entry per control)")
        lo, hi = _numbers(c["lo"], "controls lo"), _numbers(c["hi"], "controls hi")
        names = c.get("names") or [f"u{j}" for j in range(len(lo))]
        if isinstance(names, str):
            names = [names]
        if not len(names) == len(lo) == len(hi):
            raise ConfigError(f"controls: names {list(names)}, lo {lo} and hi {hi} must have one entry per control")
        for j, (a, b) in enumerate(zip(lo, hi)):
            if not a < b:
                raise ConfigError(f"control {names[j]!r}: lo must be below hi, got lo={a:g} >= hi={b:g}")
            if not a <= 0.0 <= b:
                raise ConfigError(f"control {names[j]!r}: the box [{a:g}, {b:g}] must contain 0")
        return {"names": [str(n) for n in names], "lo": lo, "hi": hi}

    def _index(self, name: Any, where: str) -> int:
        if name not in self.names:
            raise ConfigError(f"{where} names unknown state {name!r}; states are {self.names}")
        return self.names.index(name)

    def _keep_in(self, entry: Any, i: int) -> list[Margin]:
        where = f"keep_in[{i}]"
        if isinstance(entry, Mapping) and "states" in entry:
            return [self._ball(entry, where, keep_out=False)]
        if isinstance(entry, Mapping) and "chain" in entry:
            return [self._chain(entry, where)]
        e = _mapping(entry, where, {"state", *_BOUND_KINDS})
        if "state" not in e:
            raise ConfigError(f"{where} needs state: (one bound), states: (a ball) or chain: (a chain's tip height)")
        index = self._index(e["state"], where)
        kinds = [k for k in _BOUND_KINDS if k in e]
        if not kinds:
            raise ConfigError(f"{where} on {e['state']!r} needs one of {', '.join(_BOUND_KINDS)}")
        return [Bound(index, k, _number(e[k], f"{where} {k}")) for k in kinds]

    def _chain(self, entry: Any, where: str) -> ChainHeight:
        e = _mapping(entry, where, {"chain", "lengths", "height_ge"})
        for key in ("lengths", "height_ge"):
            if key not in e:
                raise ConfigError(f"{where} needs {key} (a chain: chain, lengths, height_ge)")
        names = [e["chain"]] if isinstance(e["chain"], str) else list(e["chain"])
        indices = tuple(self._index(n, where) for n in names)
        lengths = _numbers(e["lengths"], f"{where} lengths")
        if len(lengths) != len(indices) or not all(v > 0 for v in lengths):
            raise ConfigError(f"{where}: lengths {lengths} must be positive, one per hinge angle {names}")
        return ChainHeight(indices, tuple(lengths), _number(e["height_ge"], f"{where} height_ge"))

    def _ball(self, entry: Any, where: str, keep_out: bool) -> Ball:
        e = _mapping(entry, where, {"states", "center", "radius"})
        for key in ("states", "center", "radius"):
            if key not in e:
                raise ConfigError(f"{where} needs {key} (a ball: states, center, radius)")
        names = [e["states"]] if isinstance(e["states"], str) else list(e["states"])
        indices = tuple(self._index(n, where) for n in names)
        center = _numbers(e["center"], f"{where} center")
        if len(center) != len(indices):
            raise ConfigError(f"{where}: center {center} must have one entry per state {names}")
        radius = _number(e["radius"], f"{where} radius")
        if not radius > 0:
            raise ConfigError(f"{where}: radius must be positive, got {radius:g}")
        return Ball(indices, tuple(center), radius, keep_out)


class DeclaredSystem(FailureSetSystem):
    """A system from a declaration (see the module docstring); its dynamics are unknown.

    :meth:`describe` carries the normalised declaration, so checkpoints rebuild it with no user code
    (``make_system(desc["name"], **desc["params"])``).
    """

    known_dynamics = False

    def __init__(self, declaration: Mapping) -> None:
        p = _Parser(declaration)
        self.name = p.name
        self.domain = StateDomain(tuple(s["lo"] for s in p.states), tuple(s["hi"] for s in p.states),
                                  tuple(s["periodic"] for s in p.states), tuple(p.names))
        self.controls = ControlBox(tuple(p.controls["lo"]), tuple(p.controls["hi"]))
        self.control_names = tuple(p.controls["names"])
        self.failure_set = self.keep_set(p.keep_in, p.keep_out)
        self._kinematic = {p.names.index(s["derivative_of"]): i for i, s in enumerate(p.states)
                           if s["derivative_of"] is not None}
        self.declaration = {"name": p.name, "states": p.states, "controls": p.controls,
                            **self.failure_set.spec(p.names)}

    def kinematic_rows(self) -> dict[int, int]:
        """``{i: j}``: ``xdot_i = x_j`` exactly (from ``derivative_of``)."""
        return dict(self._kinematic)

    def _unknown(self) -> UnknownDynamicsError:
        return UnknownDynamicsError(
            f"system {self.name!r} is declared: its dynamics are unknown; learn them (bounds ours, mean, "
            "conformal or partial), 'truth' needs a system with known dynamics")

    def f1(self, x: Tensor) -> Tensor:
        raise self._unknown()

    def f2(self, x: Tensor) -> Tensor:
        raise self._unknown()

    def params(self) -> dict:
        return {"declaration": self.declaration}

    def __repr__(self) -> str:
        return f"DeclaredSystem({self.name!r}, states={list(self.domain.names)}, controls={list(self.control_names)})"


__all__ = ["DeclaredSystem", "UnknownDynamicsError", "DECLARATION_KEYS"]
