"""Discrete-time (sample-and-hold) robust reachability: held-step boxes, the robust Bellman recursion against
exact discrete-time safe sets, conservative edges, periodic seams (filters and checkpoint: test_discrete_filter.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from discrete_problems import CPU, depth, exact_kernel, keep_in_q, one_thread, pendulum_like, solve_pendulum  # noqa: F401

from robustreach.filter.discrete import DiscreteSafetyFilter
from robustreach.grid import Grid
from robustreach.grid.discrete import DiscreteSettings, solve_discrete
from robustreach.grid.discrete_boxes import (
    FieldTable,
    candidate_controls,
    hold_boxes,
    interpolation_gap,
)
from robustreach.grid.discrete_minimum import box_minimum, index_boxes
from robustreach.grid.discrete_value import DiscreteGridValue
from robustreach.systems import ControlBox, DoubleIntegrator, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel, system_model


# ---- held-step boxes and the box minimum --------------------------------------------------------------
@pytest.mark.parametrize("substeps", [4, 16])
def test_hold_box_holds_every_state_the_tabulated_model_reaches(substeps):
    model = pendulum_like()
    grid = Grid.from_domain(model.domain, (21, 21))
    table = FieldTable.from_model(model, grid)
    gen = torch.Generator().manual_seed(0)
    x0 = torch.tensor([[0.3, 0.5], [-0.7, -1.2], [0.05, 2.0], [0.9, -0.1]], dtype=torch.float64)
    u = torch.tensor([[2.0], [-2.0], [0.5], [0.0]], dtype=torch.float64)
    dt, box = 0.1, hold_boxes(table, x0, u, 0.1, substeps=substeps)
    # Many disturbance signals (random corners switching 50 times in the hold; the first two rollouts hold
    # the all-upper and all-lower corners), fine RK4 on the tabulated model.
    R, fine = 400, 50
    x = x0.repeat(R, 1)
    uu = u.repeat(R, 1)
    h = dt / fine
    fixed = torch.zeros(R * 4, 1, dtype=torch.float64)
    fixed[:4], fixed[4:8] = 1.0, -1.0
    for _ in range(fine):
        s1 = torch.randint(0, 2, x.shape, generator=gen).double() * 2 - 1
        s2 = torch.randint(0, 2, (x.shape[0], 2, 1), generator=gen).double() * 2 - 1
        s1 = torch.where(fixed != 0, fixed, s1)
        s2 = torch.where(fixed[:, :, None] != 0, (fixed * torch.sign(uu))[:, :, None], s2)

        def rate(z, s1=s1, s2=s2):
            f = table.at(z)
            return f.f1 + s1 * f.D1 + ((f.f2 + s2 * f.D2) @ uu[:, :, None]).squeeze(-1)

        k1 = rate(x); k2 = rate(x + h / 2 * k1); k3 = rate(x + h / 2 * k2); k4 = rate(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    lo, hi = box.lo.repeat(R, 1), box.hi.repeat(R, 1)
    assert ((x >= lo) & (x <= hi)).all()
    # Tight: the reached spread fills most of the box in the disturbed component.
    spread = x.reshape(R, 4, 2).amax(0) - x.reshape(R, 4, 2).amin(0)
    assert (spread[:, 1] > 0.7 * (box.hi - box.lo)[:, 1]).all()
    assert (box.excess == 0).all()
    # What the boxes do not cover: the model between nodes, measured (2 sin q: at most h^2/8 * 2).
    gap = interpolation_gap(model, table, samples=2000)
    assert 0 < float(gap.f1[1]) <= grid.spacing[0] ** 2 / 4 + 1e-6 and float(gap.f1[0]) < 1e-5


def test_more_substeps_narrow_the_boxes_and_the_safe_set_grows():
    # The enclosure's centre is integrated to first order and its error is part of the radius, so the
    # radius shrinks with the sub-step: the rigorous set grows towards the discrete-time value itself.
    model = pendulum_like()
    grid = Grid.from_domain(model.domain, (41, 41))
    table = FieldTable.from_model(model, grid)
    x = grid.points(dtype=torch.float64)[::7]
    u = torch.full((x.shape[0], 1), 1.5, dtype=torch.float64)
    widths = [(b.hi - b.lo).sum(1) for b in (hold_boxes(table, x, u, 0.1, substeps=k) for k in (4, 16))]
    assert (widths[1] <= widths[0] + 1e-12).all() and widths[1].mean() < 0.97 * widths[0].mean()
    shares = [float((solve_pendulum(steps=10, substeps=k)[0].value_grid > 0).mean()) for k in (4, 16)]
    assert shares[1] > shares[0] > 0


def test_box_minimum_is_never_above_the_interpolant_and_close_to_its_minimum():
    gen = torch.Generator().manual_seed(1)
    shape, periodic = (9, 8, 7), (False, True, False)
    grid = Grid((0.0, 0.0, -1.0), (1.0, 2 * math.pi, 1.0), shape, periodic)
    values = torch.randn(grid.num_points, generator=gen, dtype=torch.float64)
    table = FieldTable(grid, {"f1": values[:, None].repeat(1, 3), "D1": torch.zeros(grid.num_points, 3),
                              "f2": torch.zeros(grid.num_points, 3, 1), "D2": torch.zeros(grid.num_points, 3, 1)})
    lo = torch.tensor(grid.lo, dtype=torch.float64) + torch.rand(300, 3, generator=gen, dtype=torch.float64) * 0.8 * (
        torch.tensor(grid.hi) - torch.tensor(grid.lo))
    lo[:, 1] += 5.0  # unwrapped periodic coordinates
    hi = lo + torch.rand(300, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.3, 1.5, 0.1])
    size, per = torch.tensor(shape), torch.tensor(periodic)
    s_lo, s_hi = index_boxes(lo, hi, table.lo, table.h, size, per)
    exact = box_minimum(values, shape, periodic, s_lo, s_hi, "multilinear")
    low = box_minimum(values, shape, periodic, s_lo, s_hi)  # separable
    nodes = box_minimum(values, shape, periodic, s_lo, s_hi, "nodes")
    t = torch.rand(300, 2000, 3, generator=gen, dtype=torch.float64)
    inside = lo[:, None] + t * (hi - lo)[:, None]
    sampled = table.interpolate(values[:, None], inside.reshape(-1, 3)).reshape(300, 2000).amin(1)
    assert (exact <= sampled + 1e-12).all() and (low <= exact + 1e-12).all() and (nodes <= low + 1e-12).all()
    corners = torch.stack(torch.meshgrid(*[torch.tensor([0.0, 1.0])] * 3, indexing="ij"), -1).reshape(-1, 3)
    at_corners = table.interpolate(values[:, None], (lo[:, None] + corners * (hi - lo)[:, None]).reshape(-1, 3))
    assert (exact <= at_corners.reshape(300, 8).amin(1) + 1e-12).all()
    # Attained: brute force over the per-axis candidates (box ends and the nodes strictly inside).
    axes = [torch.tensor(a) for a in grid.axes_np()]
    for i in range(40):
        cands = []
        for d in range(3):
            a, b = float(lo[i, d]), float(hi[i, d])
            nodes_d = torch.cat([axes[d] + k * (grid.hi[d] - grid.lo[d]) for k in range(-1, 3)]) if periodic[d] else axes[d]
            cands.append(torch.cat([torch.tensor([a, b], dtype=torch.float64), nodes_d[(nodes_d > a) & (nodes_d < b)]]))
        pts = torch.stack(torch.meshgrid(*cands, indexing="ij"), -1).reshape(-1, 3).double()
        assert float(table.interpolate(values[:, None], pts).min()) == pytest.approx(float(exact[i]), abs=1e-9)
    # On a smooth function the separable reduction is (nearly) exact.
    smooth = torch.sin(grid.points(dtype=torch.float64) @ torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64))
    gap = box_minimum(smooth, shape, periodic, s_lo, s_hi, "multilinear") - box_minimum(smooth, shape, periodic, s_lo, s_hi)
    assert (gap >= -1e-12).all() and float(gap.mean()) < 0.01


def test_candidates_hold_the_vertices_and_zero():
    c = candidate_controls(ControlBox((-1.0, -2.0), (1.0, 3.0)), 2)
    assert c.shape == (9, 2) and {tuple(r) for r in c.tolist()} >= {(-1, -2), (1, 3), (0, 0), (-1, 3)}


# ---- the recursion against exact discrete-time sets ---------------------------------------------------
def test_double_integrator_matches_the_exact_discrete_kernel_and_is_never_larger():
    dt, steps = 0.2, 12
    system = DoubleIntegrator()  # x1' = x2, x2' = u, |u| <= 1 on [-2, 2]^2
    model = system_model(system)
    grid = Grid.from_domain(system.domain, (61, 61))

    def failure(x):  # keep |x1| <= 1; the x2 edges are the grid's and count as failure too
        return torch.minimum(1.0 - x[:, 0].abs(), 2.0 - x[:, 1].abs())

    settings = DiscreteSettings(dt=dt, substeps=8, controls_per_axis=9, dtype="float64")
    sol = solve_discrete(model, failure, grid, settings, steps=steps, **CPU)
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([dt * dt / 2, dt])  # the exact zero-order hold of the double integrator
    S = exact_kernel(A, B, 1.0, (1.0, 2.0), steps)
    pts = grid.points(dtype=torch.float64).numpy()
    d = depth(S, pts, np.asarray(grid.spacing))
    ours = sol.value.reshape(-1).numpy() > 0
    assert not (ours & (d < -1e-9)).any()              # never larger than the exact set
    assert ours[d > 1.5].all()                          # everything deeper than 1.5 cells is found
    assert ours.sum() >= 0.9 * (d > 0).sum()
    assert sol.max_increase < 1e-12 and len(sol.changes) == steps


def test_single_integrator_against_a_stronger_disturbance_matches_the_exact_value():
    # x' = u + d, |u| <= 1, |d| <= 1.5, keep-in |x| <= 1: the hold spreads the state by 0.15 either way and
    # the control moves it back by at most 0.1, so V_K(x) = 0.9 - 0.05 K - max(|x| - 0.1, 0) (concave) where
    # V_K >= 0 (past the edge the solver charges how far the hold left, not the unbounded continuation).
    domain = StateDomain((-1.0, -1.0), (1.0, 1.0), (False, False))

    def fields(x):
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        f2[:, 0, 0] = 1.0
        D1 = torch.zeros_like(x)
        D1[:, 0] = 1.5
        return ModelFields(torch.zeros_like(x), f2, D1, torch.zeros_like(f2))

    model = UncertainModel(fields, ControlBox((-1.0,), (1.0,)), domain, "single")
    grid = Grid.from_domain(domain, (81, 5))
    dt, steps = 0.1, 10
    sol = solve_discrete(model, lambda x: 1.0 - x[:, 0].abs(), grid,
                         DiscreteSettings(dt=dt, dtype="float64", controls_per_axis=21), steps=steps, **CPU)
    x1 = grid.axes_np()[0]
    exact = 0.9 - 0.05 * steps - np.maximum(np.abs(x1) - 0.1, 0.0)
    v = sol.value.numpy()[:, 2]
    moving = (exact >= 0) & (np.abs(x1) >= 0.1)  # u = -sign(x) is optimal there (and a candidate)
    assert np.allclose(v[moving], exact[moving], atol=1e-5)
    assert (v <= exact + 1e-5)[exact >= 0].all()  # the candidate grid loses a little on the flat top
    assert np.array_equal(v > 1e-5, exact > 1e-5)


def test_a_hold_that_leaves_through_an_artificial_edge_is_unsafe():
    # x2 drifts up at 1 +- 0.2 and nothing can stop it; only |x1| <= 1 fails, so the top edge is artificial.
    domain = StateDomain((-1.0, -1.0), (1.0, 1.0), (False, False))

    def fields(x):
        f1 = torch.zeros_like(x)
        f1[:, 1] = 1.0
        D1 = torch.zeros_like(x)
        D1[:, 1] = 0.2
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        return ModelFields(f1, f2, D1, torch.zeros_like(f2))

    model = UncertainModel(fields, ControlBox((-1.0,), (1.0,)), domain, "drift")
    grid = Grid.from_domain(domain, (11, 41))
    failure = lambda x: 1.0 - x[:, 0].abs()
    sol = solve_discrete(model, failure, grid, DiscreteSettings(dt=0.1), steps=1, **CPU)
    x2 = grid.axes_np()[1]
    v = sol.value.numpy()[5]  # x1 = 0: never fails by l
    assert (v[x2 > 1.0 - 0.1 * 1.2 + 1e-6] < 0).all() and (v[x2 < 1.0 - 0.1 * 1.2 - 0.06] > 0).all()
    clipped = solve_discrete(model, failure, grid, DiscreteSettings(dt=0.1, edges="clip"), steps=1, **CPU)
    assert (clipped.value.numpy()[5] > 0).all() and clipped.settings.caveats()
    value = DiscreteGridValue.from_solution(sol, grid, {"name": "drift"}, model.controls, model.domain)
    d = DiscreteSafetyFilter(value).decide(np.array([0.0, 0.95]), np.array([0.0]))
    assert d.intervened and not d.certified and d.next_value < 0


def test_periodic_axes_wrap_in_the_hold_and_the_look_up():
    # x1' = 1 on a periodic axis, nothing else moves: V_K(x) = min over k <= K of cos(x1 + k dt), across the seam.
    domain = StateDomain((1.0, -1.0), (1.0 + 2 * math.pi, 1.0), (True, False))

    def fields(x):
        f1 = torch.zeros_like(x)
        f1[:, 0] = 1.0
        f2 = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        return ModelFields(f1, f2, torch.zeros_like(x), torch.zeros_like(f2))

    model = UncertainModel(fields, ControlBox((-1.0,), (1.0,)), domain, "advection")
    grid = Grid.from_domain(domain, (128, 5))
    dt, steps = 0.3, 8
    sol = solve_discrete(model, lambda x: torch.cos(x[:, 0]), grid, DiscreteSettings(dt=dt, dtype="float64"),
                         steps=steps, **CPU)
    x1 = grid.axes_np()[0]
    exact = np.min([np.cos(x1 + k * dt) for k in range(steps + 1)], axis=0)
    v = sol.value.numpy()[:, 2]
    # Only interpolation errors, also for the holds that cross the seam: above the true value by at most
    # h^2 / 8 |V''| a step where V is convex (the trough of cos), below it by a fraction of a cell's slope
    # at the concave kinks of the minimum.
    h, seam = grid.spacing[0], x1 + steps * dt > 1.0 + 2 * math.pi
    assert seam.sum() > 10
    for rows in (slice(None), seam):
        assert (v - exact)[rows].max() < (steps + 1) * h * h / 8 and (exact - v)[rows].max() < 0.25 * h
