"""Backward reachable tube of the robust HJI variational inequality on a grid.

Time-to-go formulation: ``tau`` runs from 0 with ``V(x, 0) = l(x)``, ``dV/dtau = Hhat(x, p-, p+)`` (the
Lax-Friedrichs flux of :mod:`.dissipation`), and after every step ``V = min(V, l)``: the discrete form
of ``min{D_t V + H, l - V} = 0``. ``V(x, tau)`` is the value with ``tau`` seconds to go; the robust safe
set over the horizon is ``{V > 0}``.

The uncertain model is evaluated on the grid once; every step is then pure array arithmetic, which
``torch.compile`` can fuse into a few loops (see ``SolverSettings.compile``).
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from ..hamiltonian import hamiltonian_value
from ..uncertainty.model import ModelFields, UncertainModel
from .derivatives import upwind_gradients
from .dissipation import cfl_time_step, dissipation_coefficients, lax_friedrichs
from .grid import Grid
from .settings import SolverSettings
from .time_integration import Euler, euler_step, get_weights, tvd_rk

# ``compile="auto"`` compiles when grid points x steps x RK stages exceeds this. Measured on the 2-core
# CPU: compiling saves ~7e-8 s per point-stage (eager ~8e-8, compiled ~1e-8) and costs ~3 s with a
# warm inductor cache (~7-14 s cold), so this is about the warm-cache break-even.
AUTO_COMPILE_WORK = 4e7
# Eager mode: below this many grid points op overhead dominates and stacking the stencils wins; above
# it the copies into the stacks cost more than the ops they save (measured, 2-core CPU).
STACK_BELOW_POINTS = 10_000


@dataclass
class GridSolution:
    """The result of :func:`solve_brt` (tensors on the solve device).

    ``value``: ``V`` at time-to-go ``stop_time`` (the start of the horizon), grid shape. ``values``,
    ``times``: optional snapshots ``V(., times[k])`` with ascending time-to-go. ``converged`` is None for
    a fixed horizon. ``wall_time`` is the stepping loop, ``compile_time`` the first (compiling) call.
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


def _grid_layout(fields: ModelFields) -> ModelFields:
    """Fields as ``(N, n[, m])`` views over ``(n[, m], N)`` storage: the memory order of the stacked
    gradients, so the Hamiltonian's elementwise products need no transposed copies."""
    def vec(t: Tensor) -> Tensor:  # (N, n) with strides (1, N)
        return t.T.contiguous().T

    def mat(t: Tensor) -> Tensor:  # (N, n, m) stored as (n, m, N)
        return t.permute(1, 2, 0).contiguous().permute(2, 0, 1)

    return ModelFields(vec(fields.f1), mat(fields.f2), vec(fields.D1), mat(fields.D2))


def make_euler(grid: Grid, fields: ModelFields, alpha: Tensor, u_lo: Tensor, u_hi: Tensor,
               settings: SolverSettings, stack: bool = False) -> Euler:
    """The forward-Euler step ``(W, dt) -> W + dt Hhat(W)`` with the grid, fields and alpha bound in.

    ``stack``: evaluate the upwind scheme once on the stacked stencils (see ``upwind_gradients``).
    """
    n, shape = grid.ndim, grid.shape
    spacing, periodic = grid.spacing, grid.periodic
    f = _grid_layout(fields)

    def rate(v: Tensor) -> Tensor:
        p_minus, p_plus = upwind_gradients(v, spacing, periodic, settings.upwind, settings.boundary, stack=stack)
        p_avg = 0.5 * (p_minus + p_plus)
        h = hamiltonian_value(p_avg.reshape(n, -1).T, f.f1, f.f2, f.D1, f.D2, u_lo, u_hi).reshape(shape)
        return lax_friedrichs(h, p_minus, p_plus, alpha)

    return euler_step(rate)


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

    with torch.no_grad():
        points = grid.points(device, dtype)
        fields = model.fields(points).map(lambda t: t.to(device=device, dtype=dtype))
        l_values = failure(points).to(device=device, dtype=dtype).reshape(grid.shape)
        if not torch.isfinite(l_values).all():
            raise ValueError("the failure function is not finite on the whole grid")
        u_lo, u_hi = model.controls.tensors(device, dtype)
        magnitude = fields.magnitude(model.controls)
        alpha = dissipation_coefficients(magnitude, grid.shape, grid.periodic, settings.dissipation)
        dt_max = cfl_time_step(alpha, grid.spacing, settings.cfl)
        marks = _schedule(horizon, save_times)
        end = horizon if horizon is not None else settings.max_horizon

        def build(stack: bool) -> Euler:
            return make_euler(grid, fields, alpha, u_lo, u_hi, settings, stack=stack)

        stepper = _Stepper(build, get_weights(settings.integrator), l_values, settings.compile,
                           grid.num_points, None if horizon is None else math.ceil(horizon / dt_max),
                           track_change=horizon is None)
        result = _march(stepper, l_values.clone(), dt_max, end, marks, horizon is None, settings.tolerance,
                        device, progress)
    v, steps, tau, converged, change, wall, saved = result
    times = values = None
    if saved:
        times = torch.tensor([t for t, _ in saved], dtype=torch.float64, device=device)
        values = torch.stack([s for _, s in saved])
    return GridSolution(value=v, failure=l_values, fields=fields, steps=steps, stop_time=tau, horizon=horizon,
                        converged=converged, final_change=change, dt=dt_max, wall_time=wall - stepper.compile_time,
                        compile_time=stepper.compile_time, compiled=stepper.compiled, values=values, times=times)


class _Stepper:
    """One time step ``V -> min(RK(V), l)`` (and ``max |change|`` when tracked), eager or compiled.

    Only the forward-Euler step is compiled: every Runge-Kutta stage is one, combined with the step's
    start by a single ``lerp`` in eager mode, so tracing and compiling costs a third of a whole RK3 step.
    ``compile=True``: compile before the first step; ``False``: never. ``"auto"`` with a known step
    count: compile up front when the whole solve is worth more than ``AUTO_COMPILE_WORK``; with an
    unknown count (convergence runs): compile once the eager work done reaches that amount, so at
    worst about twice the better choice's time is spent (the ski-rental rule).
    """

    def __init__(self, build: Callable[[bool], Euler], weights: tuple[float, ...], failure: Tensor,
                 mode: bool | str, num_points: int, known_steps: int | None, track_change: bool) -> None:
        self.build, self.auto, self.failure, self.track = build, mode == "auto", failure, track_change
        self.euler = build(num_points < STACK_BELOW_POINTS)
        self.weights = weights
        self.compiled, self.compile_time = False, 0.0
        work_per_step = num_points * len(weights)
        if mode is True:
            self.compile_at = 0.0
        elif mode is False:
            self.compile_at = math.inf
        elif known_steps is not None:
            self.compile_at = 0.0 if known_steps * work_per_step >= AUTO_COMPILE_WORK else math.inf
        else:
            self.compile_at = math.ceil(AUTO_COMPILE_WORK / work_per_step)

    def __call__(self, v: Tensor, dt: Tensor, steps_done: int) -> tuple[Tensor, Tensor | None]:
        if steps_done >= self.compile_at and not self.compiled:
            self.compile_at = math.inf
            self._compile(v, dt)
        new = torch.minimum(tvd_rk(self.euler, v, dt, self.weights), self.failure)
        return new, ((new - v).abs().amax() if self.track else None)

    def _compile(self, v: Tensor, dt: Tensor) -> None:
        """Compile the unstacked Euler step (fuses best) and time its first, compiling call.

        In auto mode a failure to compile (no C++ compiler, no triton) keeps the eager step.
        """
        start = time.perf_counter()  # torch.compile's first use imports inductor (~1 s): count it too
        compiled = torch.compile(self.build(False), fullgraph=True, dynamic=False)
        try:
            compiled(v, dt)
        except Exception as err:  # noqa: BLE001  (inductor raises many types)
            if not self.auto:
                raise
            warnings.warn(f"torch.compile failed ({type(err).__name__}: {err}); solving in eager mode")
            return
        if v.is_cuda:
            torch.cuda.synchronize(v.device)
        self.compile_time = time.perf_counter() - start
        self.euler, self.compiled = compiled, True


def _march(step: _Stepper, v: Tensor, dt_max: float, end: float, marks: list[float], until_converged: bool,
           tolerance: float, device: torch.device, progress: bool):
    """Step from tau = 0 to ``end`` landing exactly on every mark; stop early on convergence if asked."""
    from tqdm.auto import tqdm

    saved: list[tuple[float, Tensor]] = []
    if marks and marks[0] == 0.0:
        saved.append((0.0, v.clone()))
        marks = marks[1:]
    # Segments between marks use equal steps no longer than dt_max, so marks are hit without a sliver step.
    bounds = [m for m in marks if m < end] + [end]
    check_every = 1 if device.type == "cpu" else 10  # a convergence check syncs a GPU
    tau, steps, converged, change = 0.0, 0, (False if until_converged else None), None
    bar = tqdm(total=round(end, 6), unit="s", desc="HJ solve", disable=not progress, leave=False,
               bar_format="{desc}: {n:.3f}/{total:.3f} s simulated [{elapsed}<{remaining}]{postfix}")
    start = time.perf_counter()
    done = False
    for bound in bounds:
        count = max(1, math.ceil((bound - tau) / dt_max - 1e-9))
        h = (bound - tau) / count
        dt = torch.tensor(h, dtype=v.dtype, device=device)
        for k in range(count):
            v, delta = step(v, dt, steps)
            steps += 1
            tau = bound if k == count - 1 else tau + h
            bar.update(h)
            if until_converged and steps % check_every == 0:
                change = float(delta) / h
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
        change = float(delta) / h
    return v, steps, tau, converged, change, wall, saved
