"""Safety under sample and hold on an unmodified gymnasium env (default: MuJoCo's cart-pole).

The env holds each action for ``dt`` (0.04 s for ``InvertedPendulum-v5``). Pipeline:

1. data only through the gymnasium adapter (``set_state`` resets over the declared box, random actions
   held for two steps, central-difference labels, so contact with the slider's rail ends is left out);
2. the ensemble; bounds ours (alpha = gamma = 3), mean dynamics and calibrated (held-out calibration);
3. the discrete-time robust value on the grid over ``holds`` holds (ours: the recommended checkpoint;
   mean; calibrated), the continuous-time grid value for comparison (its least-restrictive filter
   evaluated once a hold), and ours with the neural solver (continuous time), its level certified for the
   hold (raised until held-control worst-case rollouts on the learned model avoid failure) and filtered by
   the one-step look-ahead on its tabulation;
4. closed loop in the unmodified env: ``episodes`` of ``steps`` env steps from starts inside each set,
   set through MuJoCo's state, under each nominal policy, unfiltered and filtered, all episodes of a row
   stepped together (:mod:`.gym_episodes`).
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..checkpoints import load_value
from ..errors import ConfigError
from ..evaluate.closed_loop import inside_starts, summarise
from ..files import write_json
from ..filter import SafetyFilter
from ..filter.discrete import DiscreteSafetyFilter
from ..filter.hold_margin import hold_margin
from ..filter.invariance import set_invariance
from ..grid import Grid
from ..grid.value import GridValue
from ..grid.discrete import DiscreteSettings, solve_discrete
from ..grid.discrete_boxes import candidate_controls
from ..grid.discrete_value import DiscreteGridValue
from ..gym import GymPlant
from ..gym.collect import collect_transitions
from ..gym.env import EnvState, env_dt, is_mujoco, make_env
from ..systems import make_system
from ..uncertainty import BoundsConfig, build_uncertain_model
from ..uncertainty.calibrated import calibrated_bounds
from ..uncertainty.coverage import coverage_table
from .common import calibration_entry, device_arguments, load_solve, plain_config, solve_on_grid
from .gym_config import GymStudyConfig
from .gym_episodes import BatchPolicy, run_episodes
from .gym_figures import plot_episode_pair, plot_set_slice
from .gym_neural import certified_invariance, held_set, neural_sets, share_points

FILTERS = ("mean_filter", "ours_grid_filter", "ours_neural_filter", "ours_continuous_filter", "calibrated_grid_filter")


def solve_held(model, system, grid: Grid, cfg: GymStudyConfig, dt: float) -> DiscreteGridValue:
    """The discrete-time (sample-and-hold) robust value of ``model`` over ``cfg.holds`` holds of ``dt``."""
    settings = DiscreteSettings(dt=dt, substeps=cfg.substeps, controls_per_axis=cfg.controls_per_axis)
    sol = solve_discrete(model, system.failure, grid, settings, cfg.holds, save_every=cfg.reserve_every or None,
                         device="cpu")
    return DiscreteGridValue.from_solution(sol, grid, system.describe(), system.controls, system.domain,
                                           {"model": model.name, "holds": cfg.holds, "solve": sol.diagnostics(),
                                            **calibration_entry(model)})


def run_gym_study(cfg: GymStudyConfig, out: str | Path, log=print) -> dict:
    """Run the study; write ``metrics.json``, ``sets.png``, ``episode.png`` and the value checkpoints
    (``robust_grid.npz``, the recommended one; ``mean_grid.npz``; ``calibrated_grid.npz``;
    ``continuous_grid.npz``; ``robust_neural.ckpt``) into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started, times = time.perf_counter(), {}
    system = make_system(declaration=cfg.declaration())
    collection = replace(cfg.collection, env=cfg.env, seed=cfg.seed)
    env = make_env(cfg.env, collection.kwargs)  # the closed loop's env, checked before anything is collected
    try:
        _check_fits(cfg, system, env)
    except Exception:
        env.close()
        raise
    reused = _check_reuse(cfg, out)

    def lap(name: str, since: float) -> float:
        times[name] = time.perf_counter() - since
        return time.perf_counter()

    t = time.perf_counter()
    data = collect_transitions(system, collection)
    calibration = collect_transitions(system, replace(collection, samples=cfg.calibration_samples, seed=cfg.seed + 1))
    heldout = collect_transitions(system, replace(collection, samples=2000, seed=cfg.seed + 2))
    off = collect_transitions(system, replace(collection, samples=2000, seed=cfg.seed + 3, reset="env", run_steps=200))
    dt = env_dt(env)
    log(f"data: {len(data)} transitions of {cfg.env} (hold dt = {dt} s)")
    t = lap("data_s", t)

    if "ensemble.ckpt" in reused:
        from ..ensemble import load_ensemble
        ensemble = load_ensemble(out / "ensemble.ckpt")
    else:
        from ..ensemble.train import train_ensemble
        ensemble, trainer = train_ensemble(data, cfg.ensemble, cfg.trainer, seed=cfg.seed)
        trainer.save_checkpoint(out / "ensemble.ckpt")
    t = lap("ensemble_s", t)
    bounds = dict(ensemble=None, alpha=cfg.alpha, gamma=cfg.gamma)
    models = {"ours": build_uncertain_model(system, BoundsConfig(kind="ours", **bounds), ensemble),
              "mean": build_uncertain_model(system, BoundsConfig(kind="mean", **bounds), ensemble),
              "calibrated": calibrated_bounds(ensemble, system, calibration, cfg.calibration_level, training=data,
                                            floor_rule=cfg.calibration_floor_rule)}
    metrics: dict = {"config": plain_config(cfg), "env": cfg.env, "dt": dt,
                     "calibration": models["calibrated"].info["calibration"],
                     "data": {"samples": len(data), "labels": data.meta["collection"]["labels"]},
                     "coverage": coverage_table(models, {"set_state resets over the box (as training)": heldout,
                                                         "env resets, long runs (off distribution)": off})}

    if cfg.grid_shape:
        grid = Grid.from_domain(system.domain, cfg.grid_shape)
        values, filters = _grid_sets(models, system, grid, cfg, dt, out, reused, metrics, lap, log)
        points = grid.points()
    else:  # above 4-D: the held neural fits are the sets
        grid = None
        values, filters = neural_sets(models, system, cfg, dt, out, metrics, lap, log)
        points = share_points(system, 200_000, cfg.seed)
    t = time.perf_counter()
    metrics["safe_share"] = {k: float((v.value(points).numpy() > v.level).mean()) for k, v in values.items()}

    plant = GymPlant(env, EnvState(env, "auto", system.state_dim))
    fail = lambda x: system.failure_np(np.asarray(x, np.float64))[0]  # noqa: E731
    rng = np.random.default_rng(cfg.seed)
    starts = {name: _starts(f, cfg.episodes, rng) for name, f in filters.items()}
    metrics["starts"] = {name: len(s) for name, s in starts.items()}
    metrics["start_rule"] = ("uniform in the box, kept where V > level and, for a sample-and-hold filter, some "
                             "candidate keeps the worst-case next box above the level")
    metrics["start_states"] = {name: np.asarray(s).tolist() for name, s in starts.items()}
    # How far each discrete-time grid's set still changed over the last 20% of its holds (late_change: near 0 when
    # the horizon was long enough); None for a grid reused from a run that did not record it.
    metrics["grid_solves"] = {name: (v.config or {}).get("solve") for name, v in values.items()
                              if isinstance(v, DiscreteGridValue)}
    measured = certified_invariance(metrics)  # a held neural certificate measured its own filter's set
    metrics["one_step_violations"] = {
        name: measured[name] if name in measured else set_invariance(f, 2000, cfg.seed + 5)[0]
        for name, f in filters.items() if isinstance(f, DiscreteSafetyFilter)}
    metrics["one_step_rule"] = ("share of 2,000 states uniform in each set from which no candidate held control keeps "
                                "the model's worst next value above the level (0: the set is invariant under its "
                                "filter on the learned model; a filter deployed beyond the horizon needs that)")
    main = "ours_grid_filter" if "ours_grid_filter" in filters else "ours_neural_filter"  # the recommended set's
    unfiltered_from = next((n for n in (main, *filters) if len(starts[n])), None)
    metrics["unfiltered_starts_from"] = unfiltered_from
    metrics["policies"] = {}
    for policy in cfg.policies:
        row: dict = {"failure_rate": {}, "intervention_rate": {}, "mean_time_to_failure": {}, "outside_rate": {},
                     "uncertified_rate": {}, "reserve_rate": {}, "outside_box_rate": {}}
        runs = {"unfiltered": (None, starts[unfiltered_from] if unfiltered_from else []),
                **{n: (f, starts[n]) for n, f in filters.items()}}
        for name, (filt, xs) in runs.items():
            if not len(xs):  # an empty set has no start inside it: nothing to measure
                for key in row:
                    row[key][name] = None
                continue
            ref = filt or filters[main]  # the push policy pushes against our value
            pol = BatchPolicy(policy, ref.value_function, [[cfg.seed, i] for i in range(len(xs))])
            checks: dict = {}
            eps = run_episodes(cfg.env, collection.kwargs, system.state_dim, pol, fail, cfg.steps, xs,
                               [cfg.seed * 100_003 + i for i in range(len(xs))], filt, checks=checks)
            s = summarise(eps, dt)
            row["failure_rate"][name], row["mean_time_to_failure"][name] = s["failure_rate"], s["mean_time_to_failure"]
            row["intervention_rate"][name] = s["intervention_rate"] if filt is not None else None
            row["outside_rate"][name] = s["outside_rate"] if filt is not None else None
            for key, per in (("uncertified", "steps"), ("reserve", "steps"), ("outside_box", "boxed")):
                # sample-and-hold filters only; outside_box only where the filter has the model's boxes (a grid's)
                row[f"{key}_rate"][name] = checks[key] / checks[per] if checks.get(per) else None
            row.setdefault("failures", {})[name] = s["failures"]
        metrics["policies"][policy] = row
        log(f"{policy}: failure rates {row['failure_rate']}")
    t = lap("closed_loop_s", t)

    labels = {}
    for key, row in (metrics.get("neural") or {}).items():
        if isinstance(row, dict) and row.get("certified") is False:  # the grid study's row, or each held fit's
            labels[key] = f"{key.replace('_', ', ')} (level raised, NOT certified)"
    if cfg.grid_shape and cfg.neural and not metrics["neural"]["certified"]:
        labels["ours_neural"] = "ours, neural (level raised, NOT certified)"
    plot_set_slice(values, grid, system, out / "sets.png", dims=tuple(cfg.slice_dims), labels=labels or None)
    if len(starts[main]):
        policy = "push" if "push" in cfg.policies else cfg.policies[0]
        metrics["figure_episode"] = plot_episode_pair(plant, filters[main], system, fail, cfg, starts[main][0],
                                                      out / "episode.png", policy=policy)
    lap("figures_s", t)
    metrics["wall_times_s"] = {**times, "total_s": time.perf_counter() - started}
    metrics["reused"] = sorted(reused)  # loaded from an earlier run in out (their times above are load times)
    write_json(out / "metrics.json", metrics)
    log(f"wrote {out / 'metrics.json'} in {metrics['wall_times_s']['total_s']:.0f} s")
    return metrics


def _grid_sets(models: dict, system, grid: Grid, cfg: GymStudyConfig, dt: float, out: Path, reused: set, metrics: dict,
               lap, log) -> tuple[dict, dict]:
    """The discrete-time grid sets (ours, the recommended one; mean; calibrated), the continuous-time grid set
    and, with ``cfg.neural``, ours by the neural solver: the held fit of the discrete-time recursion, validated
    against ours' grid (``cfg.neural_hold``, :func:`~.gym_neural.held_set`), or the continuous-time fit with its
    level certified for the hold (:func:`_neural`)."""
    t = time.perf_counter()
    values = {}
    for name, kind in (("ours_grid", "ours"), ("mean_grid", "mean"), ("calibrated_grid", "calibrated")):
        file = "robust_grid.npz" if name == "ours_grid" else f"{name}.npz"
        if file in reused:
            values[name] = load_value(out / file)
        else:
            values[name] = solve_held(models[kind], system, grid, cfg, dt)
            values[name].save(out / file)
        t = lap(f"{name}_s", t)
        log(f"{name}: discrete-time, {cfg.holds} holds, safe share {(values[name].value_grid > 0).mean():.1%}")
    if "continuous_grid.npz" in reused:
        values["ours_continuous"] = load_solve(out / "continuous_grid.npz").value
    else:
        cont = solve_on_grid(models["ours"], system.failure, grid, system.describe(), cfg.accuracy,
                             cfg.continuous_horizon)
        values["ours_continuous"] = cont.value
        cont.value.save(out / "continuous_grid.npz")
    t = lap("continuous_s", t)

    held = {"outside": "safe", "reserves": cfg.reserve_every > 0}
    filters = {"mean_filter": DiscreteSafetyFilter(values["mean_grid"], **held),
               "ours_grid_filter": DiscreteSafetyFilter(values["ours_grid"], **held),
               "calibrated_grid_filter": DiscreteSafetyFilter(values["calibrated_grid"], **held),
               "ours_continuous_filter": SafetyFilter(values["ours_continuous"], outside="safe")}
    if cfg.neural:
        if cfg.neural_hold:
            same_horizon = cfg.fit_holds == cfg.holds  # a grid of another horizon would mislead the fit's validation
            neural, filters["ours_neural_filter"], metrics["neural"] = held_set(
                models["ours"], system, cfg, dt, reference=values["ours_grid"] if same_horizon else None)
            log(f"neural: held fit over {cfg.fit_holds} holds; {metrics['neural']['certificate']}")
        else:
            neural, filters["ours_neural_filter"] = _neural(models["ours"], system, cfg, dt, values["ours_continuous"],
                                                            grid, metrics, log)
        neural.save(out / "robust_neural.ckpt")
        values["ours_neural"] = neural
        t = lap("neural_s", t)

    return values, filters


def _check_fits(cfg: GymStudyConfig, system, env) -> None:
    """Refuse, before any data is collected, a study this env or system cannot run."""
    if cfg.grid_shape and len(cfg.grid_shape) != system.state_dim:
        raise ValueError(f"study.grid_shape {list(cfg.grid_shape)} has {len(cfg.grid_shape)} dimensions; the system "
                         f"{system.name!r} has {system.state_dim} states (give e.g. --study.grid_shape "
                         f"'{[101] * system.state_dim if system.state_dim <= 2 else [31] * system.state_dim}', or [] "
                         "for the neural sets)")
    if not is_mujoco(env):
        raise ValueError(f"the study starts every episode inside each set through MuJoCo's set_state, and {cfg.env} "
                         "cannot be set to a state; on such an env use the commands instead (collect, fit-ensemble, "
                         "solve-grid --grid.hold, evaluate --start env)")


_REUSABLE = ("ensemble.ckpt", "robust_grid.npz", "mean_grid.npz", "calibrated_grid.npz", "continuous_grid.npz")
# What the reusable files depend on (the neural fit, the episodes and the policies do not change them).
_REUSE_KEYS = ("env", "system", "collection", "calibration_samples", "ensemble", "alpha", "gamma", "calibration_level",
               "calibration_floor_rule", "grid_shape", "holds", "substeps", "controls_per_axis", "reserve_every",
               "continuous_horizon", "accuracy", "seed", "trainer")
# Settings added after runs were first recorded: what a record without them was run with.
_RECORDED_BEFORE = {"calibration_floor_rule": "fixed"}


def _check_reuse(cfg: GymStudyConfig, out: Path) -> set[str]:
    """Record the run's settings in ``out/study_config.json``; with ``cfg.reuse``, the files of an earlier run
    there, made with the same settings of everything they depend on (:data:`_REUSE_KEYS`), that this run
    loads instead of computing."""
    settings = {k: v for k, v in plain_config(cfg).items() if k not in ("neural", "reuse")}
    if isinstance(cfg.system, str):  # a declaration file: what counts is what it declares, not its path
        settings["system"] = cfg.declaration()
    path = out / "study_config.json"
    found: set[str] = set()
    if cfg.reuse and path.exists():
        before = json.loads(path.read_text())
        differ = sorted(k for k in _REUSE_KEYS if before.get(k, _RECORDED_BEFORE.get(k)) != settings.get(k))
        if differ:
            raise ConfigError(f"study.reuse: {out} holds a run with other settings ({', '.join(differ)}); "
                              "use another --out or drop --study.reuse")
        found = {f for f in _REUSABLE if (out / f).exists()}
    write_json(path, settings)
    return found


def _starts(safety_filter, count: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random states inside the filter's set (:func:`inside_starts`: for a sample-and-hold filter, where
    some held candidate is certified), or none if the set is (nearly) empty."""
    try:
        # 2,000 tries of 800 proposals: a set of 0.1% of the box (the double pendulum's) still yields 200 starts.
        return inside_starts(safety_filter, count, rng, tries=2000)
    except ConfigError:
        return np.zeros((0, safety_filter.value_function.state_dim))


def _neural(model, system, cfg: GymStudyConfig, dt: float, reference, grid: Grid, metrics: dict, log):
    """Ours with the neural solver in continuous time (``neural_hold=False``), its level certified for the hold,
    and its filter. Measured on the cart-pole (README): no level is certified, and the filter fails 97-98% of
    episodes; no continuous-time value works at this hold, not even the grid's.

    The level: raised until held-control worst-case rollouts on the learned model (the value's own safety
    controller held for ``dt``) avoid the failure set for ``cfg.holds`` holds from every tested start above
    it (:func:`~robustreach.grid.discrete_certify.certify_sample_and_hold`, empirical). The filter: the
    one-step look-ahead of :class:`DiscreteSafetyFilter` on the neural value tabulated on the study's grid
    (the worst value over each held step's box of the tabulated model); the measured one-hold drop of
    :func:`~robustreach.filter.hold_margin.one_hold_drop` is reported beside it.
    """
    from ..grid.discrete_certify import certify_sample_and_hold
    from ..neural.fit import fit_value

    neural = fit_value(model, system, cfg.continuous_horizon, replace(cfg.value, rollout_holds=0), reference=reference,
                       trainer_kwargs=device_arguments(cfg.trainer), system=system.describe())
    cert = certify_sample_and_hold(neural, model, dt, cfg.certify_samples, steps=cfg.holds, substeps=cfg.substeps,
                                   require="failure", failure=system.failure, seed=cfg.seed)
    neural.level = cert.level
    points = grid.points()
    nodes = neural.value(points).reshape(grid.shape)
    fields = model.fields(points)
    table = GridValue(nodes, grid, fields, system.describe(), system.controls, system.domain,
                      {"tabulated_from": "robust_neural.ckpt"}, horizon=cfg.continuous_horizon, level=cert.level)
    candidates = candidate_controls(system.controls, cfg.controls_per_axis)
    filt = DiscreteSafetyFilter(table, outside="safe", dt=dt, candidates=candidates.numpy(), substeps=cfg.substeps)
    gen = torch.Generator().manual_seed(cfg.seed)
    lo, hi = (torch.as_tensor(b, dtype=torch.float32) for b in neural.solved_box())
    x = lo + (hi - lo) * torch.rand(20 * cfg.certify_samples, system.state_dim, generator=gen)
    v = neural.value(x)
    near = x[(v > neural.level) & (v < neural.level + 0.1 * float(v.abs().max()))][: cfg.certify_samples]
    drop = hold_margin(neural, model, dt, near, candidates, cfg.substeps, safety_factor=1.0)
    metrics["neural"] = {"certificate": cert.describe(), "level": cert.level, "certified": cert.certified,
                         "one_hold_drop": drop, "filter": "one-step look-ahead on the value tabulated on the grid",
                         "train_time_s": neural.info.get("train_time_s")}
    log(f"neural: {cert.describe()}; largest measured one-hold drop {drop:.4f}")
    return neural, filt


__all__ = ["run_gym_study", "GymStudyConfig", "FILTERS", "solve_held"]
