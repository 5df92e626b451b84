"""How one time step runs: the fused C kernel, ``torch.compile`` or eager torch, and the rule that picks.

Every backend computes ``V -> min(RK(V), l)`` with the same formulas and reports the step's largest rise
and largest change of V. The choice for ``SolverSettings.compile = "auto"`` follows measured costs on the
2-core development CPU (``scripts/bench_grid.py --crossover`` re-measures them):

- CPU: the fused kernel whenever a C compiler exists. Measured (``--crossover``, one thread, a shared
  2-core machine): a WENO5 stage at 201^2 takes 0.30 ms fused, 0.40 ms inductor-compiled, 3.8 ms eager;
  at 61x61x48 2.4, 4.5 and 52 ms. The kernel loads in 1 ms once built, where ``torch.compile`` spends
  4.6-6.6 s a process with a warm cache (dynamo traces the step every time) and 9-22 s cold, so on a
  CPU compiling never wins.
  Building the kernel costs 0.6 s of CPU once per machine and precision, so before it is cached it is
  built only when the eager solve is expected to take longer than that (tiny grids, short horizons stay);
  convergence runs, whose length is unknown, build it once the eager steps have cost as much (at worst
  twice the better choice: the ski-rental rule).
- CUDA: ``torch.compile`` (inductor cache in robustreach's cache directory) when the solve has enough
  stages to repay a warm-cache compile, eager otherwise. Not measured on a GPU in this repository: the
  threshold is an estimate (about 100 kernel launches of ~8 us a stage eager against ~3 s of compile).
"""
from __future__ import annotations

import math
import time
import warnings
from typing import Callable

import torch
from torch import Tensor

from ..runtime import use_persistent_inductor_cache
from . import fused
from .grid import Grid
from .settings import SolverSettings
from .time_integration import Euler, tvd_rk

# Eager torch on the 2-core CPU, one thread: a stage costs about EAGER_STAGE_S + EAGER_POINT_S * points *
# dims (WENO5 + RK3; scripts/bench_grid.py --crossover: 0.44 ms at 41^2, 5.2 ms at 201^2, 53 ms at
# 61x61x48; the fit errs low in 3-D, towards staying eager). The fused kernel runs a stage 10-20x faster.
EAGER_STAGE_S = 3e-4
EAGER_POINT_S = 6e-8
FUSED_BUILD_S = 0.6  # building the fused kernel once: 0.6 s of CPU (gcc -O2, one precision); loading: 1 ms
# CUDA: compile when the solve has at least this many stages (see the module docstring).
CUDA_COMPILE_STAGES = 4000
# Eager mode: below this many grid points op overhead dominates and stacking the stencils wins; above
# it the copies into the stacks cost more than the ops they save (measured, 2-core CPU).
STACK_BELOW_POINTS = 10_000


def eager_estimate(num_points: int, dims: int, stages: int) -> float:
    """Seconds an eager solve of ``stages`` RK stages on a ``dims``-D grid is expected to take (CPU)."""
    return stages * (EAGER_STAGE_S + EAGER_POINT_S * num_points * dims)


class TorchStep:
    """The step in torch: eager, or with only the forward-Euler step compiled (``torch.compile``).

    Every RK stage is one Euler step combined with the step's start by a single ``lerp`` in eager mode,
    so tracing and compiling costs a third of a whole RK3 step. ``compile_at``: the step index at which to
    compile (0: before the first, inf: never). A failure to compile in auto mode keeps the eager step.
    """

    def __init__(self, build: Callable[[bool], Euler], weights: tuple[float, ...], failure: Tensor,
                 num_points: int, compile_at: float, auto: bool, track_change: bool) -> None:
        self.build, self.weights, self.failure, self.auto, self.track = build, weights, failure, auto, track_change
        self.euler = build(num_points < STACK_BELOW_POINTS)
        self.compile_at, self.compile_time, self.backend = compile_at, 0.0, "eager"
        self._rise = torch.full((), -math.inf, dtype=failure.dtype, device=failure.device)
        self.last_change: Tensor | float = math.inf
        self._dt: tuple[float, Tensor] | None = None

    def __call__(self, v: Tensor, h: float, steps_done: int) -> Tensor:
        if self._dt is None or self._dt[0] != h:
            self._dt = (h, torch.tensor(h, dtype=v.dtype, device=v.device))
        dt = self._dt[1]
        if steps_done >= self.compile_at and self.backend == "eager":
            self.compile_at = math.inf
            self._compile(v, dt)
        new = torch.minimum(tvd_rk(self.euler, v, dt, self.weights), self.failure)
        lo, hi = torch.aminmax(new - v)
        torch.maximum(self._rise, hi, out=self._rise)
        if self.track:
            self.last_change = torch.maximum(hi, -lo)
        return new

    def max_increase(self) -> float:
        return float(self._rise)

    def _compile(self, v: Tensor, dt: Tensor) -> None:
        """Compile the unstacked Euler step (fuses best) and time its first, compiling call."""
        use_persistent_inductor_cache()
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
        self.euler, self.backend = compiled, "compiled"


class FusedStepper:
    """The fused C step (:mod:`.fused`) behind the solver's step interface; it may start eager and switch
    to the kernel at step ``build_at`` (auto mode, kernel not yet built)."""

    def __init__(self, make_fused: Callable[[], "fused.FusedStep"], make_eager: Callable[[], TorchStep],
                 build_at: float, strict: bool) -> None:
        self.make_fused, self.make_eager, self.build_at, self.strict = make_fused, make_eager, build_at, strict
        self.eager: TorchStep | None = None  # made only if an eager step runs (it holds its own buffers)
        self.kernel: fused.FusedStep | None = None
        self.compile_time, self._rise, self.last_change = 0.0, -math.inf, math.inf
        self.backend = "fused" if build_at <= 0 else "eager"  # built (or loaded) on the first step: timed

    def _switch(self) -> None:
        """Build (or load) the kernel; without ``strict`` (auto mode) a failure keeps the eager step."""
        self.build_at = math.inf
        start = time.perf_counter()
        try:
            self.kernel = self.make_fused()
        except RuntimeError as err:
            if self.strict:
                raise
            warnings.warn(f"the fused kernel is unavailable ({err}); solving in eager mode")
            self.backend = "eager"
            return
        self.compile_time, self.backend = time.perf_counter() - start, "fused"

    def __call__(self, v: Tensor, h: float, steps_done: int) -> Tensor:
        if self.kernel is None and steps_done >= self.build_at:
            self._switch()
        if self.kernel is None:
            self.eager = self.eager or self.make_eager()
            new = self.eager(v, h, steps_done)
            self.last_change = self.eager.last_change
            return new
        new, rise, change = self.kernel(v.contiguous(), h)
        self._rise, self.last_change = max(self._rise, rise), change
        return new

    def max_increase(self) -> float:
        return max(self._rise, self.eager.max_increase() if self.eager else -math.inf)

    def close(self) -> None:
        if self.kernel is not None:
            self.kernel.close()


def make_stepper(settings: SolverSettings, grid: Grid, device: torch.device, build_eager: Callable[[bool], Euler],
                 make_fused: Callable[[], "fused.FusedStep"], failure: Tensor, known_steps: int | None):
    """The step for ``settings.compile`` on ``device`` (see the module docstring for ``"auto"``)."""
    mode, weights, num = settings.compile, settings.schemes.weights, grid.num_points
    stages_per_step = len(weights)
    track = known_steps is None

    def torch_step(compile_at: float) -> TorchStep:
        return TorchStep(build_eager, weights, failure, num, compile_at, mode == "auto", track)

    if mode == "fused":
        if device.type != "cpu":
            raise ValueError("compile='fused' runs on the CPU only; use compile=True (torch.compile) on CUDA")
        return FusedStepper(make_fused, lambda: torch_step(math.inf), 0.0, strict=True)
    if mode is True or mode is False:
        return torch_step(0.0 if mode else math.inf)
    if device.type != "cpu":  # auto on CUDA
        stages = math.inf if known_steps is None else known_steps * stages_per_step
        return torch_step(0.0 if stages >= CUDA_COMPILE_STAGES else math.inf)
    if fused.library_path(settings.dtype) is None:  # no C compiler: inductor cannot build CPU code either
        return torch_step(math.inf)
    if fused.is_cached(settings.dtype):
        return FusedStepper(make_fused, lambda: torch_step(math.inf), 0.0, strict=False)
    per_step = eager_estimate(num, grid.ndim, stages_per_step)
    if known_steps is None:  # ski rental: build once the eager steps cost what the build does
        build_at = math.ceil(FUSED_BUILD_S / per_step)
    else:
        build_at = 0.0 if known_steps * per_step >= FUSED_BUILD_S else math.inf
    return FusedStepper(make_fused, lambda: torch_step(math.inf), build_at, strict=False)
