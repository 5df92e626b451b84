"""Backward reachable tube of the robust HJI problem on a grid.

Time-to-go formulation: ``tau`` runs from 0 with ``V(x, 0) = l(x)`` and, by default (the tube form, as
hj_reachability's ``backwards_reachable_tube``), ``dV/dtau = min(0, Hhat(x, p-, p+))`` with ``Hhat`` the
Lax-Friedrichs flux of :mod:`.dissipation`. Every forward-Euler stage then only lowers V, and a TVD-RK
step is a convex combination of such stages with its start, so ``V(tau + h) <= V(tau)`` at every node,
exactly in floating point: the safe set ``{V > 0}`` never grows with the horizon, and ``V <= l`` holds
throughout. In exact arithmetic this is the same value as the variational inequality
``min{D_tau V - H, l - V} = 0``: V is non-increasing in tau there too, so ``H <= 0`` wherever the PDE is
active. The older step ``V <- min(V + h Hhat, l)`` (``formulation="vi"``) is kept for comparison; it is not
monotone numerically (issue 12). ``solution.max_increase`` reports the largest rise of V between two
steps at any node, whichever form ran.

Non-periodic grid edges are conservative by default (:mod:`robustreach.systems.edges`): leaving the grid counts as failure.

The uncertain model is evaluated on the grid once; every step is then pure array arithmetic, run by the
fused C kernel, ``torch.compile`` or eager torch (:mod:`.steppers`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

from ..hamiltonian import hamiltonian_value
from ..systems.edges import fold_edges
from ..uncertainty.model import ModelFields, UncertainModel
from .derivatives import upwind_gradients
from .dissipation import cfl_time_step, lax_friedrichs
from .grid import Grid
from .settings import LATE_SHARE, SolverSettings, late_set_change
from .steppers import make_stepper
from .time_integration import Euler, euler_step



@dataclass
class GridSolution:
    """The result of :func:`solve_brt` (tensors on the solve device).

    ``value``: ``V`` at time-to-go ``stop_time`` (the start of the horizon), grid shape. ``failure``: the
    ``l`` that was solved, with the edge margin folded in when ``edges == "conservative"``. ``values``,
    ``times``: optional snapshots ``V(., times[k])`` with ascending time-to-go. ``converged`` is None for
    a fixed horizon. ``wall_time`` is the stepping loop, ``compile_time`` the first (compiling) call or
    the kernel build/load. ``backend``: ``fused``, ``compiled`` or ``eager`` (what ran the last step).
    ``max_increase``: the largest ``V_new - V_old`` at any node over all steps (<= 0 for the tube form).
    ``late_from``, ``late_change``: for a fixed horizon, the share of the safe set at time-to-go
    ``late_from`` (the first step past 80% of the horizon) that changed by the horizon: near 0 means the
    horizon was long enough for the set to settle. ``caveats``: what the settings do not guarantee.
    """

    value: Tensor
    failure: Tensor
    fields: ModelFields
    steps: int
    stop_time: float
    horizon: float | None
    converged: bool | None
    final_change: float | None
    dt: float
    wall_time: float
    compile_time: float
    compiled: bool
    values: Tensor | None = None
    times: Tensor | None = None
    backend: str = "eager"
    edges: str = "conservative"
    formulation: str = "tube"
    max_increase: float = 0.0
    late_from: float | None = None
    late_change: float | None = None
    caveats: list[str] = field(default_factory=list)

    def diagnostics(self) -> dict:
        """A JSON-ready record of how the solve ran and what it guarantees (for a checkpoint's config)."""
        return {"edges": self.edges, "formulation": self.formulation, "backend": self.backend,
                "steps": self.steps, "stop_time": self.stop_time, "converged": self.converged,
                "final_change": self.final_change, "max_increase": self.max_increase,
                "late_from": self.late_from, "late_change": self.late_change, "caveats": list(self.caveats)}


def _grid_layout(fields: ModelFields) -> ModelFields:
    """Fields as ``(N, n[, m])`` views over ``(n[, m], N)`` storage: the memory order of the stacked
    gradients, so the Hamiltonian's elementwise products need no transposed copies (and the fused kernel
    none either). Fields already laid out so pass through without a copy."""
    def vec(t: Tensor) -> Tensor:  # (N, n) with strides (1, N)
        return t.T.contiguous().T

    def mat(t: Tensor) -> Tensor:  # (N, n, m) stored as (n, m, N)
        return t.permute(1, 2, 0).contiguous().permute(2, 0, 1)

    return ModelFields(vec(fields.f1), mat(fields.f2), vec(fields.D1), mat(fields.D2))


def make_euler(grid: Grid, fields: ModelFields, alpha: Tensor, u_lo: Tensor, u_hi: Tensor,
               settings: SolverSettings, stack: bool = False) -> Euler:
    """The forward-Euler step ``(W, dt) -> W + dt Hhat(W)`` (tube form: ``min(0, Hhat)``) with the grid,
    fields and alpha bound in. ``stack``: evaluate the upwind scheme once on the stacked stencils."""
    n, shape = grid.ndim, grid.shape
    spacing, periodic = grid.spacing, grid.periodic
    scheme, boundary, tube = settings.schemes.upwind, settings.boundary, settings.formulation == "tube"
    f = _grid_layout(fields)

    def rate(v: Tensor) -> Tensor:
        p_minus, p_plus = upwind_gradients(v, spacing, periodic, scheme, boundary, stack=stack)
        p_avg = 0.5 * (p_minus + p_plus)
        h = hamiltonian_value(p_avg.reshape(n, -1).T, f.f1, f.f2, f.D1, f.D2, u_lo, u_hi).reshape(shape)
        flux = lax_friedrichs(h, p_minus, p_plus, alpha)
        return flux.clamp(max=0.0) if tube else flux

    return euler_step(rate)


def _magnitude(fields: ModelFields, model: UncertainModel, chunk: int = 1 << 16) -> Tensor:
    """``max |f_i|`` on the nodes ``(N, n)``, a chunk at a time: the temporaries of the closed form are
    ``(N, n, m)`` each, and on a 4-D grid they, not the solve, set the process's peak memory."""
    out = torch.empty_like(fields.f1)
    for a in range(0, out.shape[0], chunk):
        part = ModelFields(*(t[a:a + chunk] for t in (fields.f1, fields.f2, fields.D1, fields.D2)))
        out[a:a + chunk] = part.magnitude(model.controls)
    return out


def _schedule(horizon: float | None, save_times: int | Sequence[float] | None) -> list[float]:
    """Time-to-go marks the stepping must land on exactly (saved times, then the horizon)."""
    if save_times is None:
        marks: list[float] = []
    elif isinstance(save_times, int):
        if horizon is None:
            raise ValueError("save_times as a count needs a finite horizon; pass explicit times instead")
        if save_times < 2:
            raise ValueError("save_times as a count must be at least 2 (tau = 0 and tau = horizon)")
        marks = [horizon * k / (save_times - 1) for k in range(save_times)]
    else:
        marks = sorted(float(t) for t in save_times)
        if marks and marks[0] < 0:
            raise ValueError(f"save times are times-to-go and must be >= 0, got {marks[0]}")
        if horizon is not None and marks and marks[-1] > horizon + 1e-12:
            raise ValueError(f"save time {marks[-1]} exceeds the horizon {horizon}")
    return marks


def _resolve_device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def solve_brt(model: UncertainModel, failure: Callable[[Tensor], Tensor], grid: Grid, settings: SolverSettings,
              horizon: float | None, save_times: int | Sequence[float] | None = None,
              device: str | torch.device | None = None, progress: bool = True) -> GridSolution:
    """The robust backward reachable tube of ``{failure < 0}``; ``V > 0`` is the robust safe set.

    horizon: seconds of time-to-go, or None to step until ``max |V_new - V_old| / dt < settings.tolerance``
    (at most ``settings.max_horizon``). save_times: a count of evenly spaced snapshots in
    ``[0, horizon]``, explicit times-to-go, or None (a convergence run keeps the times it reached).
    device: ``cpu``/``cuda`` (default: cuda if available); every tensor stays on it.
    """
    if grid.ndim != model.state_dim:
        raise ValueError(f"the grid has {grid.ndim} dimensions, the model's state {model.state_dim}")
    if tuple(grid.periodic) != tuple(model.domain.periodic):
        raise ValueError(f"grid periodic {grid.periodic} differs from the model domain's {model.domain.periodic}")
    if horizon is not None and not horizon > 0:
        raise ValueError(f"horizon must be positive (or None for convergence), got {horizon}")
    device = _resolve_device(device)
    dtype = getattr(torch, settings.dtype)
    schemes = settings.schemes

    with torch.no_grad():
        points = grid.points(device, dtype)
        # One copy of the fields, component-major (what every backend reads), kept as (N, n[, m]) views.
        fields = _grid_layout(model.fields(points).map(lambda t: t.to(device=device, dtype=dtype)))
        l_values = failure(points).to(device=device, dtype=dtype).reshape(grid.shape)
        if not torch.isfinite(l_values).all():
            raise ValueError("the failure function is not finite on the whole grid")
        if settings.edges == "conservative":
            l_values = fold_edges(l_values, points, grid)
        u_lo, u_hi = model.controls.tensors(device, dtype)
        magnitude = _magnitude(fields, model)
        alpha = schemes.dissipation(magnitude, grid.shape, grid.periodic)
        dt_max = cfl_time_step(alpha, grid.spacing, settings.cfl)
        marks = _schedule(horizon, save_times)
        end = horizon if horizon is not None else settings.max_horizon
        del points, magnitude

        def build(stack: bool) -> Euler:
            return make_euler(grid, fields, alpha, u_lo, u_hi, settings, stack=stack)

        def make_fused():
            from .fused import FusedStep
            return FusedStep(grid.shape, grid.spacing, grid.periodic, fields.f1, fields.f2, fields.D1, fields.D2,
                             alpha, u_lo, u_hi, l_values, schemes.upwind_name, settings.boundary, schemes.weights,
                             tube=settings.formulation == "tube", threads=torch.get_num_threads())

        known = None if horizon is None else math.ceil(horizon / dt_max) + len(marks)
        stepper = make_stepper(settings, grid, device, build, make_fused, l_values, known)
        try:
            result = _march(stepper, l_values.clone(), dt_max, end, marks, horizon is None, settings.tolerance,
                            device, progress)
        finally:
            getattr(stepper, "close", lambda: None)()
    v, steps, tau, converged, change, wall, saved, late = result
    times = values = None
    if saved:
        times = torch.tensor([t for t, _ in saved], dtype=torch.float64, device=device)
        values = torch.stack([s for _, s in saved])
    late_from = late_change = None
    if late is not None:
        late_from, before = late
        late_change = late_set_change(before, v > 0)
    return GridSolution(value=v, failure=l_values, fields=fields, steps=steps, stop_time=tau, horizon=horizon,
                        converged=converged, final_change=change, dt=dt_max, wall_time=wall - stepper.compile_time,
                        compile_time=stepper.compile_time, compiled=stepper.backend != "eager", values=values,
                        times=times, backend=stepper.backend, edges=settings.edges,
                        formulation=settings.formulation, max_increase=stepper.max_increase(), late_from=late_from,
                        late_change=late_change, caveats=settings.caveats())


def _march(step: Callable, v: Tensor, dt_max: float, end: float, marks: list[float], until_converged: bool,
           tolerance: float, device: torch.device, progress: bool):
    """Step from tau = 0 to ``end`` landing exactly on every mark; stop early on convergence if asked.

    A fixed horizon also keeps the safe set at the first step past ``(1 - LATE_SHARE) end`` (``late``)."""
    from tqdm.auto import tqdm

    saved: list[tuple[float, Tensor]] = []
    if marks and marks[0] == 0.0:
        saved.append((0.0, v.clone()))
        marks = marks[1:]
    # Segments between marks use equal steps no longer than dt_max, so marks are hit without a sliver step.
    bounds = [m for m in marks if m < end] + [end]
    check_every = 1 if device.type == "cpu" else 10  # a convergence check syncs a GPU
    late_at = math.inf if until_converged else (1 - LATE_SHARE) * end
    late = None
    tau, steps, converged, change = 0.0, 0, (False if until_converged else None), None
    bar = tqdm(total=round(end, 6), unit="s", desc="HJ solve", disable=not progress, leave=False,
               bar_format="{desc}: {n:.3f}/{total:.3f} s simulated [{elapsed}<{remaining}]{postfix}")
    start = time.perf_counter()
    done = False
    h = dt_max
    for bound in bounds:
        count = max(1, math.ceil((bound - tau) / dt_max - 1e-9))
        h = (bound - tau) / count
        for k in range(count):
            v = step(v, h, steps)
            steps += 1
            tau = bound if k == count - 1 else tau + h
            bar.update(h)
            if late is None and tau >= late_at - 1e-12:
                late = (tau, v > 0)
            if until_converged and steps % check_every == 0:
                change = float(step.last_change) / h
                if steps % 50 == 0:
                    bar.set_postfix(change=f"{change:.2e}")
                if change < tolerance:
                    converged, done = True, True
                    break
        if marks and abs(tau - marks[0]) < 1e-12:
            saved.append((tau, v.clone()))
            marks = marks[1:]
        if done:
            break
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall = time.perf_counter() - start
    bar.close()
    if until_converged and change is None:
        change = float(step.last_change) / h
    return v, steps, tau, converged, change, wall, saved, late
