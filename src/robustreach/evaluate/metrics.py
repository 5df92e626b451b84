"""Set metrics against a reference safe set ``S*``, on boolean masks over the same points: the one
implementation every study, solver validation and benchmark uses.

``safe_set_recovered`` is the paper's "percent safe set recovered", ``|R & S*| / |S*|``; it rewards a
large ``R`` however unsafe, so it is always reported beside ``false_safe = |R \\ S*| / |R|``.

The empty-set rule (one for every share): a share whose denominator set is empty takes the value of
perfect agreement: ``recovered = 1`` and ``missed = 0`` when ``S*`` is empty (nothing to recover),
``false_safe = 0`` when ``R`` is empty (nothing claimed), ``iou = 1`` when both are empty.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch


def as_mask(a: Any, level: float | None = None) -> np.ndarray:
    """A boolean numpy mask from a boolean array/tensor, or from values thresholded as ``a > level``."""
    arr = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    if arr.dtype == bool:
        if level is not None:
            raise ValueError("a boolean mask takes no level")
        return arr
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"expected a boolean mask or numeric values, got dtype {arr.dtype}")
    if level is None:
        raise ValueError("numeric values need a level (the safe set is values > level); pass level=0.0")
    if not np.isfinite(arr).all():
        raise ValueError("values contain NaN or inf; the set they define is unknown")
    return arr > level


def _pair(recovered: Any, truth: Any) -> tuple[np.ndarray, np.ndarray]:
    r, s = as_mask(recovered), as_mask(truth)
    if r.shape != s.shape:
        raise ValueError(f"masks differ in shape: {r.shape} vs {s.shape} (they must be on the same grid)")
    return r, s


def _share(part: int, total: int, empty: float) -> float:
    return float(part) / total if total else empty


def safe_set_recovered(recovered: Any, truth: Any) -> float:
    """``|R & S*| / |S*|`` in [0, 1] (1 if ``S*`` is empty: nothing to recover)."""
    r, s = _pair(recovered, truth)
    return _share(int((r & s).sum()), int(s.sum()), 1.0)


def false_safe(recovered: Any, truth: Any) -> float:
    """``|R \\ S*| / |R|`` in [0, 1]: the share of the claimed safe set that is not safe (0 if ``R`` is empty)."""
    r, s = _pair(recovered, truth)
    return _share(int((r & ~s).sum()), int(r.sum()), 0.0)


def iou(a: Any, b: Any) -> float:
    """Intersection over union ``|A & B| / |A | B|`` (1 for two empty sets: they agree)."""
    x, y = _pair(a, b)
    return _share(int((x & y).sum()), int((x | y).sum()), 1.0)


@dataclass(frozen=True)
class SetComparison:
    """Every share at once, plus the set sizes (in points) and the share of all points that ``R`` covers.

    ``missed = |S* \\ R| / |S*|`` (``1 - recovered``); ``contained``: ``R`` lies inside ``S*``.
    """

    recovered: float
    false_safe: float
    iou: float
    missed: float
    contained: bool
    safe_share: float
    size: int
    truth_size: int

    def to_dict(self) -> dict:
        return asdict(self)


def compare_sets(recovered: Any, truth: Any) -> SetComparison:
    """:class:`SetComparison` of a recovered safe set against the ground truth."""
    r, s = _pair(recovered, truth)
    rec, fs = safe_set_recovered(r, s), false_safe(r, s)
    return SetComparison(rec, fs, iou(r, s), 1.0 - rec, not bool((r & ~s).any()), float(r.mean()) if r.size else 0.0,
                         int(r.sum()), int(s.sum()))


__all__ = ["as_mask", "safe_set_recovered", "false_safe", "iou", "SetComparison", "compare_sets"]
