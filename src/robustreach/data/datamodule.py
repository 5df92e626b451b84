"""The LightningDataModule that feeds a :class:`TransitionDataset` to model training.

Splits the data once into train / validation / calibration parts (seeded), and serves whole batches
by tensor indexing: one ``tensor[index]`` per batch instead of per-sample ``__getitem__`` plus a
collate, which would cost more than a small network's step. Batches are tuples
``(states, controls, derivatives, index)`` where ``index`` holds the samples' positions in their split
(the ensemble's bootstrap weights are looked up by it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from .dataset import DataError, TransitionDataset


class TensorBatchDataset(Dataset):
    """A split as float32 tensors; indexing with an index tensor returns a whole batch."""

    def __init__(self, data: TransitionDataset) -> None:
        self.states = torch.as_tensor(data.states, dtype=torch.float32)
        self.controls = torch.as_tensor(data.controls, dtype=torch.float32)
        self.derivatives = torch.as_tensor(data.derivatives, dtype=torch.float32)

    def __len__(self) -> int:
        return self.states.shape[0]

    def __getitem__(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.states[index], self.controls[index], self.derivatives[index], index


class BatchIndexSampler(Sampler):
    """Yields index tensors of ``batch_size`` (the last may be smaller) covering ``0..N-1`` once.

    With ``shuffle`` the order is a permutation drawn from a generator seeded by ``(seed, epoch)``;
    Lightning calls :meth:`set_epoch` every epoch, so a run resumed from a checkpoint sees the same
    batches as an uninterrupted one.
    """

    def __init__(self, num_samples: int, batch_size: int, shuffle: bool, seed: int = 0) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.num_samples, self.batch_size, self.shuffle, self.seed = num_samples, batch_size, shuffle, seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return -(-self.num_samples // self.batch_size)

    def __iter__(self) -> Iterator[Tensor]:
        if self.shuffle:
            gen = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.num_samples, generator=gen)
        else:
            order = torch.arange(self.num_samples)
        yield from order.split(self.batch_size)


class TransitionDataModule(pl.LightningDataModule):
    """Train / validation / calibration splits of a transition dataset, with seeded shuffling.

    Args:
        data: a :class:`TransitionDataset` or the path of one saved with ``TransitionDataset.save``.
        fractions: ``(train, validation, calibration)`` shares, non-negative, summing to 1. The
            calibration split is held out from training for conformal bounds and coverage reports.
        seed: seeds both the split and the per-epoch shuffling.
        batch_size: training and evaluation batch size (paper: 256).
        num_workers: DataLoader workers; 0 (the default) is fastest for in-memory tensors.

    The ensemble reads its normalisation statistics from :attr:`train_set` (in its ``setup``).
    """

    def __init__(self, data: TransitionDataset | str | Path, fractions: Sequence[float] = (0.8, 0.1, 0.1),
                 seed: int = 0, batch_size: int = 256, num_workers: int = 0) -> None:
        super().__init__()
        fractions = tuple(float(f) for f in fractions)
        if len(fractions) != 3:
            raise ValueError(f"fractions must be (train, validation, calibration), got {list(fractions)}")
        if abs(sum(fractions) - 1.0) > 1e-6 or min(fractions) < 0 or fractions[0] == 0:
            raise ValueError(f"split fractions must be non-negative, sum to 1 and train > 0, got {list(fractions)}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        # The settings (and a path, never the arrays) go into checkpoints as datamodule hyper-parameters.
        self.save_hyperparameters(ignore=["data"])
        if not isinstance(data, TransitionDataset):
            self.hparams["data"] = str(data)
        self.data = data
        self.fractions, self.seed = fractions, seed
        self.batch_size, self.num_workers = batch_size, num_workers
        self._splits: list[TransitionDataset] | None = None
        self._dataset: TransitionDataset | None = None

    def setup(self, stage: str | None = None) -> None:
        """Load (if a path) and split the data; idempotent. A split of fraction 0 is ``None``."""
        if self._splits is not None:
            return
        dataset = self.data if isinstance(self.data, TransitionDataset) else TransitionDataset.load(self.data)
        source = dataset.meta.get("source", "<memory>")
        # The same rounding as TransitionDataset.split, checked first so the error names the split.
        sizes = np.diff(np.round(np.cumsum([0.0, *self.fractions]) * len(dataset)).astype(int))
        for name, frac, size in zip(("train", "validation", "calibration"), self.fractions, sizes):
            if frac > 0 and size == 0:
                raise DataError(f"{source}: {len(dataset)} samples leave the {name} split "
                                f"(fraction {frac:g}) empty; collect more data or change the fractions")
        # TransitionDataset cannot be empty, so only the non-zero parts are split off.
        parts = iter(dataset.split([f for f in self.fractions if f > 0], self.seed))
        self._dataset = dataset
        self._splits = [next(parts) if f > 0 else None for f in self.fractions]

    def _split(self, i: int) -> TransitionDataset | None:
        self.setup()
        assert self._splits is not None
        return self._splits[i]

    @property
    def dataset(self) -> TransitionDataset:
        """The whole dataset, before splitting."""
        self.setup()
        assert self._dataset is not None
        return self._dataset

    @property
    def train_set(self) -> TransitionDataset:
        part = self._split(0)
        assert part is not None  # the train fraction is checked to be positive
        return part

    @property
    def val_set(self) -> TransitionDataset | None:
        """The validation split, or ``None`` when its fraction is 0."""
        return self._split(1)

    @property
    def calibration_set(self) -> TransitionDataset | None:
        """The calibration split, or ``None`` when its fraction is 0."""
        return self._split(2)

    def _loader(self, data: TransitionDataset, shuffle: bool) -> DataLoader:
        # batch_size=None: the sampler already yields whole batches of indices, no collation needed.
        sampler = BatchIndexSampler(len(data), self.batch_size, shuffle, self.seed)
        return DataLoader(TensorBatchDataset(data), sampler=sampler, batch_size=None,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader | list:
        return [] if self.val_set is None else self._loader(self.val_set, shuffle=False)

    def calibration_dataloader(self) -> DataLoader:
        """Batches of the calibration split (not used by training)."""
        if self.calibration_set is None:
            raise ValueError("this data module has no calibration split (its fraction is 0)")
        return self._loader(self.calibration_set, shuffle=False)
