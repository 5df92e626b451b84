"""Collocation points for the value network: a fixed pool of states with their model fields, sampled each step.

Why a pool: the uncertain model's fields (``f1bar, f2bar, D1, D2``) may come from an ensemble of neural
networks, whose evaluation would cost more than the value network's own step if done on fresh states
every step. So ``model.fields`` is evaluated once on a pool of uniformly drawn states (200k-1M), together
with the failure function and its gradient, and every training step draws its points (and a fresh
time-to-go for each) from the pool by index. With a pool of ``P`` states and ``B`` points a step, the
network sees each pool state about ``B * steps / P`` times at different times ``tau``; the pool can be
redrawn every so many steps (``PointPool.resample``) when that matters more than the field cost.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from ..uncertainty.model import ModelFields, UncertainModel
from .networks import failure_with_gradient


@dataclass
class PointBatch:
    """One training batch: states, times-to-go, failure values/gradients and model fields, all indexed alike."""

    x: Tensor        # (B, n)
    tau: Tensor      # (B,)
    l: Tensor        # (B,)
    grad_l: Tensor   # (B, n)
    fields: ModelFields


class PointPool:
    """Uniform states over the model's domain with their fields, failure values and failure gradients.

    The pool draws from its own ``torch.Generator`` (seeded per rank by the caller), so several
    data-parallel processes hold different pools and draw different batches.
    """

    def __init__(self, model: UncertainModel, failure: Callable[[Tensor], Tensor], size: int,
                 generator: torch.Generator, device: torch.device | str = "cpu") -> None:
        if size < 1:
            raise ValueError(f"pool size must be positive, got {size}")
        self.model = model
        self.failure = failure
        self.size = int(size)
        self.generator = generator
        self.device = torch.device(device)
        self.resample()

    def resample(self) -> None:
        """Draw new pool states and evaluate the model fields and the failure function on them (once)."""
        x = self.model.domain.sample(self.size, generator=self.generator)
        fields = self.model.fields(x)
        l, grad_l = failure_with_gradient(self.failure, x)
        self.x = x.to(self.device)
        self.fields = fields.map(lambda t: t.detach().to(self.device, torch.float32))
        self.l, self.grad_l = l.to(self.device), grad_l.to(self.device)

    def random_indices(self, count: int) -> Tensor:
        return torch.randint(0, self.size, (count,), generator=self.generator).to(self.device)

    def random_times(self, count: int, tau_max: float) -> Tensor:
        return (tau_max * torch.rand(count, generator=self.generator)).to(self.device)

    def batch(self, index: Tensor, tau: Tensor) -> PointBatch:
        """Gather the pool entries ``index`` paired with times-to-go ``tau``."""
        return PointBatch(self.x[index], tau, self.l[index], self.grad_l[index], self.fields.map(lambda t: t[index]))


class HardPointBuffer:
    """The highest-scoring ``(pool index, tau)`` pairs found in the last scan.

    Every ``refresh_every`` steps the module scores ``candidates`` random pairs (by ``|residual|`` for
    residual-weighted sampling, by ``-|V|`` for sampling near the zero level set) and keeps the top
    ``keep`` of them; between scans a share of each batch is drawn from this buffer.
    """

    def __init__(self) -> None:
        self.index: Tensor | None = None
        self.tau: Tensor | None = None

    @property
    def ready(self) -> bool:
        return self.index is not None and self.index.numel() > 0

    def update(self, index: Tensor, tau: Tensor, score: Tensor, keep: int) -> None:
        keep = max(1, min(keep, score.numel()))
        top = torch.topk(score, keep).indices
        self.index, self.tau = index[top], tau[top]

    def draw(self, count: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        assert self.index is not None and self.tau is not None
        pick = torch.randint(0, self.index.numel(), (count,), generator=generator).to(self.index.device)
        return self.index[pick], self.tau[pick]
