"""Where calibration data comes from, and the check that it was not trained on.

A conformal guarantee holds only for calibration samples the model never saw. Two sources:

- a separate dataset file (``model.calibration_data``);
- the ensemble's own calibration split: an ensemble trained by ``fit-ensemble`` from a file records in its
  checkpoint the data path, split fractions and seed (``datamodule_hyper_parameters``), so the
  calibration split (third fraction) is rebuilt exactly as the data module drew it.

Whenever the training split can be found (``model.training_data``, or the checkpoint's record), the
calibration samples are compared with it row by row and an overlap is refused.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.dataset import TransitionDataset
from ..errors import ConfigError, UserError


class CalibrationOverlapError(UserError, ValueError):
    """Calibration samples that the model was trained on: no coverage guarantee would hold."""


@dataclass(frozen=True)
class HeldOut:
    """Calibration samples with their description and what is known of the training data."""

    calibration: TransitionDataset
    description: str
    training: TransitionDataset | None
    training_description: str


def _input_rows(data: TransitionDataset) -> np.ndarray:
    # One opaque key per (state, control) row: equal keys are bit-identical inputs.
    rows = np.ascontiguousarray(np.concatenate([data.states, data.controls], axis=1), dtype=np.float32)
    return rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).ravel()


def overlap_count(calibration: TransitionDataset, training: TransitionDataset) -> int:
    """How many calibration samples have a (state, control) input identical to a training sample's."""
    return int(np.isin(_input_rows(calibration), _input_rows(training)).sum())


def check_disjoint(calibration: TransitionDataset, training: TransitionDataset, what: str = "training data") -> str:
    """Raise :class:`CalibrationOverlapError` if any calibration input occurs in ``training``.

    Returns a one-line description of the check, for the calibration record.
    """
    shared = overlap_count(calibration, training)
    if shared:
        raise CalibrationOverlapError(
            f"{shared} of {len(calibration)} calibration samples also occur in the {what} ({len(training)} samples): "
            "calibration data must be held out from training (use the ensemble's calibration split, or data "
            "collected separately)")
    return f"disjoint from the {what} ({len(training)} samples, row by row)"


def ensemble_data_record(ensemble_path: str | Path) -> dict:
    """The data-module settings an ensemble checkpoint records (``{}`` when it records none).

    Keys when present: ``data`` (path of the training file; only when training was given a path),
    ``fractions`` (train, validation, calibration), ``seed``.
    """
    import torch

    ckpt = torch.load(Path(ensemble_path), map_location="cpu", weights_only=True)
    record = ckpt.get("datamodule_hyper_parameters") if isinstance(ckpt, dict) else None
    return dict(record or {})


def _splits(record: dict) -> tuple[TransitionDataset, TransitionDataset | None]:
    """The train and calibration splits of the file a checkpoint's data record names."""
    from ..data.datamodule import TransitionDataModule

    dm = TransitionDataModule(record["data"], fractions=tuple(record.get("fractions", (0.8, 0.1, 0.1))),
                              seed=int(record.get("seed", 0)))
    return dm.train_set, dm.calibration_set


def held_out_data(calibration_data: str | None, ensemble_path: str | None,
                  training_data: str | None = None) -> HeldOut:
    """Calibration samples for ``calibrated`` bounds, and the training data to check them against.

    Args:
        calibration_data: a dataset file; ``None`` takes the ensemble checkpoint's calibration split.
        ensemble_path: the ensemble checkpoint (its data record locates the training split).
        training_data: a dataset file the ensemble was trained on, when the checkpoint does not say.
    """
    record = ensemble_data_record(ensemble_path) if ensemble_path else {}
    data_path = record.get("data")
    train_split, cal_split = (None, None)
    if data_path and Path(data_path).is_file():
        train_split, cal_split = _splits(record)
    if calibration_data:
        calibration = TransitionDataset.load(calibration_data)
        description = f"{calibration_data} ({len(calibration)} samples)"
    elif cal_split is not None:
        calibration = cal_split
        fr = tuple(record.get("fractions", ()))
        description = (f"calibration split of {data_path} (fractions {list(fr)}, seed {record.get('seed', 0)}; "
                       f"{len(calibration)} samples)")
    else:
        why = ("records no training data file" if not data_path else
               f"names {data_path}, which is missing" if train_split is None else
               f"has no calibration split (fractions {list(record.get('fractions', ()))})")
        raise ConfigError(f"calibrated bounds need held-out calibration samples: set model.calibration_data to a "
                         f"dataset file collected apart from the training data (the ensemble checkpoint "
                         f"{ensemble_path} {why})")
    if training_data:
        return HeldOut(calibration, description, TransitionDataset.load(training_data), f"training data {training_data}")
    if train_split is not None:
        return HeldOut(calibration, description, train_split, f"training split of {data_path}")
    return HeldOut(calibration, description, None,
                   "the ensemble checkpoint records no training data file (set model.training_data to check)")
