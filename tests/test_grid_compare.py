"""The benchmark's reference comparison (``scripts/grid_compare.py``): a finer solve resampled onto coarse nodes."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from robustreach.grid import Grid
from robustreach.grid.value import GridValue
from robustreach.systems import ControlBox, StateDomain

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "grid_compare.py"


def load_script():
    spec = importlib.util.spec_from_file_location("grid_compare", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fine_value(values_of, shape) -> GridValue:
    """A GridValue on ``shape`` nodes over a box with one periodic axis, ``V = values_of(points)``."""
    domain = StateDomain((-1.2, -np.pi, 0.0), (1.2, np.pi, 2.0), (False, True, False))
    grid = Grid.from_domain(domain, shape)
    pts = grid.points().double().numpy()
    n = grid.num_points
    fields = {"f1": np.zeros((n, 3)), "f2": np.zeros((n, 3, 1)), "D1": np.zeros((n, 3)), "D2": np.zeros((n, 3, 1))}
    return GridValue(values_of(pts).reshape(grid.shape), grid, fields, {"name": "test"}, ControlBox((-1.0,), (1.0,)),
                     domain)


def test_resampling_is_exact_on_shared_nodes_and_on_linear_functions():
    compare = load_script()
    # Linear in the bounded axes (the periodic axis: a node-aligned shift keeps it exact on shared nodes).
    linear = lambda p: 0.7 * p[:, 0] - 0.4 * p[:, 2] + 0.1  # noqa: E731
    ref = fine_value(linear, (29, 16, 21))
    coarse = Grid.from_domain(ref.domain, (15, 8, 11))  # every coarse node is a fine node here
    out = compare.resample(ref, list(coarse.shape))
    assert np.allclose(out, linear(coarse.points().double().numpy()).reshape(coarse.shape), atol=1e-12)
    off = Grid.from_domain(ref.domain, (12, 8, 9))  # coarse nodes between fine ones
    out = compare.resample(ref, list(off.shape))
    assert np.allclose(out, linear(off.points().double().numpy()).reshape(off.shape), atol=1e-12)


def test_a_zero_on_a_shared_edge_node_stays_zero_and_unsafe():
    """``V = 0`` on the upper edge of the first axis and positive inside: the coarse edge node must read 0
    exactly (a rounding sliver of its positive neighbour would count the edge as safe)."""
    compare = load_script()
    ref = fine_value(lambda p: np.where(np.isclose(p[:, 0], 1.2), 0.0, 1.0 + 0 * p[:, 0]), (29, 16, 21))
    out = compare.resample(ref, [15, 8, 11])
    assert (out[-1] == 0).all() and (out[:-1] > 0).all()
    assert compare.disagreement(np.where(out > 0, 1.0, 0.0), ref, [15, 8, 11]) == 0.0
