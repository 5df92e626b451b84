"""The one place that reads value-function checkpoints: container by suffix, class by in-file format tag.

A checkpoint is a plain container (``.npz`` without pickles, or a ``torch.save`` dict read with
``weights_only=True``) whose ``format`` entry names the :class:`~robustreach.value.ValueFunction` class
that rebuilds it. :data:`FORMATS` maps tags to classes: a new solver's value is one class with
``format`` and ``from_payload`` plus one ``"tag": "module:Class"`` line here. A class is imported only
when a file of its format is loaded, so reading a grid checkpoint never imports torch (the neural
format's module does). Writing goes through each class's ``save``, which uses the atomic writers of
:mod:`robustreach.files`.

What is checked on load (any failure raises :class:`CheckpointError` naming the file and the field):
the format tag; the payload's structure (the class's own checks); that every number the filter relies
on is finite and consistent (``level``, control box, domain, horizon, the solved box); that every
stored array (values, fields, network weights) is finite; that uncertainty half-widths are
non-negative. :func:`check_system` also checks the system a caller expects.
"""
from __future__ import annotations

import importlib
import math
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CheckpointError, MissingCheckpointError
from .value import ValueFunction


class FormatRegistry(Mapping):
    """Format tag -> :class:`ValueFunction` class, each given as ``"module:Class"`` and imported on first
    lookup (``tag in FORMATS`` and listing the tags import nothing). The class's own ``format`` must
    equal its tag."""

    def __init__(self, paths: dict[str, str]) -> None:
        self.paths = dict(paths)
        self._classes: dict[str, type[ValueFunction]] = {}

    def __getitem__(self, tag: str) -> type[ValueFunction]:
        if tag not in self._classes:
            module, _, name = self.paths[tag].partition(":")
            cls = getattr(importlib.import_module(module), name)
            if not (isinstance(cls, type) and issubclass(cls, ValueFunction)) or cls.format != tag:
                raise TypeError(f"FORMATS[{tag!r}] = {self.paths[tag]!r} is not a ValueFunction with that format")
            self._classes[tag] = cls
        return self._classes[tag]

    def __iter__(self) -> Iterator[str]:
        return iter(self.paths)

    def __len__(self) -> int:
        return len(self.paths)

    def __repr__(self) -> str:
        return f"FormatRegistry({self.paths!r})"


FORMATS = FormatRegistry({
    "robustreach-grid-v1": "robustreach.grid.value:GridValue",
    "robustreach-neural-v1": "robustreach.neural.value:NeuralValue",
    "robustreach-product-v1": "robustreach.value.product:ProductValue",
    "robustreach-discrete-grid-v1": "robustreach.grid.discrete_value:DiscreteGridValue",
})

NPZ_SUFFIXES = (".npz",)
TORCH_SUFFIXES = (".ckpt", ".pt", ".pth")


def read_payload(path: str | Path) -> dict[str, Any]:
    """The raw contents of a checkpoint file as a dict, never unpickling anything."""
    path = Path(path)
    if not path.exists():
        raise MissingCheckpointError(f"no value-function checkpoint at {path}")
    if not path.is_file():
        raise CheckpointError(f"{path} is not a file; expected a value-function checkpoint (.npz or .ckpt)")
    suffix = path.suffix.lower()
    try:
        if suffix in NPZ_SUFFIXES:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        if suffix in TORCH_SUFFIXES:
            from .trusted_load import CheckpointReadError, load_trusted

            try:  # CRC-checked (torch.load alone misses flipped bytes) and weights-only
                payload = load_trusted(path, what="value-function checkpoint")
            except CheckpointReadError as err:
                raise CheckpointError(str(err)) from err
            if not isinstance(payload, dict):
                raise CheckpointError(f"{path}: holds a {type(payload).__name__}, not a checkpoint dict")
            return payload
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError, ValueError, RuntimeError, TypeError) as err:
        raise CheckpointError(f"{path}: not a readable robustreach value-function checkpoint (truncated, corrupt "
                              f"or written by something else): {type(err).__name__}: {err}") from err
    except Exception as err:  # noqa: BLE001  (torch's unpickler raises its own types for foreign objects)
        if type(err).__module__.startswith(("torch", "pickle", "_pickle")):
            raise CheckpointError(f"{path}: refused (it holds objects other than tensors and plain data, or is "
                                  f"damaged): {type(err).__name__}: {err}") from err
        raise
    raise CheckpointError(f"{path}: unknown checkpoint type {path.suffix!r}; expected "
                          f"{', '.join(NPZ_SUFFIXES + TORCH_SUFFIXES)}")


def format_of(payload: dict[str, Any]) -> str | None:
    """The ``format`` tag of a payload (a 0-d string array in an ``.npz``, a string in a torch dict)."""
    tag = payload.get("format")
    if isinstance(tag, np.ndarray):
        tag = str(tag) if tag.dtype.kind in "US" and tag.ndim == 0 else None
    return tag if isinstance(tag, str) else None


def load_value(path: str | Path, outside: str | None = None) -> ValueFunction:
    """Read, dispatch and check a value-function checkpoint of any registered format.

    outside: for grid values, what a query beyond a non-periodic grid bound does (``raise``/``clip``).
    Raises :class:`CheckpointError` (a ``ValueError``) naming the file and what is wrong.
    """
    path = Path(path)
    payload = read_payload(path)
    tag = format_of(payload)
    if tag not in FORMATS:
        hint = "; a Lightning training checkpoint is not a value checkpoint" if "state_dict" in payload else ""
        raise CheckpointError(f"{path}: format tag {tag!r} is not a robustreach value-function format "
                              f"(known: {', '.join(sorted(FORMATS))}){hint}")
    cls = FORMATS[tag]
    try:
        value = cls.from_payload(payload, outside=outside) if outside is not None else cls.from_payload(payload)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as err:
        detail = f"missing entry {err}" if isinstance(err, KeyError) else f"{type(err).__name__}: {err}"
        raise CheckpointError(f"{path}: damaged {tag} checkpoint ({detail})") from err
    validate_value(value, str(path))
    return value


def validate_value(value: ValueFunction, where: str = "the value function") -> None:
    """Refuse a value function whose numbers would make the filter wrong or silently off."""
    def bad(field: str, why: str) -> CheckpointError:
        return CheckpointError(f"{where}: field {field!r} {why}; the checkpoint is corrupt or was tampered with")

    level = value.level
    if not isinstance(level, (int, float)) or not math.isfinite(level):
        raise bad("level", f"is {level!r}, not a finite number (a NaN or infinite level turns the filter off)")
    lo, hi = np.asarray(value.controls.lo, np.float64), np.asarray(value.controls.hi, np.float64)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise bad("controls", f"has non-finite bounds [{value.controls.lo}, {value.controls.hi}]")
    dlo, dhi = np.asarray(value.domain.lo, np.float64), np.asarray(value.domain.hi, np.float64)
    if not (np.isfinite(dlo).all() and np.isfinite(dhi).all()) or not (dhi > dlo).all():
        raise bad("domain", f"is not a finite non-empty box: [{value.domain.lo}, {value.domain.hi}]")
    slo, shi = value.solved_box()
    if not (np.isfinite(slo).all() and np.isfinite(shi).all()) or not (shi > slo).all():
        raise bad("axes", "give an empty or non-finite solved box")
    horizon = value.horizon
    if horizon is not None and not (math.isfinite(horizon) and horizon > 0):
        raise bad("horizon", f"is {horizon!r}; expected a positive number of seconds (or none: converged)")
    for name, arr in value.stored_arrays().items():
        a = np.asarray(arr)
        if a.dtype.kind not in "fiub":
            raise bad(name, f"has dtype {a.dtype}, not numbers")
        if not np.isfinite(a).all():
            raise bad(name, "holds NaN or inf")
        if name.startswith(("D1", "D2")) and (a < 0).any():
            raise bad(name, f"holds negative uncertainty half-widths (min {a.min():.3g})")


def check_system(value: ValueFunction, system: Any, where: str = "the checkpoint") -> None:
    """Raise :class:`CheckpointError` unless ``value`` was solved for ``system`` (a name or a system)."""
    stored = value.system if isinstance(value.system, dict) else {}
    have = stored.get("name")
    want = system if isinstance(system, str) else getattr(system, "name", None)
    if want is None:
        raise TypeError(f"system must be a system name or a ControlAffineSystem, got {type(system).__name__}")
    if have != want:
        raise CheckpointError(f"{where} was solved for system {have!r}, but {want!r} was asked for")
    if isinstance(system, str):
        return
    if (value.domain.dim, value.controls.dim) != (system.state_dim, system.control_dim):
        raise CheckpointError(f"{where} has {value.domain.dim} states and {value.controls.dim} controls; system "
                              f"{want!r} has {system.state_dim} and {system.control_dim}")
    if not (np.allclose(value.controls.lo, system.controls.lo) and np.allclose(value.controls.hi, system.controls.hi)):
        raise CheckpointError(f"{where} was solved for controls in [{value.controls.lo}, {value.controls.hi}], "
                              f"system {want!r} has [{system.controls.lo}, {system.controls.hi}]")


def save_value(value: ValueFunction, path: str | Path) -> Path:
    """Write ``value``'s checkpoint atomically (its class's container); returns the path written."""
    return value.save(path)


__all__ = ["FORMATS", "CheckpointError", "MissingCheckpointError", "read_payload", "format_of", "load_value",
           "validate_value", "check_system", "save_value"]
