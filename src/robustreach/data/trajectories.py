"""Users' own trajectory logs (``.csv`` / ``.npz``) turned into transitions by finite differences."""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..systems.base import StateDomain
from .dataset import DataError, TransitionDataset


def finite_difference_transitions(times: np.ndarray, states: np.ndarray, controls: np.ndarray,
                                  periodic: Sequence[bool] = (), domain: StateDomain | None = None,
                                  source: str = "<trajectory>", row_offset: int = 0) -> TransitionDataset:
    """Midpoint forward differences of one sampled trajectory under zero-order-hold controls.

    ``states (T, n)`` are sampled at ``times (T,)``; ``controls`` hold ``(T-1, m)`` or ``(T, m)`` (the last
    is ignored) and act on ``[t_k, t_{k+1})``. The label ``(x_{k+1} - x_k) / dt_k`` is assigned to the
    midpoint state, which makes it second-order accurate for a held control. Periodic dimensions are
    unwrapped before differencing, so a heading crossing +-pi gives the right rate.
    """
    times, states, controls = np.asarray(times, float), np.asarray(states, float), np.asarray(controls, float)
    if len(times) < 2:
        raise DataError(f"{source}: a trajectory needs at least 2 samples, row {row_offset} starts one with {len(times)}")
    dt = np.diff(times)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0])
        raise DataError(f"{source}: time does not increase (dt = {dt[k]:g} <= 0) at row {row_offset + k + 1}")
    x = states.copy()
    period = None
    if domain is not None and any(periodic):
        lo, hi = np.asarray(domain.lo), np.asarray(domain.hi)
        period = hi - lo
        for i, p in enumerate(periodic):
            if p:
                x[:, i] = np.unwrap(x[:, i], period=period[i])
    xdot = np.diff(x, axis=0) / dt[:, None]
    mid = 0.5 * (x[1:] + x[:-1])
    if period is not None:
        for i, p in enumerate(periodic):
            if p:
                mid[:, i] = domain.lo[i] + np.mod(mid[:, i] - domain.lo[i], period[i])
    return TransitionDataset(mid, controls[: len(mid)], xdot, {"source": source})


@dataclass
class TrajectoryFileConfig:
    """Where the columns of a user's trajectory file are.

    Args:
        path: a ``.csv`` with a header row, or a ``.npz`` with one array per column name.
        time: name of the time column [s].
        states: names of the state columns, in the system's state order.
        controls: names of the control columns.
        trajectory: optional column identifying separate trajectories (a new id starts a new one).
        derivatives: optional names of measured state-derivative columns; if given, no differencing.
        min_samples: fewer transitions than this is an error.
    """

    path: str = ""
    time: str = "t"
    states: list[str] = field(default_factory=list)
    controls: list[str] = field(default_factory=list)
    trajectory: str | None = None
    derivatives: list[str] | None = None
    min_samples: int = 10


def _read_columns(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [c for c in names if c not in z]
                if missing:
                    raise DataError(f"{path}: missing arrays {missing}; file has {sorted(z.files)}")
                cols = {c: np.asarray(z[c], float).reshape(-1) for c in names}
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"{path}: cannot read npz ({exc})") from exc
        lengths = {c: len(v) for c, v in cols.items()}
        if len(set(lengths.values())) > 1:
            raise DataError(f"{path}: arrays differ in length: {lengths}")
        return cols
    if path.suffix != ".csv":
        raise DataError(f"{path}: unsupported trajectory file type {path.suffix!r} (use .csv or .npz)")
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise DataError(f"{path}: empty file") from None
        missing = [c for c in names if c not in header]
        if missing:
            raise DataError(f"{path}: missing columns {missing}; header has {header}")
        index = [header.index(c) for c in names]
        rows = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                raise DataError(f"{path}: row {line_no} has {len(row)} columns, the header has {len(header)}")
            try:
                values = [float(row[i]) for i in index]
            except ValueError:
                raise DataError(f"{path}: row {line_no} has a non-numeric value in columns {names}") from None
            if not np.isfinite(values).all():
                raise DataError(f"{path}: row {line_no} has a NaN or infinite value")
            rows.append(values)
    if not rows:
        raise DataError(f"{path}: no data rows")
    table = np.asarray(rows, float)
    return {c: table[:, k] for k, c in enumerate(names)}


def load_trajectories(config: TrajectoryFileConfig, domain: StateDomain | None = None) -> TransitionDataset:
    """Read a user's trajectory file into a :class:`TransitionDataset` (finite differences unless derivatives given)."""
    path = Path(config.path)
    if not path.exists():
        raise DataError(f"{path}: no such trajectory file")
    if not config.states or not config.controls:
        raise DataError(f"{path}: name the state and control columns in the config (states: [...], controls: [...])")
    if domain is not None and len(config.states) != domain.dim:
        raise DataError(f"{path}: {len(config.states)} state columns configured, the system has {domain.dim} states")
    names = [config.time, *config.states, *config.controls, *(config.derivatives or [])]
    if config.trajectory:
        names.append(config.trajectory)
    cols = _read_columns(path, names)
    for c, v in cols.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if len(bad):
            raise DataError(f"{path}: column {c!r} has a NaN or infinite value at row {bad[0]}")
    t = cols[config.time]
    S = np.stack([cols[c] for c in config.states], 1)
    U = np.stack([cols[c] for c in config.controls], 1)
    if config.derivatives:
        data = TransitionDataset(S, U, np.stack([cols[c] for c in config.derivatives], 1), {"source": str(path)})
    else:
        ids = cols[config.trajectory] if config.trajectory else np.zeros(len(t))
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        ends = np.r_[starts[1:], len(t)]
        periodic = domain.periodic if domain is not None else ()
        parts = [finite_difference_transitions(t[a:b], S[a:b], U[a:b], periodic, domain, str(path), a)
                 for a, b in zip(starts, ends)]
        data = TransitionDataset.concatenate(parts)
    if len(data) < config.min_samples:
        raise DataError(f"{path}: {len(data)} transitions, at least {config.min_samples} needed")
    data.meta.update({"source": str(path), "columns": {"states": config.states, "controls": config.controls}})
    return data
