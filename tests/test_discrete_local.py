"""Local (windowed) Lipschitz bounds of the held-step boxes: they hold on their window, a sharp feature far away
no longer widens a box, held rollouts stay inside the local boxes, and a hold no bound can enclose is failure;
kinematic rows (a position's rate is its velocity) are integrated exactly."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from discrete_problems import CPU, keep_in_q, one_thread, pendulum_like  # noqa: F401

from robustreach.grid import Grid
from robustreach.grid.discrete import DiscreteSettings, solve_discrete
from robustreach.grid.discrete_boxes import FieldTable, hold_boxes
from robustreach.grid.discrete_lipschitz import window_max
from robustreach.systems import StateDomain
from robustreach.uncertainty.model import ModelFields


def spiky_fields(grid: Grid, spike_at: tuple[int, ...], size: float, seed: int = 0) -> dict:
    """Smooth random fields plus one sharp spike of ``size`` in ``f1`` and ``D1`` at the node ``spike_at``."""
    gen = torch.Generator().manual_seed(seed)
    x = grid.points(dtype=torch.float64)
    n, N = grid.ndim, grid.num_points
    w = torch.randn(n, n, generator=gen, dtype=torch.float64)
    f1 = torch.sin(x @ w)
    f2 = 1.0 + 0.3 * torch.cos(x @ w)[:, :, None]
    D1 = 0.1 + 0.05 * torch.cos(x @ w.T) ** 2
    D2 = 0.02 * torch.ones(N, n, 1, dtype=torch.float64)
    flat = int(np.ravel_multi_index(spike_at, grid.shape))
    f1[flat] += size
    D1[flat] += size
    return {"f1": f1, "f2": f2, "D1": D1, "D2": D2}


def test_window_max_is_the_maximum_over_the_window_with_wrap_and_clamp():
    x = torch.tensor([3.0, 1.0, 0.0, 7.0, 2.0])
    assert window_max(x, 0, -1, 1, False).tolist() == [3.0, 3.0, 7.0, 7.0, 7.0]
    assert window_max(x, 0, -1, 1, True).tolist() == [3.0, 3.0, 7.0, 7.0, 7.0]
    assert window_max(x, 0, 0, 1, True).tolist() == [3.0, 1.0, 7.0, 7.0, 3.0]
    assert window_max(x, 0, -1, 2, False, out_len=4).tolist() == [3.0, 7.0, 7.0, 7.0]


def test_local_bounds_hold_between_any_two_states_of_their_window():
    grid = Grid((-1.0, -1.0, 0.0), (1.0, 1.0, 2 * np.pi), (9, 11, 8), (False, False, True))
    table = FieldTable(grid, spiky_fields(grid, (4, 5, 3), 3.0))
    local = table.local_lipschitz(0.01, torch.tensor([1.0]), window=(1, 2, 1))
    gen = torch.Generator().manual_seed(1)
    lo, hi = torch.tensor([-1.3, -1.3, -1.0]), torch.tensor([1.3, 1.3, 7.0])  # past the edges and the seam
    a = (lo + (hi - lo) * torch.rand(3000, 3, generator=gen)).double()
    s_a = (a - table.lo) / table.h
    r_lo, r_hi = local.reach(s_a)
    # A partner in the window (index coordinates), anywhere up to the window's reach, also past the edges.
    t = torch.rand(3000, 3, generator=gen, dtype=torch.float64)
    s_y = torch.where(torch.isfinite(r_lo) & torch.isfinite(r_hi), r_lo + t * (r_hi - r_lo),
                      s_a + (t - 0.5) * 4.0)
    s_y = torch.where(torch.isfinite(r_lo), torch.maximum(s_y, r_lo), s_y)
    s_y = torch.where(torch.isfinite(r_hi), torch.minimum(s_y, r_hi), s_y)
    y = table.lo + s_y * table.h
    u = (torch.rand(3000, 1, generator=gen, dtype=torch.float64) * 2 - 1)
    M = local.at(local.cell_of(s_a), u.abs())
    fa, fy = table.at(a), table.at(y)
    ga, gy = fa.f1 + (fa.f2 @ u[:, :, None]).squeeze(-1), fy.f1 + (fy.f2 @ u[:, :, None]).squeeze(-1)
    da, dy = fa.D1 + (fa.D2 @ u.abs()[:, :, None]).squeeze(-1), fy.D1 + (fy.D2 @ u.abs()[:, :, None]).squeeze(-1)
    # The periodic axis: the shortest way round is what the interpolant sees.
    step = y - a
    step[:, 2] = torch.remainder(step[:, 2] + np.pi, 2 * np.pi) - np.pi
    bound = (M @ step.abs()[:, :, None]).squeeze(-1)
    assert ((gy - ga).abs() + (dy - da) <= bound + 1e-9).all()
    # The spike is local: far from it, the bound is well below the global constants.
    far = (a[:, 0] < -0.5) & (a[:, 1] < -0.5)
    assert far.sum() > 50 and float(M[far].amax()) < 0.5 * float(table.rate_lipschitz(u.abs()).amax())


def test_a_far_spike_widens_only_nearby_boxes_and_local_boxes_hold_the_rollouts():
    grid = Grid((-1.0, -1.0), (1.0, 1.0), (21, 21), (False, False))
    smooth = FieldTable(grid, spiky_fields(grid, (0, 0), 0.0))
    spiky = FieldTable(grid, spiky_fields(grid, (18, 18), 40.0))  # an outlier in a corner
    u_max = torch.tensor([1.0])
    dt, sub = 0.1, 4
    x0 = torch.tensor([[-0.5, -0.4], [-0.2, 0.1], [0.75, 0.75]], dtype=torch.float64)  # the last beside the spike
    u = torch.tensor([[1.0], [-0.5], [0.3]], dtype=torch.float64)
    ref = hold_boxes(smooth, x0, u, dt, sub, local=smooth.local_lipschitz(dt / sub, u_max, window=(2, 2)))
    with pytest.raises(ValueError, match="too long"):  # global constants: this corner forbids any enclosure
        hold_boxes(spiky, x0, u, dt, sub)
    mild = FieldTable(grid, spiky_fields(grid, (18, 18), 0.3))
    width = lambda b: (b.hi - b.lo)  # noqa: E731
    assert (width(hold_boxes(mild, x0, u, dt, sub))[:2] > 1.5 * width(ref)[:2]).all()  # ... a milder one widens all
    loc = hold_boxes(spiky, x0, u, dt, sub, local=spiky.local_lipschitz(dt / sub, u_max, window=(2, 2)))
    assert torch.allclose(width(loc)[:2], width(ref)[:2])  # local: boxes far from it are as without it
    assert loc.enclosed[:2].all() and not loc.enclosed[2]  # beside the outlier: no enclosure, so failure
    # Held rollouts of the tabulated models (random disturbance corners switching 40 times) stay inside the
    # local boxes: far from the outlier, and right beside the milder spike.
    near = hold_boxes(mild, x0, u, dt, sub, local=mild.local_lipschitz(dt / sub, u_max, window=(2, 2)))
    assert near.enclosed.all()
    gen = torch.Generator().manual_seed(3)
    R, fine = 300, 40
    h = dt / fine
    for table, box, rows in ((spiky, loc, [0, 1]), (mild, near, [0, 1, 2])):
        x, uu = x0[rows].repeat(R, 1), u[rows].repeat(R, 1)
        for _ in range(fine):
            s1 = torch.randint(0, 2, x.shape, generator=gen).double() * 2 - 1
            s2 = torch.randint(0, 2, (x.shape[0], 2, 1), generator=gen).double() * 2 - 1

            def rate(z, s1=s1, s2=s2, table=table, uu=uu):
                f = table.at(z)
                return f.f1 + s1 * f.D1 + ((f.f2 + s2 * f.D2) @ uu[:, :, None]).squeeze(-1)

            k1 = rate(x); k2 = rate(x + h / 2 * k1); k3 = rate(x + h / 2 * k2); k4 = rate(x + h * k3)  # noqa: E702
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert ((x >= box.lo[rows].repeat(R, 1)) & (x <= box.hi[rows].repeat(R, 1))).all()


def test_a_hold_no_bound_can_enclose_is_failure_under_either_edge_rule():
    model = pendulum_like()
    grid = Grid.from_domain(model.domain, (21, 21))
    f = model.fields(grid.points(dtype=torch.float64))
    D1 = f.D1.clone()
    centre = int(np.ravel_multi_index((10, 10), grid.shape))
    D1[centre, 1] = 1e4  # no sub-step of 0.025 s can enclose a field this steep, locally or globally
    fields = ModelFields(f.f1, f.f2, D1, f.D2)
    table = FieldTable(grid, fields)
    x = grid.points(dtype=torch.float64)[[centre]]
    box = hold_boxes(table, x, torch.zeros(1, 1, dtype=torch.float64), 0.1, 4,
                     local=table.local_lipschitz(0.025, torch.tensor([2.0])))
    assert not box.enclosed.any() and float(box.excess[0]) == table.unenclosed
    with pytest.raises(ValueError, match="too long"):
        hold_boxes(table, x, torch.zeros(1, 1, dtype=torch.float64), 0.1, 4)  # global only: an error, as before
    for edges in ("conservative", "clip"):
        sol = solve_discrete(fields, keep_in_q, grid, DiscreteSettings(dt=0.1, substeps=4, edges=edges), steps=3,
                             candidates=[[-2.0], [0.0], [2.0]], **CPU)
        assert float(sol.value.reshape(-1)[centre]) < 0 and sol.info["unenclosed_share"] > 0
        far = int(np.ravel_multi_index((10, 2), grid.shape))  # q = 0, qdot = -2.4: far from the steep node
        assert float(sol.value.reshape(-1)[far]) > 0


def test_local_and_global_agree_where_the_fields_are_affine():
    """Affine fields have the same constants everywhere: both kinds give the same boxes (the exact-set tests
    of test_discrete.py use such models)."""
    domain = StateDomain((-1.0, -1.0), (1.0, 1.0), (False, False), ("p", "v"))
    grid = Grid.from_domain(domain, (11, 11))
    x = grid.points(dtype=torch.float64)
    fields = {"f1": torch.stack([x[:, 1], -0.5 * x[:, 0]], 1), "f2": torch.tensor([[0.0], [1.0]]).expand(len(x), 2, 1),
              "D1": torch.full((len(x), 2), 0.05, dtype=torch.float64), "D2": torch.zeros(len(x), 2, 1)}
    table = FieldTable(grid, fields)
    x0 = torch.tensor([[0.1, 0.2], [-0.3, 0.5]], dtype=torch.float64)
    u = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)
    a = hold_boxes(table, x0, u, 0.2, 4)
    b = hold_boxes(table, x0, u, 0.2, 4, local=table.local_lipschitz(0.05, torch.tensor([1.0])))
    assert torch.allclose(a.lo, b.lo, rtol=0, atol=1e-6) and torch.allclose(a.hi, b.hi, rtol=0, atol=1e-6)


def test_kinematic_rows_are_detected_and_integrated_exactly():
    model = pendulum_like()  # q' = qdot exactly: a kinematic row
    grid = Grid.from_domain(model.domain, (21, 21))
    table = FieldTable.from_model(model, grid)
    kin = table.kinematics
    assert kin is not None and kin.rows.tolist() == [0] and kin.cols.tolist() == [1] and float(kin.slack[0]) < 1e-6
    x0 = torch.tensor([[0.3, 0.5], [-0.7, -1.2], [0.05, 2.0]], dtype=torch.float64)
    u = torch.tensor([[2.0], [-2.0], [0.5]], dtype=torch.float64)
    exact = hold_boxes(table, x0, u, 0.1, 4)
    table.kinematics = None  # the generic (Lipschitz) bound for the same row
    generic = hold_boxes(table, x0, u, 0.1, 4)
    # The position's box grows by the velocity's uncertainty only: far tighter than Lipschitz times motion.
    assert ((exact.hi - exact.lo)[:, 0] < 0.6 * (generic.hi - generic.lo)[:, 0]).all()
    assert ((exact.lo >= generic.lo - 1e-12) & (exact.hi <= generic.hi + 1e-12)).all()
    # (test_discrete.py's rollouts of the tabulated model check that these boxes hold every reached state.)
    table.kinematics = kin
    # A velocity tube beyond the grid is clamped there, so the exact integral does not hold: not enclosed.
    edge = hold_boxes(table, torch.tensor([[0.0, 2.95]], dtype=torch.float64), torch.tensor([[2.0]], dtype=torch.float64),
                      0.1, 4)
    assert not edge.enclosed[0] and float(edge.excess[0]) > 0
