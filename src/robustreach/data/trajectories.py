"""Users' own trajectory logs (``.csv`` / ``.npz``) turned into transitions by finite differences.

Every error names the file and, for a CSV, the file's line number (the header is line 1); for an
``.npz`` it names the element index of the arrays. Loading also checks what parses but is wrong:

* time gaps: a step longer than ``max_gap_factor`` times the median step (a logger paused, two runs
  pasted together) splits the trajectory there, so no label differences across the gap;
* controls far outside the system's box and states far outside its domain (non-periodic dims):
  refused (``out_of_bounds: error``, the default), dropped (``drop``: the rows go and the trajectory
  is split around them) or kept (``keep``). What was split or dropped is in ``meta["load_report"]``
  and is also issued as one ``UserWarning`` line.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from ..systems.base import ControlBox, StateDomain
from .dataset import DataError, TransitionDataset
from .readers import read_columns


def finite_difference_transitions(times: np.ndarray, states: np.ndarray, controls: np.ndarray,
                                  periodic: Sequence[bool] = (), domain: StateDomain | None = None,
                                  source: str = "<trajectory>", row_offset: int = 0,
                                  lines: np.ndarray | None = None, window: int = 1) -> TransitionDataset:
    """Finite-difference labels of one sampled trajectory under zero-order-hold controls.

    ``states (T, n)`` are sampled at ``times (T,)``; ``controls`` hold ``(T-1, m)`` or ``(T, m)`` (the last
    is ignored) and act on ``[t_k, t_{k+1})``. ``window = 1``: midpoint forward differences, the label
    ``(x_{k+1} - x_k) / dt_k`` at the midpoint state (second-order accurate for a held control).
    ``window = w > 1``: central differences over ``w`` samples each side, the label
    ``(x_{k+w} - x_{k-w}) / (t_{k+w} - t_{k-w})`` at the sample ``x_k``, kept only where one control is held
    over all of ``[t_{k-w}, t_{k+w})`` (at evenly spaced samples still second order, with an error of
    ``(w dt)^2 / 6`` times the third derivative). Why: white measurement noise of std ``s`` on the states puts ``s sqrt(2) / dt`` of noise on a
    forward label and ``s sqrt(2) / (2 w dt)`` on a central one, and bounds calibrated on the labels must
    cover that noise as if it were model error; the price is the labels within ``w`` samples of a control
    switch or an end. Periodic dimensions are unwrapped before differencing, so a heading crossing +-pi
    gives the right rate.

    Errors name sample ``row_offset + k``, or ``lines[k]`` (a file's line numbers) when given.
    """
    times, states, controls = np.asarray(times, float), np.asarray(states, float), np.asarray(controls, float)

    def where(k: int) -> str:
        return f"line {int(lines[k])}" if lines is not None else f"row {row_offset + k}"

    if len(times) < 2:
        raise DataError(f"{source}: a trajectory needs at least 2 samples, {where(0)} starts one with {len(times)}")
    dt = np.diff(times)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0])
        raise DataError(f"{source}: time does not increase (dt = {dt[k]:g} <= 0) at {where(k + 1)}")
    x = states.copy()
    period = None
    if domain is not None and any(periodic):
        lo, hi = np.asarray(domain.lo), np.asarray(domain.hi)
        period = hi - lo
        for i, p in enumerate(periodic):
            if p:
                x[:, i] = np.unwrap(x[:, i], period=period[i])
    if window < 1:
        raise ValueError(f"window must be at least 1 sample, got {window}")
    if window == 1:
        xdot = np.diff(x, axis=0) / dt[:, None]
        at = 0.5 * (x[1:] + x[:-1])
        u = controls[: len(at)]
    else:
        held = controls[: len(times) - 1].reshape(len(times) - 1, -1)
        if len(held) < 2 * window:
            return TransitionDataset(np.zeros((0, x.shape[1])), np.zeros((0, held.shape[1])), np.zeros((0, x.shape[1])),
                                     {"source": source})
        spans = np.lib.stride_tricks.sliding_window_view(held, 2 * window, axis=0)  # (T - 2w, m, 2w)
        one = (spans == spans[..., :1]).all(axis=(1, 2))  # one control over [t_{k-w}, t_{k+w})
        k = np.flatnonzero(one) + window
        xdot = (x[k + window] - x[k - window]) / (times[k + window] - times[k - window])[:, None]
        at, u = x[k].copy(), held[k]
    if period is not None:
        for i, p in enumerate(periodic):
            if p:
                at[:, i] = domain.lo[i] + np.mod(at[:, i] - domain.lo[i], period[i])
    return TransitionDataset(at, u, xdot, {"source": source})


@dataclass
class TrajectoryFileConfig:
    """Where the columns of a user's trajectory file are, and what to do with suspicious rows.

    Args:
        path: a ``.csv`` with a header row, or a ``.npz`` with one array per column name.
        time: name of the time column [s].
        states: names of the state columns, in the system's state order.
        controls: names of the control columns.
        trajectory: optional column identifying separate trajectories (a new id starts a new one).
        derivatives: optional names of measured state-derivative columns; if given, no differencing.
        min_samples: fewer transitions than this is an error.
        max_gap_factor: split a trajectory where a time step exceeds this multiple of the file's median
            step (0: never split).
        control_tolerance: a control is far outside the box beyond this fraction of the box's width.
        state_tolerance: a state is far outside the domain beyond this fraction of its width
            (periodic dims are never out).
        out_of_bounds: ``error`` refuses such rows, ``drop`` removes them (reported), ``keep`` keeps them
            (reported).
    """

    path: str = ""
    time: str = "t"
    states: list[str] = field(default_factory=list)
    controls: list[str] = field(default_factory=list)
    trajectory: str | None = None
    derivatives: list[str] | None = None
    min_samples: int = 10
    max_gap_factor: float = 5.0
    control_tolerance: float = 0.1
    state_tolerance: float = 0.5
    out_of_bounds: Literal["error", "drop", "keep"] = "error"


def _far_outside(values: np.ndarray, lo: Sequence[float], hi: Sequence[float], tolerance: float,
                 exempt: Sequence[bool] = ()) -> np.ndarray:
    """Rows with a component beyond ``[lo - tol * w, hi + tol * w]`` (w: the width), ``(N,)`` bool."""
    lo_, hi_ = np.asarray(lo, float), np.asarray(hi, float)
    width = hi_ - lo_
    bad = (values < lo_ - tolerance * width) | (values > hi_ + tolerance * width)
    if len(exempt):
        bad[:, np.asarray(exempt, bool)] = False
    return bad.any(1)


def _bounds_check(config: TrajectoryFileConfig, S: np.ndarray, U: np.ndarray, where, path: Path,
                  domain: StateDomain | None, controls: ControlBox | None) -> tuple[np.ndarray, dict]:
    """The rows to drop (empty unless ``out_of_bounds: drop``) and what was found."""
    report: dict = {}
    drop = np.zeros(len(S), bool)
    checks = []
    if controls is not None:
        checks.append(("controls", U, controls.lo, controls.hi, config.control_tolerance, (), "the control box"))
    if domain is not None:
        checks.append(("states", S, domain.lo, domain.hi, config.state_tolerance, domain.periodic, "the state domain"))
    for name, values, lo, hi, tol, exempt, label in checks:
        bad = _far_outside(values, lo, hi, tol, exempt)
        if not bad.any():
            continue
        rows = np.flatnonzero(bad)
        first = int(rows[0])
        found = (f"{len(rows)} rows with {name} far outside {label} [{list(lo)}, {list(hi)}] (more than "
                 f"{tol:g} of its width beyond it), first at {where(first)}: {values[first].tolist()}")
        if config.out_of_bounds == "error":
            raise DataError(f"{path}: {found}; check the columns' units, or set out_of_bounds: drop (or keep)")
        report[f"{name}_out_of_bounds"] = {"rows": int(len(rows)), "first": where(first),
                                           "action": "dropped" if config.out_of_bounds == "drop" else "kept"}
        if config.out_of_bounds == "drop":
            drop |= bad
    return drop, report


def _pieces(t: np.ndarray, ids: np.ndarray, drop: np.ndarray, factor: float, where, path: Path
            ) -> tuple[list[np.ndarray], dict]:
    """Index arrays of the pieces to difference: trajectories split at gaps and around dropped rows."""
    same = ids[1:] == ids[:-1]
    dt = np.diff(t)
    inside = same & ~drop[1:] & ~drop[:-1]
    bad_order = np.flatnonzero(inside & (dt <= 0))
    if len(bad_order):
        k = int(bad_order[0])
        raise DataError(f"{path}: time does not increase (dt = {dt[k]:g} <= 0) at {where(k + 1)}")
    report: dict = {}
    cut = ~inside
    if factor > 0 and inside.any():
        median = float(np.median(dt[inside]))
        gaps = inside & (dt > factor * median)
        if gaps.any():
            k = int(np.flatnonzero(gaps)[0])
            report["gaps_split"] = {"count": int(gaps.sum()), "first": where(k + 1),
                                    "median_step": median, "threshold": factor * median}
            cut |= gaps
    starts = np.r_[0, np.flatnonzero(cut) + 1]
    ends = np.r_[starts[1:], len(t)]
    pieces = [np.arange(a, b) for a, b in zip(starts, ends)]
    pieces = [p[~drop[p]] for p in pieces]
    short = [p for p in pieces if len(p) == 1]
    if short:
        report["single_samples_skipped"] = {"count": len(short), "first": where(int(short[0][0]))}
    return [p for p in pieces if len(p) >= 2], report


def load_trajectories(config: TrajectoryFileConfig, domain: StateDomain | None = None,
                      controls: ControlBox | None = None) -> TransitionDataset:
    """Read a user's trajectory file into a :class:`TransitionDataset` (finite differences unless derivatives given).

    ``domain`` and ``controls`` (the system's) enable the wrap of periodic dims and the out-of-bounds
    checks; without them those checks are skipped.
    """
    path = Path(config.path)
    if not path.exists():
        raise DataError(f"{path}: no such trajectory file")
    if not config.states or not config.controls:
        raise DataError(f"{path}: name the state and control columns in the config (states: [...], controls: [...])")
    if domain is not None and len(config.states) != domain.dim:
        raise DataError(f"{path}: {len(config.states)} state columns configured, the system has {domain.dim} states")
    if controls is not None and len(config.controls) != controls.dim:
        raise DataError(f"{path}: {len(config.controls)} control columns configured, the system has "
                        f"{controls.dim} controls")
    if config.out_of_bounds not in ("error", "drop", "keep"):
        raise DataError(f"{path}: out_of_bounds must be error, drop or keep, got {config.out_of_bounds!r}")
    if not (config.max_gap_factor >= 0 and config.control_tolerance >= 0 and config.state_tolerance >= 0):
        raise DataError(f"{path}: max_gap_factor, control_tolerance and state_tolerance must be >= 0")
    names = [config.time, *config.states, *config.controls, *(config.derivatives or [])]
    if config.trajectory:
        names.append(config.trajectory)
    cols, lines = read_columns(path, list(dict.fromkeys(names)))

    def where(k: int) -> str:
        return f"line {int(lines[k])}" if lines is not None else f"element {k}"

    for c, v in cols.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if len(bad):
            raise DataError(f"{path}: column {c!r} has a NaN or infinite value at {where(int(bad[0]))}")
    t = cols[config.time]
    S = np.stack([cols[c] for c in config.states], 1)
    U = np.stack([cols[c] for c in config.controls], 1)
    drop, report = _bounds_check(config, S, U, where, path, domain, controls)
    if config.derivatives:
        keep = ~drop
        data = TransitionDataset(S[keep], U[keep], np.stack([cols[c] for c in config.derivatives], 1)[keep],
                                 {"source": str(path)})
    else:
        ids = cols[config.trajectory] if config.trajectory else np.zeros(len(t))
        pieces, gap_report = _pieces(t, ids, drop, config.max_gap_factor, where, path)
        report.update(gap_report)
        if not pieces:
            raise DataError(f"{path}: no trajectory with 2 consecutive samples to difference")
        periodic = domain.periodic if domain is not None else ()
        parts = [finite_difference_transitions(t[p], S[p], U[p], periodic, domain, str(path), int(p[0]),
                                               None if lines is None else lines[p]) for p in pieces]
        data = TransitionDataset.concatenate(parts)
    if len(data) < config.min_samples:
        raise DataError(f"{path}: {len(data)} transitions, at least {config.min_samples} needed")
    data.meta.update({"source": str(path), "columns": {"states": config.states, "controls": config.controls},
                      "load_report": report})
    if report:
        warnings.warn(f"{path}: " + "; ".join(f"{k}: {v}" for k, v in report.items()), UserWarning, stacklevel=2)
    return data
