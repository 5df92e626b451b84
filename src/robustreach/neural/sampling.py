"""Collocation points for the value network: states with their model fields, a uniform pool, adaptive points.

Why sets with precomputed fields: the uncertain model's fields (``f1bar, f2bar, D1, D2``) may come from an
ensemble of neural networks, whose evaluation would cost more than the value network's own step if done
on fresh states every step. So ``model.fields`` is evaluated once on a pool of uniformly drawn states,
together with the failure function and its gradient, and every step draws its points from the pool by
index (a fresh time-to-go for each).

At high dimension uniform points almost never see the safe set (0.06% of the 6-D box of three pendulums),
so :class:`AdaptivePoints` keeps a second, small set chosen by scoring candidate ``(x, tau)`` pairs with the
network itself: its residual, or its closeness to the zero level set ``-|V(x, tau)|``. In ``boundary``
mode part of the candidates are random perturbations of the points kept last time, so the set follows the
network's zero level set into regions of tiny volume that uniform candidates never reach; the model's
fields are evaluated only for the perturbed states that are kept.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from ..uncertainty.model import ModelFields, UncertainModel
from .networks import failure_with_gradient, parts_with_gradient

Failure = Callable[[Tensor], Tensor]
# States per model evaluation: an ensemble of 5 x 2 sub-nets 512 wide holds 10 x chunk x 512 floats a layer
# (65,536 states: 1.3 GiB a layer, the TurtleBot stage's 4.4 GiB peak; 8,192: 170 MiB).
FIELD_CHUNK = 8192


def fields_in_chunks(model: UncertainModel, x: Tensor, chunk: int = FIELD_CHUNK) -> ModelFields:
    """``model.fields(x)`` a ``chunk`` of states at a time (peak memory flat in the number of states)."""
    if x.shape[0] <= chunk:
        return model.fields(x).map(lambda t: t.detach().to(torch.float32))
    parts = [model.fields(x[i:i + chunk]).map(lambda t: t.detach().to(torch.float32)) for i in range(0, x.shape[0], chunk)]
    return ModelFields(*(torch.cat([getattr(p, k) for p in parts]) for k in ("f1", "f2", "D1", "D2")))


@dataclass
class PointBatch:
    """One training batch: states, times-to-go, failure values/gradients and model fields, all indexed alike."""

    x: Tensor        # (B, n)
    tau: Tensor      # (B,)
    l: Tensor        # (B,), or the failure parts (B, K) for a network with heads
    grad_l: Tensor   # (B, n), or (B, K, n)
    fields: ModelFields | None  # None only for scoring candidates whose fields are not evaluated yet

    def to(self, device: torch.device | str) -> "PointBatch":
        fields = None if self.fields is None else self.fields.map(lambda t: t.to(device))
        return PointBatch(self.x.to(device), self.tau.to(device), self.l.to(device), self.grad_l.to(device), fields)

    def with_times(self, tau: Tensor) -> "PointBatch":
        return PointBatch(self.x, tau, self.l, self.grad_l, self.fields)


class PackedRows:
    """Tensors that share their first axis, stored side by side as one row a point, so that drawing points is
    one gather of whole rows. Read at random rows of a large pool, separate tensors cost a cache miss for each
    tensor and point: a 6-D batch of 4,096 from a pool of 200,000 took 2.3 ms of a 66 ms step that way, and
    0.5 ms as rows. The rows duplicate the tensors (the pool's memory twice); the parts come back contiguous.
    """

    def __init__(self, rows: Tensor, shapes: list[tuple[int, ...]]) -> None:
        self.rows, self.shapes = rows, shapes
        self.widths = [math.prod(shape) for shape in shapes]

    @classmethod
    def of(cls, tensors: list[Tensor]) -> "PackedRows | None":
        """The rows of ``tensors``; None where they cannot share one (dtypes or devices differ)."""
        first = tensors[0]
        if any(t.dtype != first.dtype or t.device != first.device or t.shape[0] != first.shape[0] for t in tensors):
            return None
        return cls(torch.cat([t.reshape(t.shape[0], -1) for t in tensors], 1), [tuple(t.shape[1:]) for t in tensors])

    def take(self, index: Tensor) -> list[Tensor]:
        """Every tensor at the rows ``index``, each contiguous."""
        picked = self.rows.index_select(0, index)
        return [part.contiguous().view(-1, *shape) for part, shape in zip(picked.split(self.widths, 1), self.shapes)]


class PointSet:
    """States with their failure values, failure gradients and model fields (evaluated once, on the CPU)."""

    def __init__(self, x: Tensor, l: Tensor, grad_l: Tensor, fields: ModelFields) -> None:
        self.x, self.l, self.grad_l = x, l, grad_l
        self.fields = fields.map(lambda t: t.detach().to(torch.float32))
        self._rows = PackedRows.of([self.x, self.l, self.grad_l, self.fields.f1, self.fields.f2, self.fields.D1,
                                    self.fields.D2])

    @classmethod
    def evaluate(cls, model: UncertainModel, failure: Failure, x: Tensor, chunk: int = FIELD_CHUNK,
                 parts: Failure | None = None) -> "PointSet":
        """Fields, ``l`` and ``grad l`` at ``x``; with ``parts`` (``x -> (B, K)``), the parts and their gradients."""
        x = x.detach().to(torch.float32)
        l, grad_l = parts_with_gradient(parts, x) if parts is not None else failure_with_gradient(failure, x)
        return cls(x, l, grad_l, fields_in_chunks(model, x, chunk))

    @property
    def size(self) -> int:
        return int(self.x.shape[0])

    def _entries(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor, ModelFields]:
        """``x, l, grad_l, fields`` at the rows ``index`` (from the packed rows where there are)."""
        if self._rows is None:
            return self.x[index], self.l[index], self.grad_l[index], self.fields.map(lambda t: t[index])
        x, l, grad_l, f1, f2, d1, d2 = self._rows.take(index)
        return x, l, grad_l, ModelFields(f1, f2, d1, d2)

    def batch(self, index: Tensor, tau: Tensor) -> PointBatch:
        """The entries ``index`` paired with times-to-go (or unit times) ``tau``."""
        x, l, grad_l, fields = self._entries(index)
        return PointBatch(x, tau, l, grad_l, fields)

    def take(self, index: Tensor) -> "PointSet":
        return PointSet(*self._entries(index))

    @staticmethod
    def concat(sets: list["PointSet"]) -> "PointSet":
        sets = [s for s in sets if s.size]
        cat = lambda key: torch.cat([getattr(s, key) for s in sets])  # noqa: E731
        fields = ModelFields(*(torch.cat([getattr(s.fields, k) for s in sets]) for k in ("f1", "f2", "D1", "D2")))
        return PointSet(cat("x"), cat("l"), cat("grad_l"), fields)


class PointPool(PointSet):
    """Uniform states over the model's domain with their fields, drawn from the caller's generator
    (seeded per rank, so data-parallel processes hold different pools)."""

    def __init__(self, model: UncertainModel, failure: Failure, size: int, generator: torch.Generator,
                 flat_below: float | None = None, flat_keep: float = 1.0, parts: Failure | None = None) -> None:
        if size < 1:
            raise ValueError(f"pool size must be positive, got {size}")
        if not 0.0 < flat_keep <= 1.0:
            raise ValueError(f"flat_keep must lie in (0, 1], got {flat_keep}")
        self.model, self.failure, self.generator, self.pool_size = model, failure, generator, int(size)
        self.flat_below, self.flat_keep, self.parts = flat_below, float(flat_keep), parts
        self.resample()

    def _draw_states(self) -> Tensor:
        """Uniform states; with ``flat_below``, those with ``l < flat_below`` kept at rate ``flat_keep``.

        With a value floor ``c`` the value is exactly ``-c`` with zero gradient wherever ``l <= -c``, so
        states deep in that region teach the network one constant; thinning them puts the pool where
        the value has shape (the thinning uses only the failure function, never a solution).
        """
        dom = self.model.domain
        if self.flat_below is None or self.flat_keep >= 1.0:
            return dom.sample(self.pool_size, generator=self.generator)
        parts, have = [], 0
        while have < self.pool_size:
            x = dom.sample(self.pool_size, generator=self.generator)
            with torch.no_grad():
                l = self.failure(x)
            keep = (l >= self.flat_below) | (torch.rand(x.shape[0], generator=self.generator) < self.flat_keep)
            parts.append(x[keep])
            have += int(keep.sum())
        return torch.cat(parts)[:self.pool_size]

    def resample(self) -> None:
        """Draw new pool states and evaluate the model fields and the failure function on them (once).

        Uniform over the whole domain, the failure set included: a value there is not just ``l`` (the
        VI transports values along trajectories into the failure set), and a pool restricted to
        ``{l > -0.05}`` left the network optimistic (4-D product: IoU 0.11 against 0.57 uniform, 400 steps).
        """
        fresh = PointSet.evaluate(self.model, self.failure, self._draw_states(), parts=self.parts)
        PointSet.__init__(self, fresh.x, fresh.l, fresh.grad_l, fresh.fields)

    def random_indices(self, count: int) -> Tensor:
        return torch.randint(0, self.size, (count,), generator=self.generator)


# A scorer maps candidate points (times-to-go in ``tau``; fields may be None for perturbed states) to
# scores; the highest are kept.
Scorer = Callable[[PointBatch], Tensor]


class AdaptivePoints:
    """The highest-scoring ``(state, unit time)`` pairs of the last scan, as a :class:`PointSet`.

    Unit times ``u = tau / tau_max`` (at the scan) are kept, so the points follow the time curriculum.
    proposal_fraction: share of each scan's candidates that perturb kept points (``boundary`` sampling);
    proposal_scale: their standard deviation as a share of each domain width (time: of ``tau_max``).
    """

    def __init__(self, model: UncertainModel, failure: Failure, proposal_fraction: float = 0.0,
                 proposal_scale: float = 0.05, parts: Failure | None = None) -> None:
        self.model, self.failure, self.parts = model, failure, parts
        self.proposal_fraction, self.proposal_scale = float(proposal_fraction), float(proposal_scale)
        self.points: PointSet | None = None
        self.unit_time: Tensor | None = None

    @property
    def ready(self) -> bool:
        return self.points is not None and self.points.size > 0

    def _proposals(self, count: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """States and unit times near kept points: Gaussian steps, wrapped (periodic) or reflected into the box."""
        assert self.points is not None and self.unit_time is not None
        dom = self.model.domain
        pick = torch.randint(0, self.points.size, (count,), generator=generator)
        lo, hi = dom.tensors()
        step = torch.randn(count, dom.dim, generator=generator) * (self.proposal_scale * (hi - lo))
        x = self.points.x[pick] + step
        x = torch.where(x < lo, 2 * lo - x, torch.where(x > hi, 2 * hi - x, x))  # reflect once
        x = dom.wrap(torch.minimum(torch.maximum(x, lo), hi))
        u = self.unit_time[pick] + self.proposal_scale * torch.randn(count, generator=generator)
        return x, 1.0 - (1.0 - u).abs().clamp(max=1.0)  # reflected at 1, kept in [0, 1]

    @torch.no_grad()
    def refresh(self, pool: PointPool, scorer: Scorer, candidates: int, keep: int, tau_max: float,
                generator: torch.Generator, time_min: float = 0.0) -> None:
        """Score ``candidates`` pairs (pool states, and perturbations of kept points) and keep the top ``keep``.

        Fresh candidates get unit times uniform in ``[time_min, 1]`` (near 1: the zero level set at the
        curriculum's frontier ``tau_max``, which moves inward as it grows).
        """
        n_prop = int(self.proposal_fraction * candidates) if self.ready else 0
        idx = pool.random_indices(candidates - n_prop)
        u_pool = time_min + (1.0 - time_min) * torch.rand(idx.numel(), generator=generator)
        scores = [scorer(pool.batch(idx, tau_max * u_pool))]
        if n_prop:
            xp, up = self._proposals(n_prop, generator)
            lp, gp = (parts_with_gradient(self.parts, xp) if self.parts is not None
                      else failure_with_gradient(self.failure, xp))
            scores.append(scorer(PointBatch(xp, tau_max * up, lp, gp, None)))
        score = torch.cat(scores)
        top = torch.topk(score, max(1, min(keep, score.numel()))).indices
        from_pool, from_prop = top[top < idx.numel()], top[top >= idx.numel()] - idx.numel()
        parts, times = [pool.take(idx[from_pool])], [u_pool[from_pool]]
        if n_prop and from_prop.numel():
            parts.append(PointSet.evaluate(self.model, self.failure, xp[from_prop], parts=self.parts))
            times.append(up[from_prop])
        self.points, self.unit_time = PointSet.concat(parts), torch.cat(times)

    def draw(self, count: int, generator: torch.Generator) -> PointBatch:
        """``count`` kept points at random, with their unit times."""
        assert self.points is not None and self.unit_time is not None
        pick = torch.randint(0, self.points.size, (count,), generator=generator)
        return self.points.batch(pick, self.unit_time[pick])

    def state_dict(self) -> dict:
        if not self.ready:
            return {}
        assert self.points is not None
        return {"x": self.points.x.clone(), "unit_time": self.unit_time.clone()}

    def load_state_dict(self, state: dict) -> None:
        """Restore kept points (their fields are evaluated again: the model is not in the checkpoint)."""
        if state and "x" in state:
            self.points = PointSet.evaluate(self.model, self.failure, state["x"], parts=self.parts)
            self.unit_time = state["unit_time"].float()


def concat_batches(batches: list[PointBatch]) -> PointBatch:
    """One batch from several (same devices)."""
    cat = lambda key: torch.cat([getattr(b, key) for b in batches])  # noqa: E731
    fields = ModelFields(*(torch.cat([getattr(b.fields, k) for b in batches]) for k in ("f1", "f2", "D1", "D2")))
    return PointBatch(cat("x"), cat("tau"), cat("l"), cat("grad_l"), fields)
