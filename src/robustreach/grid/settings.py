"""The grid solver's settings: one immutable object holding every scheme choice.

The fields are names (a YAML config or a command line can set them); :attr:`SolverSettings.schemes`
resolves them once into the functions the solver calls, as hj_reachability's settings hold callables.
This module imports no torch, so a command line can describe the settings without loading the solver.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Callable, Literal, NamedTuple, Optional, Union

Upwind = Literal["first_order", "eno2", "eno3", "weno3", "weno5"]
Integrator = Literal["tvd_rk1", "tvd_rk2", "tvd_rk3"]
Accuracy = Literal["low", "medium", "high", "very_high"]
CompileFlag = Union[bool, Literal["auto", "fused"]]

LATE_SHARE = 0.2  # a fixed-horizon solve reports how much its safe set changed over this last share


def late_set_change(before: Any, after: Any) -> float:
    """The share of the safe set ``before`` (a boolean array or tensor of nodes) that differs in ``after``:
    the settling figure a fixed-horizon solve reports (near 0: the horizon was long enough)."""
    return float((before != after).sum()) / max(int(before.sum()), 1)


UPWIND_NAMES = ("first_order", "eno2", "eno3", "weno3", "weno5")
INTEGRATOR_NAMES = ("tvd_rk1", "tvd_rk2", "tvd_rk3")
DISSIPATION_NAMES = ("node", "local", "global")
BOUNDARY_NAMES = ("linear", "away", "constant")
EDGE_NAMES = ("conservative", "extrapolate")
FORMULATION_NAMES = ("tube", "vi")
DTYPE_NAMES = ("float32", "float64")

# Accuracy presets named as hj_reachability's ``SolverSettings.with_accuracy``.
PRESETS: dict[str, dict[str, str]] = {
    "low": {"upwind": "first_order", "integrator": "tvd_rk1"},
    "medium": {"upwind": "eno2", "integrator": "tvd_rk2"},
    "high": {"upwind": "weno3", "integrator": "tvd_rk3"},
    "very_high": {"upwind": "weno5", "integrator": "tvd_rk3"},
}
DEFAULT_ACCURACY = "very_high"


class Schemes(NamedTuple):
    """The settings' names resolved to what the solver calls (built once per settings object)."""

    upwind: Any                       # derivatives.UpwindScheme: offsets, ghost width, formula
    weights: tuple[float, ...]        # Shu-Osher stage weights of the TVD Runge-Kutta integrator
    dissipation: Callable[..., Any]   # (magnitude, shape, periodic) -> alpha
    upwind_name: str
    integrator_name: str


@dataclass(frozen=True)
class SolverSettings:
    """Scheme names and numerical parameters of :func:`robustreach.grid.solve_brt`.

    Args:
        accuracy: the preset (``low | medium | high | very_high``, as hj_reachability's
            ``with_accuracy``) that picks ``upwind`` and ``integrator`` where those are not given; unset
            means ``very_high``. An explicit ``upwind`` or ``integrator`` always wins over the preset
            (``preset("low", upwind="weno5")`` is WENO5 with RK1): a preset never overrides a choice.
        upwind: ``first_order | eno2 | eno3 | weno3 | weno5`` (unset: from ``accuracy``).
        integrator: ``tvd_rk1 | tvd_rk2 | tvd_rk3`` (unset: from ``accuracy``).
        dissipation: Lax-Friedrichs coefficients (:mod:`robustreach.grid.dissipation`): ``node`` (the
            default; per node, as hj_reachability), ``local`` (max over each axis' neighbours) or
            ``global`` (max over the grid; the default before, the most dissipative).
        cfl: fraction of the stable time step.
        tolerance: convergence threshold on ``max |V_new - V_old| / dt`` (value units per second) when
            solving to convergence.
        max_horizon: time-to-go cap for convergence runs.
        boundary: ghost-node extrapolation of V on non-periodic axes (:mod:`robustreach.grid.derivatives`):
            ``linear`` (the default), ``away`` (hj_reachability's: away from zero; unsafe on outflow
            edges, see there) or ``constant``.
        edges: ``conservative``: leaving the grid through a non-periodic edge counts as failure (see
            :mod:`robustreach.systems.edges`); ``extrapolate``: the edges only extrapolate V, a trajectory
            that leaves is not followed and the set may be optimistic there (the solution says so).
        formulation: ``tube``: ``dV/dtau = min(0, Hhat)``, V never rises with the horizon; ``vi``: the
            step ``V <- min(V + h Hhat, l)`` (the same set in exact arithmetic, not monotone numerically;
            kept to compare with older results).
        dtype: ``float32 | float64``.
        compile: how a step runs (:mod:`robustreach.grid.steppers`): ``fused``: a C kernel built once
            with the system's C compiler and cached (CPU); ``true``: ``torch.compile``, inductor cache in
            robustreach's cache directory; ``false``: eager torch; ``auto``: picked by device and cost.
    """

    accuracy: Optional[Accuracy] = None
    upwind: Optional[Upwind] = None
    integrator: Optional[Integrator] = None
    dissipation: Literal["node", "local", "global"] = "node"
    cfl: float = 0.8
    tolerance: float = 1e-3
    max_horizon: float = 100.0
    boundary: Literal["linear", "away", "constant"] = "linear"
    edges: Literal["conservative", "extrapolate"] = "conservative"
    formulation: Literal["tube", "vi"] = "tube"
    dtype: Literal["float32", "float64"] = "float32"
    compile: CompileFlag = "auto"

    def __post_init__(self) -> None:
        checks = [("accuracy", self.accuracy, (None, *PRESETS)), ("upwind", self.upwind, (None, *UPWIND_NAMES)),
                  ("integrator", self.integrator, (None, *INTEGRATOR_NAMES)),
                  ("dissipation", self.dissipation, DISSIPATION_NAMES), ("boundary", self.boundary, BOUNDARY_NAMES),
                  ("edges", self.edges, EDGE_NAMES), ("formulation", self.formulation, FORMULATION_NAMES),
                  ("dtype", self.dtype, DTYPE_NAMES)]
        for name, value, known in checks:
            if value not in known:
                raise ValueError(f"unknown {name} {value!r}; known: {[k for k in known if k is not None]}")
        if not 0 < self.cfl <= 1:
            raise ValueError(f"cfl must lie in (0, 1], got {self.cfl}")
        if self.tolerance <= 0 or self.max_horizon <= 0:
            raise ValueError("tolerance and max_horizon must be positive")
        if self.compile not in (True, False, "auto", "fused"):
            raise ValueError(f"compile must be True, False, 'auto' or 'fused', got {self.compile!r}")

    @classmethod
    def preset(cls, accuracy: str, **overrides: Any) -> "SolverSettings":
        """``low`` (first order, RK1), ``medium`` (ENO2, RK2), ``high`` (WENO3, RK3), ``very_high`` (WENO5, RK3);
        explicit ``upwind``/``integrator`` in ``overrides`` win over the preset."""
        if accuracy not in PRESETS:
            raise ValueError(f"unknown accuracy {accuracy!r}; known: {list(PRESETS)}")
        return cls(accuracy=accuracy, **overrides)

    @property
    def upwind_name(self) -> str:
        """The upwind scheme in effect: the explicit one, else the preset's."""
        return self.upwind or PRESETS[self.accuracy or DEFAULT_ACCURACY]["upwind"]

    @property
    def integrator_name(self) -> str:
        """The time integrator in effect: the explicit one, else the preset's."""
        return self.integrator or PRESETS[self.accuracy or DEFAULT_ACCURACY]["integrator"]

    @property
    def schemes(self) -> Schemes:
        """The names resolved to the scheme objects, once (imports the torch-side modules on first use)."""
        cached = self.__dict__.get("_schemes")  # not a field: asdict, replace and == ignore it
        if cached is None:
            from .derivatives import SCHEMES
            from .dissipation import DISSIPATIONS
            from .time_integration import SHU_OSHER

            resolved = Schemes(SCHEMES[self.upwind_name], SHU_OSHER[self.integrator_name],
                               DISSIPATIONS[self.dissipation], self.upwind_name, self.integrator_name)
            object.__setattr__(self, "_schemes", resolved)
            cached = resolved
        return cached

    def caveats(self) -> list[str]:
        """What a result solved with these settings does not guarantee (empty for the defaults)."""
        notes = []
        if self.edges == "extrapolate":
            notes.append("edges=extrapolate: leaving the grid through a non-periodic edge is not counted as "
                         "failure; the safe set may be optimistic near the edges")
        if self.formulation == "vi":
            notes.append("formulation=vi: V may rise with the horizon (see the solution's max_increase)")
        return notes

    def replace(self, **changes: Any) -> "SolverSettings":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        """The fields, with the upwind scheme and integrator in effect filled in (a record of the solve)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["upwind"], out["integrator"] = self.upwind_name, self.integrator_name
        return out


__all__ = ["SolverSettings", "Schemes", "PRESETS", "DEFAULT_ACCURACY", "UPWIND_NAMES", "INTEGRATOR_NAMES",
           "DISSIPATION_NAMES"]
