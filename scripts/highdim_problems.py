"""The high-dimensional neural benchmarks' problems: products of 2-D copies with their exact references.

Shared by ``bench_highdim.py`` and ``make_highdim_checkpoints.py``. Copies (all over T = 0.7 s):

- ``pendulum``: exactly the shipped robust pendulum (``checkpoints/pendulum/ensemble.ckpt``, learned ensemble
  bounds alpha = gamma = 3); its reference is the shipped 201 x 201 grid ``checkpoints/pendulum/robust_grid.npz``.
- ``pendulum_b``, ``pendulum_c``: pendulums with other constants and synthetic state-dependent bounds.
- ``di_a``, ``di_b``: double integrators with other constants and synthetic bounds.

Every copy other than the shipped one is solved on a 201 x 201 grid (WENO5, TVD-RK3) for its reference;
``V_ref(x) = min_i V_i(x_i)`` is exact for the product (DESIGN.md section 7).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HORIZON = 0.7
# The certificate of both scripts (session 20): 40,000 tuning and 40,000 verification states (at 4-D, 10,000 + 10,000
# left 1 false-safe state among the 10^5 near-boundary ones; 40,000 + 40,000 none: level 0.052, certified IoU 0.849) and
# 20,000 tuning states a round proposed near the set's known states (at 10-D, where the set is 0.0055% of the box,
# uniform tuning left 2 near-boundary false-safe states; with the proposals none: level 0.191 -> 0.218)
CERTIFY_SAMPLES = 40_000
TUNE_PROPOSALS = 20_000
# and 20,000 more a round proposed near the failing and closest-to-failing states tested so far (session 22: at 6-D a
# certified level had kept 1 false-safe state of the 10^5 near-boundary ones, a failure of its own rollouts)
TUNE_FALSIFY = 20_000
PROBLEMS = {
    2: ["pendulum"],
    4: ["pendulum", "di_a"],
    6: ["pendulum", "pendulum_b", "di_a"],
    10: ["pendulum", "pendulum_b", "di_a", "di_b", "pendulum_c"],
    "pendulum_x3": ["pendulum", "pendulum", "pendulum"],
}


@dataclass
class Copy:
    system: object
    model: object
    reference: object  # a GridValue of the copy


def _copy(name: str, grid_nodes: int = 201) -> Copy:
    from robustreach.checkpoints import load_value
    from robustreach.grid import Grid, GridValue, SolverSettings, solve_brt
    from robustreach.neural.fields import tabulated_model
    from robustreach.neural.synthetic import synthetic_robust_model
    from robustreach.systems import DoubleIntegrator, InvertedPendulum
    from robustreach.uncertainty import BoundsConfig, build_uncertain_model

    if name == "pendulum":
        system = InvertedPendulum()
        model = build_uncertain_model(system, BoundsConfig(kind="ours", ensemble=str(ROOT / "checkpoints/pendulum/ensemble.ckpt"),
                                                           alpha=3.0, gamma=3.0))
        # The ensemble's fields through the 201 x 201 table the checkpoint stores: equal on the grid's
        # nodes, and interpolated in between as the grid solver does (seconds, not minutes, for the pool).
        return Copy(system, tabulated_model(model, 201), load_value(ROOT / "checkpoints/pendulum/robust_grid.npz"))
    if name == "pendulum_b":
        system = InvertedPendulum(mass=0.6, length=0.9, friction=0.15, max_torque=0.3)
        model = synthetic_robust_model(system, d1=0.4, d2=0.3)
    elif name == "pendulum_c":
        system = InvertedPendulum(mass=0.45, length=1.1, friction=0.05, max_torque=0.22)
        model = synthetic_robust_model(system, d1=0.3, d2=0.4)
    elif name == "di_a":
        system = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)
        model = synthetic_robust_model(system, d1=0.15, d2=0.2, grow_dim=1)
    elif name == "di_b":
        system = DoubleIntegrator(max_accel=0.6, bound=0.8, extent=2.0)
        model = synthetic_robust_model(system, d1=0.1, d2=0.25, grow_dim=1)
    else:
        raise ValueError(f"unknown copy {name!r}")
    grid = Grid.from_domain(system.domain, grid_nodes)
    settings = SolverSettings(upwind="weno5", integrator="tvd_rk3", compile=False)
    sol = solve_brt(model, system.failure, grid, settings, HORIZON, device="cpu", progress=False)
    ref = GridValue.from_solution(sol, grid, system.describe(), system.controls, system.domain,
                                  {"bounds": model.name, "horizon": HORIZON})
    return Copy(system, model, ref)


def product_problem(key):
    """``(system, model, reference)`` of the product named by ``key`` (a dimension or ``pendulum_x3``)."""
    from robustreach.systems.product import ProductSystem
    from robustreach.value.product import ProductValue, product_model

    cache: dict[str, Copy] = {}
    for name in PROBLEMS[key]:
        if name not in cache:  # copies of one kind share one model (and one field table)
            cache[name] = _copy(name)
    copies = [cache[name] for name in PROBLEMS[key]]
    system = ProductSystem([c.system for c in copies])
    model = product_model([c.model for c in copies])
    reference = ProductValue([c.reference for c in copies], info={"copies": PROBLEMS[key]})
    return system, model, reference


def scoring_sets(reference, random: int, band_count: int, band: float, seed: int = 0):
    """``{"random": Reference, "boundary": Reference}``: uniform states and states with ``|V_ref| < band``."""
    import torch

    from robustreach.neural.validation import Reference

    g = torch.Generator().manual_seed(seed)
    x = reference.domain.sample(random, generator=g)
    sets = {"random": Reference(x.double().numpy(), reference.value(x).double().numpy(), reference)}
    if band_count:
        xb = reference.sample_band(band_count, band, g)
        sets["boundary"] = Reference(xb.double().numpy(), reference.value(xb).double().numpy(), reference)
    return sets


def recipe(key, steps: int, **overrides):
    """The neural solver's settings for a product (boundary sampling on half of each batch).

    Above 2-D: Adam at 3e-4 (not the 2-D pendulum's 1e-3) and a value floor of 0.3 (the exact value of
    ``max(l, -0.3)``: same zero level set, flat deep in the BRT). At 1e-3 the 4-D and 6-D fits diverge
    during the time curriculum (training loss 0.42 -> 0.57) into a safe set far too large (4-D, 2,000
    steps: IoU 0.18, 82% false-safe; 3e-4: 0.86, 0.4%); gradient clipping at 1.0 does not prevent it. The
    rate was chosen on the held-out VI residual (no reference): 6-D, 3,000 steps with the floor, 1e-3
    clipped 0.111, 3e-4 0.093, 5e-4 0.083; but 5e-4 over 12,000 steps diverged the same way (6-D IoU
    0.026, 97% false-safe), while 3e-4 held over 8,000 steps (no floor: IoU 0.51, 1.5%). The grid's
    conservative edges were not the cause: the copies' zero level sets do not depend on them
    (tests/test_neural_product.py). bench_highdim.py with this recipe, one thread, load 2-3: 4-D 4,000
    steps IoU 0.880, false-safe 0.20%, certified 0.781; 6-D 12,000 steps IoU 0.611, 4.6%, certified
    0.271; 10-D 8,000 steps diverged at 3e-4 too (2.3% of the box safe against 0.0085%: IoU 0.003).

    Since session 14, products also take one head per copy at Adam 2e-4 and the network's own saddle-rollout
    outcomes as targets next to the residual (weight 2, every 100 steps, pessimism 0.7;
    :mod:`robustreach.neural.rollout_targets`). 6-D, 16,000 steps, one thread beside another run: IoU 0.917,
    false-safe 0.52%, band IoU 0.634, certified IoU 0.702 (0 / 3 false-safe), fit 23.2 min; the same without the
    targets at 24,000 steps: IoU 0.768, false-safe 0.506%, band IoU 0.455, certified 0.294 (0 / 0).

    Session 16: rollouts every 50 steps instead of 100. 6-D, 16,000 steps, one thread beside another run, seeds
    0 / 1: false-safe 0.326% / 0.516% against 1.00% / 0.896%, IoU 0.919 / 0.925 against 0.917 / 0.926.

    Session 17: four times the rollout labels a step (``rollout_batch`` 4,096, ``rollout_starts`` 1,024 instead of
    1,024 and 512). 6-D, 16,000 steps, one thread beside another run, seeds 0 / 1: IoU 0.943 / 0.942 against
    0.919 / 0.925, false-safe 0.506% / 0.444%, band IoU 0.710 / 0.710 against 0.653 / 0.666; fit 15.7 min.
    """
    from robustreach.neural import ValueTrainingConfig

    high = ({"lr": 2e-4, "value_floor": 0.3, "heads": "parts", "rollout_weight": 2.0, "rollout_every": 50,
             "rollout_pessimism": 0.7, "rollout_batch": 4096, "rollout_starts": 1024}
            if len(PROBLEMS.get(key, ())) > 1 else {})  # products of 2-D copies
    base = dict(steps=steps, batch_points=4096, pool_size=200_000, sampling="boundary",
                residual_fraction=0.5, residual_candidates=32768, residual_keep=0.25, residual_refresh_every=50,
                validation_interval=steps, table_resolution=201, compile=True, **high)
    return ValueTrainingConfig(**{**base, **overrides})


def score(value, sets: dict, level: float = 0.0) -> dict:
    """Set metrics of ``{V_net > level}`` against each scoring set, plus the false-safe count."""
    import numpy as np
    import torch

    from robustreach.neural.validation import safe_set_metrics

    out = {}
    for name, ref in sets.items():
        v = value.value(torch.as_tensor(ref.states, dtype=torch.float32)).double().numpy()
        m = safe_set_metrics(v, ref.value, level)
        m["false_safe_count"] = int(np.sum((v > level) & (ref.value <= 0)))
        m["safe_count"], m["reference_safe_count"] = int(np.sum(v > level)), int(np.sum(ref.value > 0))
        out[name] = m
    return out


def filter_latency_us(value, calls: int = 2000, seed: int = 0) -> float:
    """Median wall time of one ``SafetyFilter.filter`` call on one state (numpy in, numpy out)."""
    import time

    import numpy as np

    from robustreach.filter import SafetyFilter

    filt = SafetyFilter(value)
    g = np.random.default_rng(seed)
    lo, hi = np.array(value.domain.lo), np.array(value.domain.hi)
    xs = g.uniform(lo, hi, size=(calls, value.domain.dim))
    u = np.zeros(value.controls.dim)
    times = []
    for x in xs:
        t = time.perf_counter()
        filt.filter(x, u)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e6)
