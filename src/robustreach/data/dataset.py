"""The transition dataset ``(x_i, u_i, xdot_i)`` handed from data collection to model learning."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import UserError

FORMAT = "robustreach-transitions-v1"


class DataError(UserError, ValueError):
    """Bad input data; the message names the file and, where it applies, the file's line number."""


def sniff(path: Path) -> str:
    """What a file holds, from its first bytes: ``empty``, ``zip`` (npz, torch), ``text`` or ``binary``."""
    with open(path, "rb") as fh:
        head = fh.read(512)
    if not head:
        return "empty"
    if head.startswith(b"PK"):
        return "zip"
    try:
        # A multi-byte character cut at the 512th byte is still text.
        head.decode("utf-8") if len(head) < 512 else head[:-4].decode("utf-8")
    except UnicodeDecodeError:
        return "binary"
    return "binary" if b"\x00" in head else "text"


@dataclass
class TransitionDataset:
    """Samples of a control-affine plant: states ``(N, n)``, controls ``(N, m)``, derivatives ``(N, n)``."""

    states: np.ndarray
    controls: np.ndarray
    derivatives: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, dtype=np.float32)
        self.controls = np.asarray(self.controls, dtype=np.float32)
        self.derivatives = np.asarray(self.derivatives, dtype=np.float32)
        self.validate(self.meta.get("source", "<memory>"))

    def validate(self, source: str, min_samples: int = 1) -> None:
        """Raise :class:`DataError` for wrong shapes, non-finite rows or too few samples."""
        s, u, d = self.states, self.controls, self.derivatives
        if s.ndim != 2 or u.ndim != 2 or d.ndim != 2:
            raise DataError(f"{source}: states, controls and derivatives must be 2-D, got shapes "
                            f"{s.shape}, {u.shape}, {d.shape}")
        if not len(s) == len(u) == len(d):
            raise DataError(f"{source}: {len(s)} states, {len(u)} controls and {len(d)} derivatives differ in count")
        if s.shape != d.shape:
            raise DataError(f"{source}: derivatives {d.shape} must match states {s.shape}")
        if len(s) < min_samples:
            raise DataError(f"{source}: {len(s)} samples, at least {min_samples} needed")
        bad = ~(np.isfinite(s).all(1) & np.isfinite(u).all(1) & np.isfinite(d).all(1))
        if bad.any():
            rows = np.flatnonzero(bad)
            raise DataError(f"{source}: non-finite (NaN/inf) values in sample {rows[0]} (0-based)"
                            + (f" and {len(rows) - 1} more rows" if len(rows) > 1 else ""))

    def __len__(self) -> int:
        return len(self.states)

    @property
    def state_dim(self) -> int:
        return self.states.shape[1]

    @property
    def control_dim(self) -> int:
        return self.controls.shape[1]

    def subset(self, index: Sequence[int] | np.ndarray) -> "TransitionDataset":
        index = np.asarray(index)
        return TransitionDataset(self.states[index], self.controls[index], self.derivatives[index], dict(self.meta))

    def split(self, fractions: Sequence[float], seed: int = 0) -> list["TransitionDataset"]:
        """Seeded random split into parts of the given fractions (they must sum to 1)."""
        if abs(sum(fractions) - 1.0) > 1e-6 or any(f < 0 for f in fractions):
            raise ValueError(f"split fractions must be non-negative and sum to 1, got {list(fractions)}")
        order = np.random.default_rng(seed).permutation(len(self))
        bounds = np.round(np.cumsum([0.0, *fractions]) * len(self)).astype(int)
        return [self.subset(order[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]

    @classmethod
    def concatenate(cls, parts: Sequence["TransitionDataset"]) -> "TransitionDataset":
        """One dataset from several (the first part's metadata is kept)."""
        if not parts:
            raise ValueError("nothing to concatenate")
        return cls(np.concatenate([p.states for p in parts]), np.concatenate([p.controls for p in parts]),
                   np.concatenate([p.derivatives for p in parts]), dict(parts[0].meta))

    def save(self, path: str | Path) -> Path:
        """Write the dataset to ``path`` (an ``.npz``) atomically: an interrupted save keeps the old file."""
        from ..files import save_npz

        return save_npz(path, states=self.states, controls=self.controls, derivatives=self.derivatives,
                        meta=json.dumps(self.meta), format=FORMAT)

    @classmethod
    def load(cls, path: str | Path) -> "TransitionDataset":
        """Load a dataset written by :meth:`save`; every problem is a :class:`DataError` naming the file."""
        path = Path(path)
        if not path.is_file():
            raise DataError(f"{path}: no such dataset file" + (" (it is a folder)" if path.is_dir() else ""))
        kind = sniff(path)
        if kind != "zip":
            hint = {"empty": "the file is empty",
                    "text": "it is a text file, e.g. a CSV log: turn it into a dataset with `robustreach collect "
                            "--trajectories.path=FILE ...` (load_trajectories)",
                    "binary": "it is not a zip archive"}[kind]
            raise DataError(f"{path}: not a robustreach transition dataset (.npz): {hint}")
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z.files or str(z["format"]) != FORMAT:
                    raise DataError(f"{path}: not a robustreach transition dataset (use `load_trajectories` "
                                    "for your own trajectory files)")
                missing = [k for k in ("states", "controls", "derivatives", "meta") if k not in z.files]
                if missing:
                    raise DataError(f"{path}: transition dataset without {missing}")
                arrays = {k: z[k] for k in ("states", "controls", "derivatives")}
                meta = json.loads(str(z["meta"]))
        except DataError:
            raise
        except Exception as exc:  # zip/CRC/header errors from a truncated or damaged file, bad JSON
            raise DataError(f"{path}: cannot read dataset ({type(exc).__name__}: {str(exc)[:200]})") from None
        for k, a in arrays.items():
            if a.dtype.kind not in "biuf":
                raise DataError(f"{path}: dataset array {k!r} holds {a.dtype} values, not numbers")
        if not isinstance(meta, dict):
            raise DataError(f"{path}: dataset metadata is not a JSON object")
        meta["source"] = str(path)
        return cls(arrays["states"], arrays["controls"], arrays["derivatives"], meta)
