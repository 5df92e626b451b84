"""The closed-form robust Hamiltonian against brute force, and the orderings the baselines rely on."""
import itertools

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from robustreach.hamiltonian import dynamics_magnitude, hamiltonian_value, robust_hamiltonian
from robustreach.systems import ControlBox
from robustreach.uncertainty.model import ModelFields

dims = st.tuples(st.integers(1, 3), st.integers(1, 2))


def random_problem(seed: int, n: int, m: int):
    g = np.random.default_rng(seed)
    p = g.normal(size=n) * g.choice([0.0, 1.0, 10.0], size=n, p=[0.1, 0.6, 0.3])
    f1, f2 = g.normal(size=n), g.normal(size=(n, m))
    D1, D2 = np.abs(g.normal(size=n)), np.abs(g.normal(size=(n, m)))
    lo = -np.abs(g.normal(size=m)) * g.choice([0.0, 1.0], size=m, p=[0.2, 0.8])
    hi = np.abs(g.normal(size=m))
    return p, f1, f2, D1, D2, lo, hi


def brute_force(p, f1, f2, D1, D2, lo, hi, points: int = 201) -> float:
    """max over a fine grid of u (holding 0) of min over every vertex of the d1, d2 boxes."""
    n, m = f2.shape
    axes = [np.unique(np.r_[np.linspace(lo[j], hi[j], points), 0.0]) for j in range(m)]
    U = np.array(list(itertools.product(*axes)))  # (K, m)
    signs1 = np.array(list(itertools.product([-1, 1], repeat=n)))  # vertices of the d1 box
    signs2 = np.array(list(itertools.product([-1, 1], repeat=n * m))).reshape(-1, n, m)
    nominal = p @ f1 + U @ (p @ f2)
    worst_d1 = (signs1 * D1 @ p).min()
    worst_d2 = np.einsum("n,vnm,km->kv", p, signs2 * D2, U).min(1)
    return float((nominal + worst_d1 + worst_d2).max())


def tensors(*arrays):
    return [torch.tensor(a, dtype=torch.float64).unsqueeze(0) if a.ndim else torch.tensor(a) for a in arrays]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), shape=dims)
def test_closed_form_equals_brute_force_max_min(seed, shape):
    p, f1, f2, D1, D2, lo, hi = random_problem(seed, *shape)
    P, F1, F2, d1, d2 = tensors(p, f1, f2, D1, D2)
    sol = robust_hamiltonian(P, F1, F2, d1, d2, torch.tensor(lo), torch.tensor(hi))
    assert abs(float(sol.H) - brute_force(p, f1, f2, D1, D2, lo, hi)) < 1e-6


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), shape=dims)
def test_returned_strategies_attain_the_hamiltonian(seed, shape):
    p, f1, f2, D1, D2, lo, hi = random_problem(seed, *shape)
    P, F1, F2, d1, d2 = tensors(p, f1, f2, D1, D2)
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    sol = robust_hamiltonian(P, F1, F2, d1, d2, lo_t, hi_t)
    u, e1, e2 = sol.u[0], sol.d1[0], sol.d2[0]
    assert torch.all(u >= lo_t - 1e-12) and torch.all(u <= hi_t + 1e-12)
    assert torch.all(e1.abs() <= d1[0] + 1e-12) and torch.all(e2.abs() <= d2[0] + 1e-12)
    attained = P[0] @ (F1[0] + e1 + (F2[0] + e2) @ u)
    assert abs(float(attained - sol.H[0])) < 1e-9
    assert abs(float(hamiltonian_value(P, F1, F2, d1, d2, lo_t, hi_t)[0] - sol.H[0])) < 1e-9


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), shape=dims)
def test_uncertainty_only_lowers_the_hamiltonian_and_partial_game_lowers_it_more(seed, shape):
    p, f1, f2, D1, D2, lo, hi = random_problem(seed, *shape)
    P, F1, F2, d1, d2 = tensors(p, f1, f2, D1, D2)
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    ours = robust_hamiltonian(P, F1, F2, d1, d2, lo_t, hi_t).H
    mean = robust_hamiltonian(P, F1, F2, 0 * d1, 0 * d2, lo_t, hi_t).H
    reach = torch.maximum(lo_t.abs(), hi_t.abs())
    partial = robust_hamiltonian(P, F1, F2, d1 + (d2 * reach).sum(-1), 0 * d2, lo_t, hi_t).H
    assert float(ours) <= float(mean) + 1e-9
    assert float(partial) <= float(ours) + 1e-9


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), shape=dims)
def test_dissipation_magnitude_is_the_max_speed_over_both_boxes(seed, shape):
    _, f1, f2, D1, D2, lo, hi = random_problem(seed, *shape)
    n, m = f2.shape
    U = np.array(list(itertools.product(*[[lo[j], hi[j]] for j in range(m)])))
    signs1 = np.array(list(itertools.product([-1, 1], repeat=n)))
    signs2 = np.array(list(itertools.product([-1, 1], repeat=n * m))).reshape(-1, n, m)
    # |f_i| is convex in (u, d): its max over the boxes sits on a vertex.
    speeds = np.abs(f1[None, None, None] + (signs1 * D1)[None, :, None]
                    + np.einsum("vnm,km->kvn", f2 + signs2 * D2, U)[:, None])
    brute = speeds.reshape(-1, n).max(0)
    F1, F2, d1, d2 = tensors(f1, f2, D1, D2)
    got = dynamics_magnitude(F1, F2, d1, d2, torch.tensor(lo), torch.tensor(hi))[0].numpy()
    np.testing.assert_allclose(got, brute, atol=1e-9)


def test_batched_broadcasting_and_gradient_in_p():
    B, n, m = 7, 3, 2
    g = torch.Generator().manual_seed(0)
    p = torch.randn(B, n, generator=g, requires_grad=True)
    sol = robust_hamiltonian(p, torch.randn(B, n, generator=g), torch.randn(B, n, m, generator=g),
                             torch.rand(B, n, generator=g), torch.rand(B, n, m, generator=g),
                             torch.tensor([-1.0, -0.5]), torch.tensor([1.0, 2.0]))
    assert sol.H.shape == (B,) and sol.u.shape == (B, m) and sol.d1.shape == (B, n) and sol.d2.shape == (B, n, m)
    sol.H.sum().backward()
    assert torch.isfinite(p.grad).all()


def test_numpy_and_torch_give_the_same_game():
    p, f1, f2, D1, D2, lo, hi = random_problem(5, 3, 2)
    args = [a[None] for a in (p, f1, f2, D1, D2)] + [lo, hi]
    got_np = robust_hamiltonian(*args)
    got_t = robust_hamiltonian(*[torch.tensor(a) for a in args])
    for a, b in zip(got_np, got_t):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-12)
    assert isinstance(got_np.H, np.ndarray)


def test_model_fields_methods_are_the_one_game():
    g = torch.Generator().manual_seed(3)
    B, n, m = 64, 3, 2
    p = torch.randn(B, n, generator=g)
    f = ModelFields(torch.randn(B, n, generator=g), torch.randn(B, n, m, generator=g),
                    torch.rand(B, n, generator=g), torch.rand(B, n, m, generator=g))
    box = ControlBox((-1.0, -0.3), (0.5, 2.0))
    sol = f.game(p, box)
    torch.testing.assert_close(f.hamiltonian(p, box), sol.H)
    a, s = f.gains(p)
    torch.testing.assert_close(f.drift(p) + (sol.u * a - sol.u.abs() * s).sum(-1), sol.H)
    # The drift is the Hamiltonian over the control box {0}.
    torch.testing.assert_close(f.drift(p), f.hamiltonian(p, ControlBox((0.0, 0.0), (0.0, 0.0))))
