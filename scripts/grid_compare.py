"""Comparing a grid solve with a finer reference solve of the same problem (``scripts/bench_grid.py``).

The reference is resampled onto the coarse nodes exactly where the two grids share nodes, so the sign
of ``V`` there is the reference's own (see :func:`axis_weights`).
"""
from __future__ import annotations

import numpy as np


def axis_weights(x: np.ndarray, lo: float, h: float, n: int, periodic: bool) -> np.ndarray:
    """``(len(x), n)`` linear-interpolation weights of coordinates ``x`` on one reference axis. A coordinate
    within 1e-9 cells of a node takes that node alone: an edge node shared by both grids gets the
    reference's own value, not one with a rounding sliver of its neighbour's (``1e-15`` of a positive
    neighbour makes the reference's ``V = 0`` at a conservative edge "safe")."""
    s = (x - lo) / h
    s = np.where(np.abs(s - np.round(s)) < 1e-9, np.round(s), s)
    i0 = np.floor(s).astype(np.int64)
    if not periodic:
        i0 = np.clip(i0, 0, n - 2)
    frac = s - i0
    weights = np.zeros((len(x), n))
    rows = np.arange(len(x))
    np.add.at(weights, (rows, i0 % n), 1.0 - frac)
    np.add.at(weights, (rows, (i0 + 1) % n), frac)
    return weights


def resample(reference, shape: list[int]) -> np.ndarray:
    """The reference GridValue's multilinear interpolant on the nodes of the coarse grid ``shape`` (the same
    domain), one axis at a time (the coarse nodes form a tensor grid)."""
    from robustreach.grid import Grid

    coarse, fine = Grid.from_domain(reference.domain, shape), reference.grid
    out = np.asarray(reference.value_grid, dtype=np.float64)
    for d, (x, lo, h, n, per) in enumerate(zip(coarse.axes_np(), fine.lo, fine.spacing, fine.shape, fine.periodic)):
        out = np.moveaxis(np.tensordot(out, axis_weights(x, lo, h, n, per), axes=([d], [1])), -1, d)
    return out


def disagreement(values: np.ndarray, reference, shape: list[int]) -> float:
    """Share of the coarse nodes where ``values`` and the finer ``reference`` (a GridValue) differ in sign."""
    return float(((values > 0) != (resample(reference, shape) > 0)).mean())
