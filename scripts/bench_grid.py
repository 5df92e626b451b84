"""Whole-process benchmark: ``robustreach solve-grid`` against hj_reachability 0.7.0 ``very_high`` (issue 14).

Every number is a whole process timed from outside (Python start, imports, kernel build or JIT, solve,
writing the result), both programs pinned to the same ``--threads`` cores, in one run:

- ours cold: ``robustreach solve-grid`` with an empty robustreach cache and an empty inductor cache (a
  user's first run on a fresh machine: the fused kernel is built); ours warm: the same command again;
- hj: a small script on hj_reachability's public API (``hj.solve`` with ``backwards_reachable_tube``);
  JAX keeps no compile cache between processes by default, so every hj run JITs: one figure serves
  both rows.

``--repeat`` interleaves the three processes that many times and keeps the fastest of each, the figure
least disturbed by whoever else shares the cores.

Both solve the same problem: truth dynamics, WENO5 + TVD-RK3, CFL 0.8, the tube form, and the failure
function with our conservative edge margin folded in (computed here and handed to hj as its target).
Dissipation: ours is ``solve-grid``'s default (per-node Lax-Friedrichs, ``--dissipation`` picks another);
hj's ``global_lax_friedrichs`` is per node too for affine dynamics (global over the gradient box only).
Ghost nodes: ours ``linear`` (the default; ``--boundary`` picks another), hj's default
``extrapolate_away_from_zero`` (ours ``away``, which reproduces hj's values to float32 rounding).
The safe sets are compared with ours on a finer grid (per-node LF), interpolated onto the coarse nodes
(multilinear; a node both grids share takes the reference's own value, so ``V = 0`` on a conservative
edge stays unsafe): the share of nodes whose sign differs. Peak memory is each process's maximum
resident set (``wait4``).

``--reference-dir`` keeps the reference solves between runs; with ``--keep-hj`` it keeps hj's values,
whole-process time and peak memory too (``<problem>_hj_<shape>.npz``, keyed by the problem, the target,
the CFL number, this worker's code and hj's version), so a later run reuses them instead of running hj
again (its 4-D solve takes about 10 minutes on one core); the table marks cached hj figures.

hj_reachability is never a runtime dependency: give its interpreter with ``--hj-python`` (a separate
venv: ``python3 -m venv /tmp/hjvenv && /tmp/hjvenv/bin/pip install hj_reachability==0.7.0 jax``); without
it the hj columns are skipped. ``--crossover`` re-measures the costs behind ``solver.compile: auto``.

    python scripts/bench_grid.py --hj-python /tmp/hjvenv/bin/python [--problems pendulum201,dubins3d]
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

import numpy as np  # the hj worker runs without torch or robustreach: keep module imports light

from grid_compare import disagreement

CFL = 0.8
# name -> (system, grid shape, horizon, finer reference shape)
PROBLEMS = {
    "pendulum201": ("inverted_pendulum", [201, 201], 0.7, [401, 401]),
    "pendulum401": ("inverted_pendulum", [401, 401], 0.7, [801, 801]),
    "dubins3d": ("dubins3d", [61, 61, 48], 5.0, [91, 91, 72]),
    "turtlebot4d": ("payload_turtlebot", [41, 41, 32, 15], 10.0, [81, 81, 64, 29]),
}
DISSIPATION = "node"  # solve-grid's default, and the references' (the least dissipative monotone rule)
REFERENCE_DISSIPATION = "node"
LABELS = {"pendulum201": "true pendulum 201^2, 0.7 s", "pendulum401": "true pendulum 401^2, 0.7 s",
          "dubins3d": "Dubins3D arena 61x61x48, 5 s", "turtlebot4d": "TurtleBot 4-D truth 41x41x32x15, 10 s"}


def run_process(cmd: list[str], threads: int, env: dict | None = None) -> tuple[float, float, str]:
    """Run ``cmd`` pinned to the first ``threads`` cores: (wall seconds, peak RSS in MB, its stdout)."""
    cores = set(range(min(threads, os.cpu_count() or 1))) if threads else None
    pin = (lambda: os.sched_setaffinity(0, cores)) if cores and hasattr(os, "sched_setaffinity") else None
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:  # no pipe to fill up
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, env=env, preexec_fn=pin)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak memory
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        text, errors = out.read(), err.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:6])} ... failed ({proc.returncode}):\n{errors[-3000:]}")
    return wall, usage.ru_maxrss / 1024, text


def ours_cmd(system: str, shape: list[int], horizon: float, out: Path, threads: int,
             dissipation: str = DISSIPATION, boundary: str = "linear") -> list[str]:
    return [sys.executable, "-m", "robustreach", "--threads", str(max(threads, 1)), "solve-grid",
            f"--system.name={system}", "--model.kind=truth", f"--grid.shape={json.dumps(shape)}",
            f"--grid.horizon={horizon}", "--grid.accuracy=very_high", "--grid.progress=false",
            f"--solver.cfl={CFL}", f"--solver.dissipation={dissipation}", f"--solver.boundary={boundary}",
            f"--out={out}"]


# ---- the hj_reachability worker (runs under --hj-python, no torch) ---------------------------------
def hj_worker(spec_path: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    import hj_reachability as hj
    import jax.numpy as jnp

    p, name = spec["params"], spec["system"]

    class Truth(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            lo, hi = jnp.array(spec["u_lo"]), jnp.array(spec["u_hi"])
            super().__init__("max", "min", hj.sets.Box(lo, hi), hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, x, time):
            if name == "inverted_pendulum":
                inertia = p["mass"] * p["length"] ** 2 / 3.0
                accel = (-p["friction"] * x[1] + 0.5 * p["mass"] * p["gravity"] * p["length"] * jnp.sin(x[0])) / inertia
                return jnp.array([x[1], accel])
            if name == "dubins3d":
                return jnp.array([p["speed"] * jnp.cos(x[2]), p["speed"] * jnp.sin(x[2]), 0.0])
            return jnp.array([p["speed"] * jnp.cos(x[2]), p["speed"] * jnp.sin(x[2]), x[3] + p["yaw_bias"],
                              -x[3] / p["lag"]])

        def control_jacobian(self, x, time):
            if name == "inverted_pendulum":
                return jnp.array([[0.0], [-3.0 / (p["mass"] * p["length"] ** 2)]])
            if name == "dubins3d":
                return jnp.array([[0.0], [0.0], [1.0]])
            return jnp.array([[0.0], [0.0], [0.0], [p["gain"] / p["lag"]]])

        def disturbance_jacobian(self, x, time):
            return jnp.zeros((len(spec["shape"]), 1))

    periodic = tuple(i for i, q in enumerate(spec["periodic"]) if q)
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array(spec["lo"]), np.array(spec["hi"])), tuple(spec["shape"]), periodic_dims=periodic)
    target = jnp.asarray(np.load(spec["target"]))
    settings = hj.SolverSettings.with_accuracy("very_high", CFL_number=CFL,
                                               hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    values = hj.solve(settings, Truth(), grid, np.array([0.0, -spec["horizon"]]), target, progress_bar=False)
    np.save(spec["out"], np.asarray(values[-1]))


# ---- parent ---------------------------------------------------------------------------------------
def edge_target(system: str, shape: list[int]) -> tuple[np.ndarray, dict]:
    """The failure function with the conservative edge margin, on the grid's nodes, and the problem's data."""
    import torch

    from robustreach.grid import Grid
    from robustreach.systems.edges import fold_edges
    from robustreach.systems import make_system

    plant = make_system(system)
    grid = Grid.from_domain(plant.domain, shape)
    pts = grid.points(dtype=torch.float32)
    l = fold_edges(plant.failure(pts).float(), pts, grid).reshape(grid.shape).numpy()
    info = {"system": system, "params": plant.describe()["params"], "shape": shape, "lo": list(grid.lo),
            "hi": list(grid.hi), "periodic": list(grid.periodic), "u_lo": list(plant.controls.lo),
            "u_hi": list(plant.controls.hi)}
    return l, info


def hj_cache_key(info: dict, horizon: float, target: np.ndarray, version: str) -> str:
    """What hj's result depends on: the problem, its target, the CFL number, the worker's code, hj's version."""
    import hashlib
    import inspect

    digest = hashlib.sha256(json.dumps({**info, "horizon": horizon, "cfl": CFL, "hj": version},
                                       sort_keys=True).encode())
    digest.update(np.ascontiguousarray(target, dtype=np.float32).tobytes())
    digest.update(inspect.getsource(hj_worker).encode())
    return digest.hexdigest()[:20]


def load_hj_cache(path: Path, key: str) -> tuple[np.ndarray, dict] | None:
    """hj's kept values and their record, if ``path`` holds them for this very problem (``key``)."""
    if not path.exists():
        return None
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        return (data["values"].copy(), meta) if meta.get("key") == key else None


def bench_problem(key: str, args: argparse.Namespace, tmp: Path) -> dict:
    from robustreach.checkpoints import load_value
    from robustreach.files import save_npz, write_text

    system, shape, horizon, ref_shape = PROBLEMS[key]
    caches = tmp / f"cache_{key}"
    env = {**os.environ, "ROBUSTREACH_CACHE_DIR": str(caches), "TORCHINDUCTOR_CACHE_DIR": str(caches / "inductor")}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    ref_dir = Path(args.reference_dir) if args.reference_dir else tmp
    hj_spec = hj_env = hj_cached = hj_key = None
    hj_keep = ref_dir / f"{key}_hj_{'x'.join(map(str, shape))}.npz"
    if args.hj_python:  # hj gets our failure function with the edge margin as its target: the same problem
        target, info = edge_target(system, shape)
        np.save(tmp / f"{key}_target.npy", target)
        hj_spec = tmp / f"{key}_hj.json"
        write_text(hj_spec, json.dumps({**info, "horizon": horizon, "target": str(tmp / f"{key}_target.npy"),
                                        "out": str(tmp / f"{key}_hj.npy")}))
        hj_env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        hj_key = hj_cache_key(info, horizon, target, args.hj_version)
        hj_cached = load_hj_cache(hj_keep, hj_key) if args.keep_hj else None
    row: dict = {"problem": key}
    out = tmp / f"{key}_ours.npz"
    # Repeats interleave ours and hj and keep the fastest of each (the least disturbed by other users).
    for r in range(args.repeat):
        run_env = {**env, "ROBUSTREACH_CACHE_DIR": str(caches / f"rr{r}"),
                   "TORCHINDUCTOR_CACHE_DIR": str(caches / f"inductor{r}")}
        for run in ("cold", "warm"):  # cold: this repeat's caches are empty; warm: the same command again
            cmd = ours_cmd(system, shape, horizon, out, args.threads, args.dissipation, args.boundary)
            wall, rss, text = run_process(cmd, args.threads, run_env)
            if wall < row.get(f"ours_{run}", math.inf):
                row[f"ours_{run}"], row[f"ours_{run}_mb"] = wall, rss
                row[f"ours_{run}_log"] = text.strip().splitlines()[0]
        if hj_spec is not None and hj_cached is None:
            wall, rss, _ = run_process([args.hj_python, __file__, "--hj-worker", str(hj_spec)], args.threads, hj_env)
            if wall < row.get("hj", math.inf):
                row["hj"], row["hj_mb"] = wall, rss
    if hj_cached is not None:
        hj_values, meta = hj_cached
        row["hj_cached"] = f"hj cached in {hj_keep}, measured {meta['measured']} at load {meta['load']:.1f}"
        for k in ("hj", "hj_mb"):
            if meta.get(k) is not None:
                row[k] = meta[k]
    elif hj_spec is not None:
        hj_values = np.load(tmp / f"{key}_hj.npy")
        if args.keep_hj:
            meta = {"key": hj_key, "hj": row["hj"], "hj_mb": row["hj_mb"], "repeats": args.repeat,
                    "threads": args.threads, "load": os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan,
                    "measured": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
            save_npz(hj_keep, values=hj_values, meta=np.array(json.dumps(meta)))
    ours = load_value(out).value_grid
    if not args.no_reference:  # kept in --reference-dir between runs (it does not depend on what is timed)
        ref_out = ref_dir / f"{key}_reference_{'x'.join(map(str, ref_shape))}_{REFERENCE_DISSIPATION}.npz"
        made = "reused"
        if not ref_out.exists():
            ref_dir.mkdir(parents=True, exist_ok=True)
            wall, _, _ = run_process(ours_cmd(system, ref_shape, horizon, ref_out, args.threads, REFERENCE_DISSIPATION),
                                     args.threads, env)
            made = f"{wall:.0f} s"
        reference = load_value(ref_out)
        row["reference"] = f"ours {'x'.join(map(str, ref_shape))} {REFERENCE_DISSIPATION} LF ({made}, {ref_out})"
        row["ours_disagree"] = disagreement(ours, reference, shape)
    if hj_spec is not None:
        if not args.no_reference:
            row["hj_disagree"] = disagreement(hj_values, reference, shape)
        row["ours_vs_hj"] = float(((hj_values > 0) != (ours > 0)).mean())
    return row


# ---- crossover: the costs behind solver.compile: auto (in-process solve times, fresh processes) -------
def crossover_worker(spec: str) -> None:
    import torch

    from robustreach.grid import Grid, SolverSettings, solve_brt
    from robustreach.systems import make_system
    from robustreach.uncertainty.model import system_model

    system, shape, horizon, mode = json.loads(spec)
    torch.set_num_threads(1)
    plant = make_system(system)
    grid = Grid.from_domain(plant.domain, shape)
    sol = solve_brt(system_model(plant), plant.failure, grid, SolverSettings(compile=mode), horizon, progress=False,
                    device="cpu")
    print(json.dumps({"wall": sol.wall_time, "compile": sol.compile_time, "steps": sol.steps, "backend": sol.backend}))


def crossover(threads: int) -> None:
    cases = [("inverted_pendulum", [41, 41], 0.7), ("inverted_pendulum", [101, 101], 0.7),
             ("inverted_pendulum", [201, 201], 0.7), ("dubins3d", [31, 31, 24], 5.0), ("dubins3d", [61, 61, 48], 1.0)]
    tmp = Path(tempfile.mkdtemp(prefix="bench_crossover_"))
    env = {**os.environ, "ROBUSTREACH_CACHE_DIR": str(tmp / "rr"), "TORCHINDUCTOR_CACHE_DIR": str(tmp / "inductor")}

    def measure(case, mode):
        cmd = [sys.executable, __file__, "--crossover-worker", json.dumps([*case, mode])]
        return json.loads(run_process(cmd, threads, env)[2].strip().splitlines()[-1])

    print("per RK stage, one thread; first rows of each backend build/compile into empty caches")
    print(f"{'problem':28s} {'points':>8s} {'stages':>6s} {'eager ms':>9s} {'fused ms':>9s} {'compiled ms':>11s} "
          f"{'build s':>8s} {'compile s':>9s}")
    eager_fit = []
    for k, case in enumerate(cases):
        points, res = int(np.prod(case[1])), {m: measure(case, m) for m in (False, "fused", True)}
        if k == 0:  # the same again with the caches now warm
            warm = {m: measure(case, m) for m in ("fused", True)}
            print(f"warm caches: fused load {warm['fused']['compile']:.3f} s, torch.compile {warm[True]['compile']:.2f} s "
                  f"(cold: build {res['fused']['compile']:.2f} s, compile {res[True]['compile']:.2f} s)")
        stages = res[False]["steps"] * 3
        per = {m: 1e3 * r["wall"] / stages for m, r in res.items()}
        eager_fit.append((points * len(case[1]), per[False] / 1e3))
        print(f"{case[0] + ' ' + 'x'.join(map(str, case[1])):28s} {points:8d} {stages:6d} {per[False]:9.3f} "
              f"{per['fused']:9.3f} {per[True]:11.3f} {res['fused']['compile']:8.2f} {res[True]['compile']:9.2f}")
    x, y = np.array([p for p, _ in eager_fit], float), np.array([t for _, t in eager_fit])
    c1, c0 = np.polyfit(x, y, 1)
    print(f"eager stage ~ {c0 * 1e3:.2f} ms + {c1 * 1e9:.1f} ns x points x dims (steppers.EAGER_STAGE_S, EAGER_POINT_S); "
          f"building the fused kernel pays when the eager solve would take longer than the build")


def print_table(rows: list[dict]) -> None:
    def cell(r, k, fmt):
        return fmt.format(r[k]) if k in r else "skipped"

    print("\n| problem | robustreach solve-grid | hj_reachability 0.7.0 very_high | ratio | "
          "safe-set disagreement with a finer reference (ours vs hj) | peak memory (ours / hj) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        for run, what in (("warm", "warm caches"), ("cold", "fresh machine (empty caches)")):
            ratio = f"{r[f'ours_{run}'] / r['hj']:.2f}" if "hj" in r else "-"
            dis = f"{cell(r, 'ours_disagree', '{:.4f}')} vs {cell(r, 'hj_disagree', '{:.4f}')}"
            mem = f"{r[f'ours_{run}_mb']:.0f} MB / " + (f"{r['hj_mb']:.0f} MB" if "hj" in r else "-")
            hj = cell(r, 'hj', '{:.2f} s') + (" (cached)" if "hj_cached" in r else "")
            print(f"| {LABELS[r['problem']]}, {what} | {r[f'ours_{run}']:.2f} s | {hj} | "
                  f"{ratio} | {dis} | {mem} |")
    for r in rows:
        print(f"{r['problem']}: ours says \"{r['ours_warm_log']}\"; reference {r.get('reference', 'skipped')}; "
              f"ours vs hj sign disagreement {cell(r, 'ours_vs_hj', '{:.4f}')}")
        if "hj_cached" in r:
            print(f"{r['problem']}: {r['hj_cached']}")
    for r in rows:
        if "hj" in r:
            warm, cold = r["ours_warm"] / r["hj"], r["ours_cold"] / r["hj"]
            print(f"targets {r['problem']}: warm {warm:.2f} (<= 0.5: {'met' if warm <= 0.5 else 'NOT met'}), "
                  f"fresh machine {cold:.2f} (<= 1.0: {'met' if cold <= 1.0 else 'NOT met'})")
        if "ours_disagree" in r and "hj_disagree" in r:
            ok = r["ours_disagree"] <= r["hj_disagree"]
            print(f"targets {r['problem']}: disagreement {r['ours_disagree']:.5f} vs hj {r['hj_disagree']:.5f} "
                  f"(<= hj: {'met' if ok else 'NOT met'})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problems", default=",".join(PROBLEMS), help=f"comma-separated subset of {list(PROBLEMS)}")
    parser.add_argument("--hj-python", default=None, help="interpreter with hj_reachability 0.7.0 (else hj is skipped)")
    parser.add_argument("--threads", type=int, default=1, help="cores both programs are pinned to (and our --threads)")
    parser.add_argument("--no-reference", action="store_true", help="skip the finer reference solves")
    parser.add_argument("--reference-dir", default=None, help="keep (and reuse) the reference solves here")
    parser.add_argument("--keep-hj", action="store_true",
                        help="keep hj's values, time and memory in --reference-dir and reuse them (hj is not rerun)")
    parser.add_argument("--dissipation", default=DISSIPATION, choices=("node", "local", "global"),
                        help="our solve's Lax-Friedrichs rule (solve-grid's default: node)")
    parser.add_argument("--boundary", default="linear", choices=("linear", "away", "constant"),
                        help="our ghost-node rule (solve-grid's default: linear; away is hj's)")
    parser.add_argument("--repeat", type=int, default=2,
                        help="interleaved repeats of each process (ours cold, ours warm, hj); the fastest is kept")
    parser.add_argument("--crossover", action="store_true", help="measure the costs behind solver.compile: auto")
    parser.add_argument("--hj-worker", help=argparse.SUPPRESS)
    parser.add_argument("--crossover-worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.hj_worker:
        return hj_worker(args.hj_worker)
    if args.crossover_worker:
        return crossover_worker(args.crossover_worker)
    if args.crossover:
        return crossover(args.threads)
    if args.keep_hj and not args.reference_dir:
        parser.error("--keep-hj keeps hj's values in --reference-dir: give one")
    args.hj_version = None
    if args.hj_python and not Path(args.hj_python).exists():
        print(f"hj_reachability: {args.hj_python} does not exist; hj columns skipped")
        args.hj_python = None
    if args.hj_python:
        check = subprocess.run([args.hj_python, "-c", "import hj_reachability, jax; print(hj_reachability.__version__)"],
                               capture_output=True, text=True)
        if check.returncode != 0:
            print(f"hj_reachability: not importable under {args.hj_python}; hj columns skipped")
            args.hj_python = None
        else:
            args.hj_version = check.stdout.strip()
            print(f"hj_reachability {args.hj_version} under {args.hj_python}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    print(f"{os.cpu_count()} cores, load average {load[0]:.1f} at start; both programs pinned to "
          f"{args.threads or 'all'} core(s); whole processes, wall clock")
    tmp = Path(tempfile.mkdtemp(prefix="bench_grid_"))
    rows = []
    for key in args.problems.split(","):
        start = time.perf_counter()
        rows.append(bench_problem(key, args, tmp))
        print(f"{key}: measured in {time.perf_counter() - start:.0f} s", flush=True)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    print_table(rows)
    print(f"load average {load[0]:.1f} at the end (other users share these cores: compare ratios, not seconds)")


if __name__ == "__main__":
    main()
