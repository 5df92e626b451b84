"""Latency and throughput of SafetyFilter.filter for a grid and a neural checkpoint.

Targets (issue 5, this 2-core CPU): one call on one state <= 50 us (grid) and <= 500 us (neural);
>= 1,000,000 states/s on a batch of 100,000 (grid). A neural checkpoint above 4 dims: <= 1 ms (issue 13). Each figure is the median of many
``time.perf_counter`` measurements. Without a shipped checkpoint the script builds a stand-in of the
same kind (a solved true-pendulum grid; an untrained value network of the default architecture, whose
latency does not depend on its weights) and says so.

    .venv/bin/python scripts/bench_filter.py [--grid PATH] [--neural PATH] [--repeats 2000]
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from robustreach.filter import SafetyFilter
from robustreach.systems import InvertedPendulum
from robustreach.uncertainty.model import system_model

ROOT = Path(__file__).resolve().parents[1]
GRID_CKPT = ROOT / "checkpoints" / "pendulum" / "robust_grid.npz"
NEURAL_CKPT = ROOT / "checkpoints" / "pendulum" / "robust_neural.ckpt"
TARGETS = {"grid": 50e-6, "neural": 500e-6}
HIGH_DIM_NEURAL_TARGET = 1e-3  # issue 13: a neural checkpoint above 4 dims (e.g. the 6-D double pendulum's)
BATCH_TARGET = 1e6


def standin_grid(tmp: Path, nodes: int) -> Path:
    from robustreach.grid import Grid, SolverSettings, solve_brt
    from robustreach.grid.value import GridValue

    system = InvertedPendulum()
    grid = Grid.from_domain(system.domain, nodes)
    sol = solve_brt(system_model(system), system.failure, grid, SolverSettings.preset("medium", compile=False), 0.7,
                    device="cpu", progress=False)
    return GridValue.from_solution(sol, grid, system.describe(), system.controls, system.domain).save(tmp / "grid.npz")


def standin_neural(tmp: Path) -> Path:
    from robustreach.neural.networks import NetworkConfig, ValueNetwork
    from robustreach.neural.value import NeuralValue

    system = InvertedPendulum()
    torch.manual_seed(0)
    net = ValueNetwork(NetworkConfig(), system.domain, horizon=0.7, scale=2.0)
    return NeuralValue.from_model(net, system_model(system), system).save(tmp / "neural.ckpt")


def median_seconds(fn, repeats: int, warmup: int = 50) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def states_in_and_out(f: SafetyFilter, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A state where the filter passes the nominal control and one where it intervenes."""
    x = f.value_function.domain.sample(count, torch.Generator().manual_seed(seed)).double().numpy()
    safe = f.is_safe(x)
    if safe.all() or not safe.any():
        raise SystemExit("the checkpoint's safe set is empty or everything; cannot pick test states")
    return x[safe][0], x[~safe][0]


def bench(label: str, path: Path, kind: str, repeats: int, batch: int) -> list[tuple[str, float, str]]:
    rows = []
    f = SafetyFilter.from_checkpoint(path)
    smooth = SafetyFilter.from_checkpoint(path, mode="smooth", margin=1.0)
    m = f.value_function.controls.dim
    x_in, x_out = states_in_and_out(f, 200_000)  # a 6-D certified set holds ~0.1% of the box
    u = np.zeros(m)
    xt, ut = torch.tensor(x_in), torch.zeros(m)
    target = TARGETS[kind]
    if kind == "neural" and f.value_function.state_dim > 4:
        target = HIGH_DIM_NEURAL_TARGET
    for name, fn in [
        ("filter, 1 state, passes nominal (numpy)", lambda: f.filter(x_in, u)),
        ("filter, 1 state, intervenes (numpy)", lambda: f.filter(x_out, u)),
        ("filter, 1 state, torch in/out", lambda: f.filter(xt, ut)),
        ("smooth filter, 1 state (numpy)", lambda: smooth.filter(x_out, u)),
    ]:
        sec = median_seconds(fn, repeats)
        verdict = "(no target)"
        if "smooth" not in name:
            verdict = ("meets" if sec <= target else "MISSES") + f" <= {target * 1e6:.0f} us"
        rows.append((f"{label}: {name}", sec * 1e6, f"us   {verdict}"))
    g = np.random.default_rng(1)
    X = f.value_function.domain.sample(batch, torch.Generator().manual_seed(2)).double().numpy()
    lo, hi = np.array(f.value_function.controls.lo), np.array(f.value_function.controls.hi)
    U = g.uniform(lo, hi, size=(batch, m))
    reps = max(3, min(15, repeats // 200))
    for name, filt in [("switch", f), ("smooth", smooth)]:
        sec = median_seconds(lambda: filt.filter(X, U), reps, warmup=1)
        rate = batch / sec
        note = ""
        if kind == "grid" and name == "switch":
            note = ("meets" if rate >= BATCH_TARGET else "MISSES") + f" >= {BATCH_TARGET:,.0f} states/s"
        rows.append((f"{label}: {name} filter, batch of {batch:,}", rate, f"states/s   {note}"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=Path, default=GRID_CKPT, help="grid .npz checkpoint (default: the shipped one)")
    ap.add_argument("--neural", type=Path, default=NEURAL_CKPT,
                    help="neural .ckpt checkpoint (default: the shipped one)")
    ap.add_argument("--repeats", type=int, default=2000, help="single-state calls measured per figure")
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--grid-nodes", type=int, default=201, help="nodes a dim of the stand-in grid")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the neural batch uses them)")
    args = ap.parse_args()
    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    print(f"CPU: {os.cpu_count()} cores visible, load average {os.getloadavg()[0]:.2f}; torch threads {args.threads}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        grid_path, neural_path = args.grid, args.neural
        if not grid_path.exists():
            print(f"note: no grid checkpoint at {grid_path}; solving a {args.grid_nodes}^2 true-pendulum stand-in")
            grid_path = standin_grid(Path(tmp), args.grid_nodes)
        rows += bench("grid", grid_path, "grid", args.repeats, args.batch)
        try:
            if not neural_path.exists():
                print(f"note: no neural checkpoint at {neural_path}; timing an untrained stand-in of the default "
                      "architecture (latency does not depend on the weights)")
                neural_path = standin_neural(Path(tmp))
            rows += bench("neural", neural_path, "neural", max(200, args.repeats // 4), args.batch)
        except ImportError as err:
            print(f"note: neural part skipped ({err})")
    width = max(len(r[0]) for r in rows)
    for name, figure, unit in rows:
        print(f"{name:<{width}}  {figure:>12,.1f} {unit}")


if __name__ == "__main__":
    main()
