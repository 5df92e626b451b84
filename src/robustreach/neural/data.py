"""``CollocationData``: the Lightning DataModule of a value fit, which owns every collocation point.

It holds the uniform :class:`~robustreach.neural.sampling.PointPool` and the adaptive points, and its
train loader is an endless stream of :class:`~robustreach.neural.sampling.PointBatch` objects whose
``tau`` are *unit* times in ``[0, 1]``: the module scales them by its curriculum's ``tau_max`` (counters
live in the module, derived from ``global_step``). The module asks the data module to rescan the adaptive
points with its own scorer (:meth:`CollocationData.refresh`), since scoring needs the network.

Data parallel: each rank seeds its generator with ``seed + 7919 * rank``, so ranks hold different pools
and draw different points; the Trainer's DDP strategy averages the gradients. The generator state and
the adaptive points are saved in Lightning checkpoints (``state_dict``), so a resumed fit draws on.
"""
from __future__ import annotations

from typing import Any, Callable, Iterator

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, IterableDataset

from ..systems.edges import head_parts
from ..uncertainty.model import UncertainModel
from .config import ValueTrainingConfig
from .sampling import AdaptivePoints, PointBatch, PointPool, Scorer, concat_batches


class _Stream(IterableDataset):
    """Endless batches drawn by the data module (no workers: the draws share its generator)."""

    def __init__(self, data: "CollocationData") -> None:
        self.data = data

    def __iter__(self) -> Iterator[PointBatch]:
        while True:
            yield self.data.draw()


class _OneItem(Dataset):
    """Validation evaluates the reference once a run: one dummy item."""

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> int:
        return i


class CollocationData(L.LightningDataModule):
    """Uniform and adaptive collocation points of the uncertain ``model`` with failure function ``failure``."""

    def __init__(self, model: UncertainModel, failure: Callable[[Tensor], Tensor], config: ValueTrainingConfig) -> None:
        super().__init__()
        self.model, self.failure, self.config = model, failure, config
        # A network with heads trains on the failure function's parts (B, K) and their gradients.
        self.parts = head_parts(failure, model.domain) if config.heads == "parts" else None
        proposals = config.proposal_fraction if config.sampling in ("boundary", "safe") else 0.0
        self.adaptive = AdaptivePoints(model, failure, proposals, config.proposal_scale, self.parts)
        self.pool: PointPool | None = None
        self.generator: torch.Generator | None = None
        self._pending: dict | None = None
        self.scans = 0  # adaptive rescans so far (saved with the checkpoint)

    def setup(self, stage: str) -> None:
        if self.pool is not None:
            return
        rank = self.trainer.global_rank if self.trainer is not None else 0
        self.generator = torch.Generator().manual_seed(self.config.seed + 7919 * rank)
        cfg = self.config
        flat_below = -2.0 * cfg.value_floor if cfg.value_floor > 0 else None  # V = -c, grad V = 0 well below
        self.pool = PointPool(self.model, self.failure, cfg.pool_size, self.generator, flat_below, cfg.pool_flat_keep,
                              self.parts)
        if self._pending is not None:
            self._restore(self._pending)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_Stream(self), batch_size=None)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(_OneItem(), batch_size=None)

    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        return batch.to(device) if isinstance(batch, PointBatch) else super().transfer_batch_to_device(
            batch, device, dataloader_idx)

    # ---- drawing ---------------------------------------------------------------------------------
    def draw(self) -> PointBatch:
        """One step's points: uniform pool states, plus the adaptive share once a scan has run (unit times)."""
        assert self.pool is not None and self.generator is not None
        cfg, B = self.config, self.config.batch_points
        n_hard = int(cfg.residual_fraction * B) if cfg.sampling != "uniform" and self.adaptive.ready else 0
        idx = self.pool.random_indices(B - n_hard)
        batch = self.pool.batch(idx, torch.rand(idx.numel(), generator=self.generator))
        return concat_batches([batch, self.adaptive.draw(n_hard, self.generator)]) if n_hard else batch

    def refresh(self, scorer: Scorer, tau_max: float) -> None:
        """Rescan the adaptive points with the module's ``scorer`` at the current ``tau_max``."""
        assert self.pool is not None and self.generator is not None
        cfg = self.config
        self.adaptive.refresh(self.pool, scorer, cfg.residual_candidates,
                              int(cfg.residual_keep * cfg.residual_candidates), tau_max, self.generator,
                              cfg.candidate_time_min)
        self.scans += 1

    def rollout_starts(self, count: int) -> Tensor:
        """``count`` start states for rollout targets: half adaptive points (once there are any), the rest pool states."""
        assert self.pool is not None and self.generator is not None
        n_adaptive = count // 2 if self.adaptive.ready else 0
        x = self.pool.x[self.pool.random_indices(count - n_adaptive)]
        if n_adaptive:
            x = torch.cat([x, self.adaptive.draw(n_adaptive, self.generator).x])
        return x

    def resample_pool(self) -> None:
        assert self.pool is not None
        self.pool.resample()

    # ---- checkpoint state --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        if self.generator is None:
            return {}
        return {"generator": self.generator.get_state(), "adaptive": self.adaptive.state_dict(), "scans": self.scans}

    def load_state_dict(self, state: dict) -> None:
        # Lightning restores data-module state after setup; keep it for setup if it comes first.
        if self.pool is None:
            self._pending = dict(state)
        else:
            self._restore(state)

    def _restore(self, state: dict) -> None:
        if not state:
            return
        assert self.generator is not None
        self.generator.set_state(state["generator"])
        self.adaptive.load_state_dict(state.get("adaptive", {}))
        self.scans = int(state.get("scans", 0))


__all__ = ["CollocationData"]
