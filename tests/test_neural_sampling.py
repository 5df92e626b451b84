"""Collocation points: a batch drawn through the packed rows is exactly the points' own entries."""
from __future__ import annotations

import torch

from robustreach.neural.sampling import PackedRows, PointPool, PointSet
from robustreach.neural.synthetic import synthetic_robust_model
from robustreach.systems import DoubleIntegrator, InvertedPendulum
from robustreach.systems.product import ProductSystem
from robustreach.uncertainty.model import ModelFields, system_model


def _assert_batch_is_the_entries(points: PointSet, index: torch.Tensor) -> None:
    tau = torch.rand(index.numel())
    batch = points.batch(index, tau)
    assert torch.equal(batch.tau, tau)
    for name in ("x", "l", "grad_l"):
        got, want = getattr(batch, name), getattr(points, name)[index]
        assert got.shape == want.shape and got.is_contiguous() and torch.equal(got, want), name
    for name in ("f1", "f2", "D1", "D2"):
        got, want = getattr(batch.fields, name), getattr(points.fields, name)[index]
        assert got.shape == want.shape and got.is_contiguous() and torch.equal(got, want), name


def test_pool_batches_equal_indexing_each_tensor_also_after_a_resample():
    system = InvertedPendulum()
    model = synthetic_robust_model(system, d1=0.3, d2=0.2)
    gen = torch.Generator().manual_seed(0)
    pool = PointPool(model, system.failure, 500, gen)
    index = torch.randint(0, 500, (64,), generator=gen)
    _assert_batch_is_the_entries(pool, index)
    before = pool.batch(index, torch.zeros(64)).x.clone()
    pool.resample()  # the rows follow the new states
    _assert_batch_is_the_entries(pool, index)
    assert not torch.equal(pool.batch(index, torch.zeros(64)).x, before)
    _assert_batch_is_the_entries(pool, torch.zeros(0, dtype=torch.long))  # an empty draw keeps the shapes


def test_failure_parts_of_a_product_pack_with_their_gradients():
    system = ProductSystem([InvertedPendulum(), DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0)])
    x = system.domain.sample(100, generator=torch.Generator().manual_seed(1))
    points = PointSet.evaluate(system_model(system), system.failure, x, parts=system.failure_parts)
    assert points.l.shape == (100, 2) and points.grad_l.shape == (100, 2, 4)
    _assert_batch_is_the_entries(points, torch.tensor([3, 3, 0, 99]))


def test_mixed_dtypes_fall_back_to_indexing_each_tensor():
    n = 10
    fields = ModelFields(torch.zeros(n, 2), torch.zeros(n, 2, 1), torch.ones(n, 2), torch.ones(n, 2, 1))
    points = PointSet(torch.randn(n, 2), torch.randn(n, dtype=torch.float64), torch.randn(n, 2), fields)
    assert PackedRows.of([points.x, points.l]) is None
    _assert_batch_is_the_entries(points, torch.tensor([1, 4, 4]))
    assert points.batch(torch.tensor([1]), torch.zeros(1)).l.dtype == torch.float64
