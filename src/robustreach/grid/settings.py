"""The grid solver's settings: one immutable object holding every scheme choice."""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Literal, Union

from .derivatives import SCHEMES
from .dissipation import DISSIPATIONS
from .time_integration import INTEGRATORS

CompileFlag = Union[bool, Literal["auto"]]

# Accuracy presets named as hj_reachability's ``SolverSettings.with_accuracy``.
PRESETS: dict[str, dict[str, str]] = {
    "low": {"upwind": "first_order", "integrator": "tvd_rk1"},
    "medium": {"upwind": "eno2", "integrator": "tvd_rk2"},
    "high": {"upwind": "weno3", "integrator": "tvd_rk3"},
    "very_high": {"upwind": "weno5", "integrator": "tvd_rk3"},
}


@dataclass(frozen=True)
class SolverSettings:
    """Scheme names and numerical parameters of :func:`robustreach.grid.solve_brt`.

    upwind: ``first_order | eno2 | eno3 | weno3 | weno5``; integrator: ``tvd_rk1 | tvd_rk2 | tvd_rk3``;
    dissipation: ``global | local`` Lax-Friedrichs; cfl: fraction of the stable time step;
    tolerance: convergence threshold on ``max |V_new - V_old| / dt`` (value units per second) when
    solving to convergence; max_horizon: time-to-go cap for convergence runs; boundary: ghost-node
    extrapolation on non-periodic axes (``linear | constant``); dtype: ``float32 | float64``;
    compile: ``True``, ``False`` or ``"auto"`` (compile the step with ``torch.compile`` when the grid
    points times the estimated steps are many enough to repay the compile time).
    """

    upwind: str = "weno5"
    integrator: str = "tvd_rk3"
    dissipation: str = "global"
    cfl: float = 0.8
    tolerance: float = 1e-3
    max_horizon: float = 100.0
    boundary: str = "linear"
    dtype: str = "float32"
    compile: CompileFlag = "auto"

    def __post_init__(self) -> None:
        checks = [("upwind", self.upwind, SCHEMES), ("integrator", self.integrator, INTEGRATORS),
                  ("dissipation", self.dissipation, DISSIPATIONS), ("boundary", self.boundary, ("linear", "constant")),
                  ("dtype", self.dtype, ("float32", "float64"))]
        for name, value, known in checks:
            if value not in known:
                raise ValueError(f"unknown {name} {value!r}; known: {sorted(known)}")
        if not 0 < self.cfl <= 1:
            raise ValueError(f"cfl must lie in (0, 1], got {self.cfl}")
        if self.tolerance <= 0 or self.max_horizon <= 0:
            raise ValueError("tolerance and max_horizon must be positive")
        if self.compile not in (True, False, "auto"):
            raise ValueError(f"compile must be True, False or 'auto', got {self.compile!r}")

    @classmethod
    def preset(cls, accuracy: str, **overrides) -> "SolverSettings":
        """``low`` (first order, RK1), ``medium`` (ENO2, RK2), ``high`` (WENO3, RK3), ``very_high`` (WENO5, RK3)."""
        if accuracy not in PRESETS:
            raise ValueError(f"unknown accuracy {accuracy!r}; known: {list(PRESETS)}")
        return cls(**{**PRESETS[accuracy], **overrides})

    def replace(self, **changes) -> "SolverSettings":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)
