"""The one interpolator: exact on multilinear functions, periodic wrap, and its one-state path equal to the batch path."""
import math

import numpy as np
import pytest

from robustreach.interpolation import Interpolator, NodeAxes, central_gradient

AXES = NodeAxes((-1.0, 0.0, -2.0), (1.0, 2 * math.pi, 3.0), (7, 8, 4), (False, True, False))


def node_coordinates(axes: NodeAxes) -> list[np.ndarray]:
    return [a + h * np.arange(n) for a, h, n in zip(axes.lo, axes.spacing, axes.shape)]


def test_multilinear_functions_are_reproduced_exactly_between_nodes():
    interp = Interpolator(AXES)
    X, Y, Z = np.meshgrid(*node_coordinates(AXES), indexing="ij")
    f = lambda x, z: 0.3 + 2 * x - 0.5 * z + 1.5 * x * z  # noqa: E731  (no dependence on the periodic axis)
    table = f(X, Z).reshape(-1)
    x = np.random.default_rng(0).uniform(AXES.lo, AXES.hi, size=(500, 3))
    assert np.allclose(interp.interpolate(table, x), f(x[:, 0], x[:, 2]))


def test_periodic_axis_wraps_and_bounds_raise_or_clip():
    interp = Interpolator(AXES, names=("a", "b", "c"))
    table = np.random.default_rng(1).normal(size=int(np.prod(AXES.shape)))
    x = np.array([[0.2, 0.3, 0.1]])
    shifted = x + np.array([0.0, 2 * math.pi, 0.0])
    assert np.allclose(interp.interpolate(table, np.repeat(x, 2, 0)), interp.interpolate(table, np.vstack([x, shifted])))
    with pytest.raises(ValueError, match=r"dimension 2 \(c\)"):
        interp.interpolate(table, np.array([[0.0, 0.0, 3.5]]))
    clipped = interp.interpolate(table, np.array([[0.0, 0.0, 3.5]]), outside="clip")
    assert np.allclose(clipped, interp.interpolate(table, np.array([[0.0, 0.0, 3.0]])))


def test_the_one_state_path_equals_the_batch_path():
    interp = Interpolator(AXES)
    rng = np.random.default_rng(2)
    table = rng.normal(size=(int(np.prod(AXES.shape)), 3))
    x = rng.uniform(np.array(AXES.lo) - [0, 7, 0], np.array(AXES.hi) + [0, 7, 0], size=(200, 3))
    batch = interp.interpolate(table, x)
    ones = np.concatenate([interp.interpolate(table, row[None]) for row in x])
    assert np.allclose(batch, ones, rtol=0, atol=1e-12)


def test_central_gradient_is_exact_on_linear_functions():
    X, Y, Z = np.meshgrid(*node_coordinates(AXES), indexing="ij")
    g = central_gradient(2 * X - 3 * Z + np.sin(Y), AXES)
    assert np.allclose(g[..., 0], 2) and np.allclose(g[..., 2], -3)
    assert np.allclose(g[..., 1], np.cos(Y), atol=0.1)  # periodic central difference of sin


def test_a_state_on_a_node_reads_the_node_value_exactly():
    # A grid's own node coordinates, upper bounds included, give the stored values bit for bit (a 1e-16
    # blend with a neighbour would turn the exact 0 of a conservative edge into "safe").
    axes = NodeAxes((-1.2, 0.0), (1.2, 2 * math.pi), (15, 32), (False, True))
    interp = Interpolator(axes)
    table = np.random.default_rng(3).normal(size=int(np.prod(axes.shape)))
    table[14 * 32:] = 0.0  # the last node plane of axis 0 (the upper edge)
    X, Y = np.meshgrid(*node_coordinates(axes), indexing="ij")
    nodes = np.stack([X.ravel(), Y.ravel()], axis=1)
    assert np.array_equal(interp.interpolate(table, nodes), table)
    ones = np.concatenate([interp.interpolate(table, row[None]) for row in nodes])
    assert np.array_equal(ones, table)
