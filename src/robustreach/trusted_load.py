"""Read torch checkpoints without ever running code from them.

``torch.load`` unpickles; a crafted file can run arbitrary code unless ``weights_only=True`` is passed
explicitly (``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` turns an *unset* ``weights_only`` into ``False``, never an
explicit ``True``). Every checkpoint robustreach reads goes through :func:`load_trusted`, and a Lightning
resume is checked with :func:`check_resumable` first and then handed to ``Trainer.fit(..., weights_only=True)``.

Only torch, the standard library and :mod:`robustreach.errors` (which imports nothing) are imported here,
so any layer may use it.
"""
from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Iterable

import torch

from .errors import CheckpointError, MissingCheckpointError

# The keys Lightning writes into a full training checkpoint (``Trainer.save_checkpoint``, weights_only=False).
RESUME_KEYS = ("state_dict", "optimizer_states", "loops", "epoch", "global_step")


# The one checkpoint error of robustreach (errors.py), under the names this module has always used.
CheckpointReadError = CheckpointError
CheckpointNotFoundError = MissingCheckpointError


def _looks_like_text(head: bytes) -> bool:
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\r\n\t" for c in text)


def describe_foreign(path: Path, head: bytes) -> str:
    """A short guess at what a file that is not a torch/npz archive is (for error messages)."""
    if not head:
        return "the file is empty"
    if _looks_like_text(head):
        first = head.decode("utf-8").splitlines()[0][:60] if head.strip() else ""
        if "," in first:
            return f"it is a text (CSV?) file, first line {first!r}"
        return f"it is a text file, first line {first!r}"
    return "it is not a zip archive (torch checkpoints and .npz files are zip archives)"


def _check_archive(path: Path, what: str) -> None:
    """Verify every member's CRC-32: ``torch.load`` does not, so a flipped bit in a tensor loads silently."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except Exception as exc:  # noqa: BLE001  (zipfile raises BadZipFile, EOFError, zlib.error, OSError...)
        msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise CheckpointReadError(f"{path}: damaged or unreadable {what} ({type(exc).__name__}: {msg})") from None
    if bad is not None:
        raise CheckpointReadError(f"{path}: damaged {what}: record {bad!r} fails its CRC-32 check (the file was "
                                  "altered or truncated after it was written)")


def load_trusted(path: str | Path, map_location: Any = "cpu", what: str = "checkpoint") -> dict:
    """``torch.load(path, weights_only=True)`` after a CRC-32 check of the archive; one clear error naming the file.

    Returns the checkpoint, which must be a dict. Raises :class:`CheckpointNotFoundError` (also a ``FileNotFoundError``) for a missing file and
    :class:`CheckpointReadError` (a ``ValueError``) for a damaged, foreign or code-carrying one.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(f"{path}: no such {what} file")
    with open(path, "rb") as fh:
        head = fh.read(256)
    if not head.startswith(b"PK"):
        raise CheckpointReadError(f"{path}: not a torch {what} ({describe_foreign(path, head)})")
    _check_archive(path, what)
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        # The weights-only unpickler refuses globals other than tensors and plain containers.
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        detail = f" (found {found.group(1)[:80]})" if found else ""
        raise CheckpointReadError(f"{path}: refused: the {what} holds pickled Python objects beyond tensors and "
                                  f"plain containers, and loading them could run code{detail}") from None
    except (RuntimeError, zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, IndexError,
            TypeError, AttributeError, UnicodeDecodeError, OverflowError, MemoryError) as exc:
        # Truncated archives, flipped bytes (CRC or record errors), storages of the wrong size...
        msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise CheckpointReadError(f"{path}: damaged or unreadable {what} ({type(exc).__name__}: {msg})") from None
    if not isinstance(obj, dict):
        raise CheckpointReadError(f"{path}: a {what} must hold a dict, this one holds a {type(obj).__name__}")
    return obj


def check_resumable(path: str | Path, required: Iterable[str] = RESUME_KEYS) -> dict:
    """Check that ``path`` is a Lightning training checkpoint that loads with ``weights_only=True``.

    Call it before ``Trainer.fit(ckpt_path=path, weights_only=True)``: the error is then robustreach's
    one line rather than Lightning's traceback, and a crafted file is refused before Lightning sees it.
    Returns the loaded checkpoint (for comparing hyper-parameters).
    """
    ckpt = load_trusted(path, what="training checkpoint")
    missing = [k for k in required if k not in ckpt]
    if missing:
        raise CheckpointReadError(f"{path}: cannot resume from it: no {', '.join(missing)} (a weights-only "
                                  "export holds no optimiser or loop state; resume from a training checkpoint "
                                  "such as last.ckpt)")
    for key in ("epoch", "global_step"):
        value = ckpt[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise CheckpointReadError(f"{path}: cannot resume from it: {key} is {value!r}, not a count")
    if not isinstance(ckpt["state_dict"], dict) or not all(isinstance(v, torch.Tensor)
                                                         for v in ckpt["state_dict"].values()):
        raise CheckpointReadError(f"{path}: cannot resume from it: state_dict is not a dict of tensors")
    return ckpt


def check_finite(path: str | Path, tensors: dict[str, Any], what: str = "checkpoint") -> None:
    """Raise :class:`CheckpointReadError` naming the first floating tensor with a NaN or infinite entry."""
    for name, value in tensors.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointReadError(f"{path}: {what} tensor {name!r} has NaN or infinite entries")


__all__ = ["CheckpointReadError", "CheckpointNotFoundError", "RESUME_KEYS", "load_trusted", "check_resumable", "check_finite",
           "describe_foreign"]
