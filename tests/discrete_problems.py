"""Shared problems of the discrete-time tests (tests/test_discrete*.py, test_neural_hold.py): exact discrete-time
safe sets of linear systems by polygon reasoning, and a nonlinear pendulum-like
model with state-dependent bounds and its solve."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from robustreach.grid import Grid
from robustreach.grid.discrete import DiscreteSettings, solve_discrete
from robustreach.grid.discrete_value import DiscreteGridValue
from robustreach.systems import ControlBox, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel

CPU = {"device": "cpu"}


@pytest.fixture(autouse=True)
def one_thread():
    """These problems are tiny: per-op overhead dominates and a second thread only adds contention."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---- exact discrete-time safe sets of x+ = A x + B u by polygon reasoning --------------------------


def hull(points: np.ndarray) -> np.ndarray:
    """Convex hull, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(set(map(tuple, np.round(points, 12))))

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and np.cross(np.subtract(out[-1], out[-2]), np.subtract(p, out[-2])) <= 1e-15:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def clip(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """``poly & {y : normal . y <= offset}`` (Sutherland-Hodgman on one half-plane)."""
    out = []
    for p, q in zip(poly, np.roll(poly, -1, 0)):
        fp, fq = normal @ p - offset, normal @ q - offset
        if fp <= 0:
            out.append(p)
        if fp * fq < 0:
            out.append(p + fp / (fp - fq) * (q - p))
    return np.array(out)


def exact_kernel(A: np.ndarray, B: np.ndarray, u_max: float, box: tuple[float, float], steps: int) -> np.ndarray:
    """Vertices of ``{x : some u_0..u_{K-1} in [-u_max, u_max] keep x_0..x_K in the box |x_i| <= box_i}``:
    ``S_0 = X``, ``S_{k+1} = X & A^{-1} (S_k + (-B) [-u_max, u_max])`` (exact for linear maps and polygons)."""
    c1, c2 = box
    X = np.array([[-c1, -c2], [c1, -c2], [c1, c2], [-c1, c2]])
    S, Ainv = X, np.linalg.inv(A)
    for _ in range(steps):
        moved = np.concatenate([S - B * u_max, S + B * u_max])
        S = hull(moved) @ Ainv.T
        for normal, offset in (((1, 0), c1), ((-1, 0), c1), ((0, 1), c2), ((0, -1), c2)):
            S = clip(S, np.asarray(normal, float), offset)
    return S


def depth(poly: np.ndarray, x: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Signed distance (in cells, ``scale`` = spacing) from states ``(B, 2)`` to the polygon's edges,
    positive inside: the minimum over edges of the distance to each edge's line."""
    p, q = poly / scale, np.roll(poly, -1, 0) / scale
    y = x / scale
    edge = q - p
    normal = np.stack([edge[:, 1], -edge[:, 0]], 1) / np.linalg.norm(edge, axis=1, keepdims=True)  # outward (CCW)
    return -(np.einsum("ed,bed->be", normal, y[:, None, :] - p[None])).max(1)




def pendulum_like() -> UncertainModel:
    """``x1' = x2``, ``x2' = 2 sin x1 + (1 + d2) u + d1`` with state-dependent bounds (a nonlinear test model)."""
    domain = StateDomain((-1.5, -3.0), (1.5, 3.0), (False, False), ("q", "qdot"))

    def fields(x: torch.Tensor) -> ModelFields:
        f1 = torch.stack([x[:, 1], 2.0 * torch.sin(x[:, 0])], 1)
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        f2[:, 1, 0] = 1.0
        D1 = torch.zeros_like(f1)
        D1[:, 1] = 0.2 + 0.2 * x[:, 0].abs()
        D2 = torch.zeros_like(f2)
        D2[:, 1, 0] = 0.1
        return ModelFields(f1, f2, D1, D2)

    return UncertainModel(fields, ControlBox((-2.0,), (2.0,)), domain, "pendulum-like")


def keep_in_q(x: torch.Tensor) -> torch.Tensor:
    return 1.0 - x[:, 0].abs()


def solve_pendulum(steps: int | None = 25, save_every: int | None = None,
                   **kw) -> tuple[DiscreteGridValue, UncertainModel]:
    model = pendulum_like()
    grid = Grid.from_domain(model.domain, (41, 41))
    settings = DiscreteSettings(dt=0.1, controls_per_axis=5, **{"substeps": 4, **kw})
    sol = solve_discrete(model, keep_in_q, grid, settings, steps=steps, save_every=save_every, **CPU)
    system = {"name": "pendulum_like_test"}
    return DiscreteGridValue.from_solution(sol, grid, system, model.controls, model.domain), model


# ---- a single integrator against a disturbance (the held residual's and held rollouts' closed forms) ----


def single_integrator(d: float = 1.5) -> UncertainModel:
    """``x' = u + d``, ``|u| <= 1``, ``|d| <= d`` on ``[-1, 1]`` (a second, inert axis)."""
    domain = StateDomain((-1.0, -1.0), (1.0, 1.0), (False, False))

    def fields(x):
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        f2[:, 0, 0] = 1.0
        D1 = torch.zeros_like(x)
        D1[:, 0] = d
        return ModelFields(torch.zeros_like(x), f2, D1, torch.zeros_like(f2))

    return UncertainModel(fields, ControlBox((-1.0,), (1.0,)), domain, "single")


def keep_in(x):
    return 1.0 - x[:, 0].abs()
