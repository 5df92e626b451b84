"""Benchmark the grid solver against hj_reachability 0.7.0 on the paper's true inverted pendulum.

Problem (DESIGN.md sec. 2): theta periodic on [-pi, pi), thetadot in [-10, 10], l = 0.6 pi - |theta|,
horizon 0.7 s, WENO5 + TVD-RK3 + Lax-Friedrichs, CFL 0.8, HJI-VI (``V = min(V, l)`` after each step,
for hj too, as its ``value_postprocessor``). Each solver runs in a fresh process, pinned to the same
``--threads`` cores, so whole-process time (Python start, imports, compile/JIT, solve) is measured
too; solve times are the best of ``--repeat`` solves after compilation. Both 201 x 201 safe sets are
compared with our 401 x 401 solution interpolated onto the 201 grid (share of cells whose sign differs).

Dissipation: ours "global" is the authors' global LF (one alpha per axis, the max over the grid);
hj_reachability's "global_lax_friedrichs" is global only in the co-state, its coefficients are per
grid point for affine dynamics, which matches our "local" LF. Both of ours are timed.

hj_reachability is benchmark-only, never a runtime dependency: it is timed when importable here or
through ``--hj-python`` (a separate venv with jax + hj_reachability==0.7.0), otherwise skipped and the
DESIGN.md reference figure is printed instead.

    python scripts/bench_grid.py [--hj-python /work/hjvenv/bin/python] [--threads 1] [--also-eager]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The hj worker runs under another interpreter without torch or robustreach: keep imports here light.
import numpy as np

HORIZON = 0.7
CFL = 0.8
HJ_REFERENCE_S = 2.3  # DESIGN.md sec. 5: hj_reachability very_high, 201^2, solve after JIT warm-up
HJ_REFERENCE_PROCESS_S = 5.0


def pin(threads: int) -> None:
    """Restrict this process to the first ``threads`` cores (0: leave it alone)."""
    if threads and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(range(min(threads, os.cpu_count() or 1))))


# ---- workers (each runs in its own process) ------------------------------------------------------
def worker_ours(args: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    pin(args.threads)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from robustreach.grid import Grid, SolverSettings, solve_brt
    from robustreach.grid.value import GridValue
    from robustreach.systems import InvertedPendulum
    from robustreach.uncertainty.model import system_model

    t_import = time.perf_counter() - t_start
    pendulum = InvertedPendulum()
    grid = Grid.from_domain(pendulum.domain, (args.n, args.n))
    compile_value = {"true": True, "false": False}.get(args.compile, args.compile)
    settings = SolverSettings.preset("very_high", cfl=CFL, dissipation=args.dissipation, compile=compile_value)
    model = system_model(pendulum)
    runs = [solve_brt(model, pendulum.failure, grid, settings, HORIZON, device="cpu", progress=False)
            for _ in range(args.repeat)]
    first = runs[0]
    GridValue.from_solution(first, grid, pendulum.describe(), pendulum.controls, pendulum.domain,
                            {"settings": settings.to_dict(), "horizon": HORIZON}).save(args.out)
    return {"import_s": t_import, "compile_s": first.compile_time, "solve_s": min(r.wall_time for r in runs),
            "steps": first.steps, "compiled": first.compiled, "threads": torch.get_num_threads(),
            "process_to_first_solve_s": t_import + first.compile_time + first.wall_time}


def worker_hj(args: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    pin(args.threads)
    import hj_reachability as hj
    import jax.numpy as jnp

    t_import = time.perf_counter() - t_start
    m, length, b, g, umax = 0.5, 1.0, 0.1, 9.8, 0.25
    inertia = m * length**2 / 3.0

    class Pendulum(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            super().__init__("max", "min", hj.sets.Box(jnp.array([-umax]), jnp.array([umax])),
                             hj.sets.Box(jnp.array([0.0]), jnp.array([0.0])))

        def open_loop_dynamics(self, state, time):
            theta, thetadot = state
            return jnp.array([thetadot, (-b * thetadot + 0.5 * m * g * length * jnp.sin(theta)) / inertia])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0], [-1.0 / inertia]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((2, 1))

    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array([-math.pi, -10.0]), np.array([math.pi, 10.0])), (args.n, args.n), periodic_dims=0)
    l0 = 0.6 * math.pi - jnp.abs(grid.states[..., 0])
    settings = hj.SolverSettings.with_accuracy("very_high", CFL_number=CFL,
                                               value_postprocessor=lambda t, v: jnp.minimum(v, l0))
    times = np.array([0.0, -HORIZON])
    dynamics = Pendulum()  # one instance: hj.solve treats dynamics as a static (hashed) jit argument
    durations = []
    for _ in range(1 + args.repeat):  # the first call JIT-compiles
        t0 = time.perf_counter()
        values = hj.solve(settings, dynamics, grid, times, l0, progress_bar=False).block_until_ready()
        durations.append(time.perf_counter() - t0)
    np.save(args.out, np.asarray(values[-1]))
    solve = min(durations[1:])
    return {"import_s": t_import, "compile_s": durations[0] - solve, "solve_s": solve,
            "process_to_first_solve_s": t_import + durations[0]}


# ---- parent ------------------------------------------------------------------------------------------
def run_worker(python: str, args: list[str]) -> tuple[dict | None, float, str]:
    """Run this script as a worker; ``(result, whole-process seconds, error text)``."""
    start = time.perf_counter()
    proc = subprocess.run([python, __file__, *args], capture_output=True, text=True)
    elapsed = time.perf_counter() - start
    if proc.returncode != 0:
        return None, elapsed, proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"
    return json.loads(proc.stdout.strip().splitlines()[-1]), elapsed, ""


def hj_interpreter(explicit: str | None) -> str | None:
    if explicit:
        return explicit
    try:
        import importlib.util
        return sys.executable if importlib.util.find_spec("hj_reachability") else None
    except (ImportError, ValueError):
        return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=201, help="grid nodes per axis")
    parser.add_argument("--reference-n", type=int, default=401, help="nodes per axis of the reference solve")
    parser.add_argument("--reference-dissipation", default="local", choices=["global", "local"],
                        help="Lax-Friedrichs variant of the reference solve (local: least dissipative)")
    parser.add_argument("--hj-python", default=None, help="interpreter with hj_reachability 0.7.0 installed")
    parser.add_argument("--threads", type=int, default=1,
                        help="cores each solver is pinned to, and torch threads (0: no pinning, torch default)")
    parser.add_argument("--repeat", type=int, default=3, help="solves per worker; the fastest is reported")
    parser.add_argument("--also-eager", action="store_true", help="also time our solver without torch.compile")
    parser.add_argument("--worker", choices=["ours", "hj"], help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--compile", default="true", help=argparse.SUPPRESS)
    parser.add_argument("--dissipation", default="global", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.worker:
        print(json.dumps((worker_ours if args.worker == "ours" else worker_hj)(args)))
        return

    from robustreach.grid import Grid
    from robustreach.grid.value import GridValue

    tmp = Path(tempfile.mkdtemp(prefix="bench_grid_"))
    common = ["--threads", str(args.threads), "--repeat", str(args.repeat)]
    print(f"true pendulum, {args.n}^2, horizon {HORIZON} s, WENO5 + TVD-RK3, CFL {CFL}; pinned to {args.threads or 'all'} "
          f"of {os.cpu_count()} cores, best of {args.repeat} solves (a shared machine: timings are noisy)")
    rows = []
    runs = [("ours, global LF (compiled)", "true", "global"), ("ours, local LF (compiled)", "true", "local")]
    runs += [("ours, global LF (eager)", "false", "global")] if args.also_eager else []
    for label, flag, dissipation in runs:
        out = tmp / f"ours_{flag}_{dissipation}.npz"
        res, whole, err = run_worker(sys.executable, ["--worker", "ours", "--n", str(args.n), "--out", str(out),
                                                      "--compile", flag, "--dissipation", dissipation, *common])
        if res is None:
            raise SystemExit(f"our solver failed: {err}")
        rows.append((label, res, whole, GridValue.load(out).value_grid))

    hj_python = hj_interpreter(args.hj_python)
    hj_row = None
    if hj_python is None:
        print(f"hj_reachability: not importable, skipped (DESIGN.md reference: {HJ_REFERENCE_S} s of solve after JIT "
              f"at 201^2, ~{HJ_REFERENCE_PROCESS_S:.0f} s whole process)")
    else:
        out = tmp / "hj.npy"
        res, whole, err = run_worker(hj_python, ["--worker", "hj", "--n", str(args.n), "--out", str(out), *common])
        if res is None:
            print(f"hj_reachability: failed under {hj_python}: {err}")
        else:
            hj_row = ("hj_reachability 0.7.0, very_high", res, whole, np.load(out))
            rows.append(hj_row)

    ref_out = tmp / "reference.npz"
    ref, _, err = run_worker(sys.executable, ["--worker", "ours", "--n", str(args.reference_n), "--out", str(ref_out),
                                              "--compile", "true", "--dissipation", args.reference_dissipation,
                                              "--threads", str(args.threads), "--repeat", "1"])
    if ref is None:
        raise SystemExit(f"reference solve failed: {err}")
    reference = GridValue.load(ref_out)
    grid = Grid.from_domain(reference.domain, (args.n, args.n))
    ref_safe = reference.value_np(grid.points().double().numpy()).reshape(grid.shape) > 0

    print(f"reference: ours at {args.reference_n}^2, {args.reference_dissipation} LF "
          f"(solve {ref['solve_s']:.2f} s, compile {ref['compile_s']:.1f} s)")
    print(f"{'solver':34s} {'solve s':>8s} {'compile s':>9s} {'process s':>9s} {'safe %':>7s} {'disagree %':>10s}")
    for label, res, whole, value in rows:
        safe = value > 0
        print(f"{label:34s} {res['solve_s']:8.3f} {res['compile_s']:9.2f} {whole:9.2f} {100 * safe.mean():7.2f} "
              f"{100 * (safe != ref_safe).mean():10.3f}")
    if args.also_eager:
        print(f"compiled vs eager (global LF): max |dV| = {np.abs(rows[0][3] - rows[2][3]).max():.2e}")
    hj_solve = hj_row[1]["solve_s"] if hj_row else HJ_REFERENCE_S
    source = "measured" if hj_row else "DESIGN.md figure"
    for label, res, _, _ in rows:
        if label.startswith("ours") and res["compiled"]:
            verdict = "met" if res["solve_s"] <= 0.5 * hj_solve else "NOT met"
            print(f"target: {label} <= 0.5 x hj solve ({source}): {res['solve_s']:.3f} s vs {0.5 * hj_solve:.3f} s "
                  f"-> {verdict} (ratio {res['solve_s'] / hj_solve:.2f}, {res['steps']} steps)")


if __name__ == "__main__":
    main()
