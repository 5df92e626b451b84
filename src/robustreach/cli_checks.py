"""What the CLI checks before a command's work starts, and which exceptions are the user's.

* :func:`check_config_files`: every ``--config`` file is UTF-8 text.
* :func:`check_output`: the ``out`` path can be written, and it does not replace a shipped file.
* :func:`check_devices`: a ``device: cuda`` or ``accelerator: gpu`` is there.
* :func:`user_message`: the one line the CLI prints for a user error, or ``None`` for a bug.
"""
from __future__ import annotations

import tempfile
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

from .errors import ConfigError, UserError

PACKAGE_DIR = Path(__file__).resolve().parent

# An OSError that names a file is about the user's paths (a missing dataset, a folder given for a file).
USER_OS_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError)


def check_config_files(args: list[str]) -> None:
    """Refuse a ``--config`` file that is not UTF-8, naming the file and the first bad byte.

    A missing file is left to jsonargparse, which names it.
    """
    for i, arg in enumerate(args):
        if arg == "--config" and i + 1 < len(args):
            path = Path(args[i + 1])
        elif arg.startswith("--config="):
            path = Path(arg.partition("=")[2])
        else:
            continue
        if not path.is_file():
            continue
        try:
            path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
                              "save the config as UTF-8") from None


def shipped_dirs() -> list[Path]:
    """Folders of shipped files that no command replaces without ``--overwrite``: the ``checkpoints/`` of
    the repository this package runs from (none for an installed wheel)."""
    for root in PACKAGE_DIR.parents[:3]:
        if (root / "pyproject.toml").is_file() and (root / "checkpoints").is_dir():
            return [root / "checkpoints"]
    return []


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def check_output(out: str | None, default: str | None, overwrite: bool = False) -> None:
    """Before any work: ``out`` can be created (its nearest existing folder is writable), it is a file or a
    folder as the command expects (the default's suffix tells; no default, no check), and it replaces
    nothing shipped.

    Raises :class:`UserError` naming ``--out`` and the reason.
    """
    if not out:
        return
    path = Path(out).expanduser()
    wants_file = None if default is None else bool(Path(default).suffix)
    if path.exists():
        if wants_file and path.is_dir():
            raise UserError(f"--out {out}: is a folder; expected a file path like {Path(str(default)).name}")
        if wants_file is False and not path.is_dir():
            raise UserError(f"--out {out}: is a file; expected a folder")
        shipped = next((d for d in shipped_dirs() if _inside(path, d)), None)
        if shipped is not None and not overwrite:
            raise UserError(f"--out {out}: would replace a shipped file in {shipped} (made by scripts/make_*_checkpoints.py); "
                            "write elsewhere (defaults go under results/) or pass --overwrite")
    folder = path if path.is_dir() else path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise UserError(f"--out {out}: {folder} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write in {folder} ({exc.strerror or exc})") from None


def _device_fields(value: Any, where: str, depth: int = 0) -> list[tuple[str, str, str]]:
    """(key, field, value) for every ``device`` and ``accelerator`` string in nested config dataclasses."""
    found: list[tuple[str, str, str]] = []
    if depth > 3 or not is_dataclass(value) or isinstance(value, type):
        return found
    for f in fields(value):
        v = getattr(value, f.name)
        if f.name in ("device", "accelerator") and isinstance(v, str):
            found.append((f"{where}.{f.name}", f.name, v))
        elif is_dataclass(v):
            found.extend(_device_fields(v, f"{where}.{f.name}", depth + 1))
    return found


def check_devices(sections: dict[str, Any]) -> None:
    """Refuse, before any work, a ``device`` (``cuda``, ``cuda:1``, ``mps``) or a Lightning ``accelerator``
    (``gpu``, ``cuda``, ``mps``) that this machine does not have."""
    wanted = [(k, f, v.strip().lower()) for name, s in sections.items() for k, f, v in _device_fields(s, name)]
    wanted = [(k, f, v) for k, f, v in wanted if v not in ("cpu", "auto", "")]
    if not wanted:
        return  # no torch import for the common case
    import torch

    for key, kind, value in wanted:
        if kind == "accelerator":
            if value in ("gpu", "cuda") and not (torch.cuda.is_available() or _mps(torch) and value == "gpu"):
                raise UserError(f"{key}={value}: no GPU is visible to torch; use {key}=cpu or auto")
            if value == "mps" and not _mps(torch):
                raise UserError(f"{key}=mps: the MPS backend is not available; use {key}=cpu")
            continue
        try:
            device = torch.device(value)
        except (RuntimeError, ValueError):
            raise UserError(f"{key}={value}: not a torch device (e.g. cpu, cuda, cuda:1)") from None
        if device.type == "cuda":
            count = torch.cuda.device_count() if torch.cuda.is_available() else 0
            if count == 0:
                raise UserError(f"{key}={value}: no CUDA GPU is visible to torch; use {key}=cpu")
            if device.index is not None and device.index >= count:
                raise UserError(f"{key}={value}: torch sees {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
        elif device.type == "mps" and not _mps(torch):
            raise UserError(f"{key}=mps: the MPS backend is not available; use {key}=cpu")


def _mps(torch: Any) -> bool:
    backend = getattr(torch.backends, "mps", None)
    return bool(backend is not None and backend.is_available())


def _raised_by_a_check(exc: BaseException) -> bool:
    """Whether a ``raise`` statement in robustreach's own code raised ``exc``: a deliberate check of the
    input. A ``ValueError`` from inside a library, or from an expression in our code (a failed broadcast,
    ``float("x")``), is not one: it keeps its traceback."""
    import linecache

    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    filename = tb.tb_frame.f_code.co_filename
    return _inside(Path(filename), PACKAGE_DIR) and linecache.getline(filename, tb.tb_lineno).lstrip().startswith("raise")


def user_message(exc: BaseException) -> str | None:
    """The message to print for a user error, or ``None`` when ``exc`` is a bug (keep the traceback).

    User errors: :class:`~robustreach.errors.UserError` (and its subclasses such as ``ConfigError`` and
    ``CheckpointError``); an ``OSError`` about a named file (missing, a folder, no permission); a file that is
    not UTF-8; and a ``ValueError`` that a ``raise`` statement in robustreach's own code raised (its checks of
    the input). A ``ValueError`` from inside numpy, torch or another library, or from an expression in our
    code, and every other exception (``TypeError``, ``KeyError``, ``RuntimeError``...), is a bug.
    """
    if isinstance(exc, UserError):
        return str(exc) or type(exc).__name__
    if isinstance(exc, USER_OS_ERRORS) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    if isinstance(exc, UnicodeDecodeError):
        return f"a file is not UTF-8 text ({exc.reason}, byte 0x{exc.object[exc.start]:02x} at offset {exc.start})"
    if isinstance(exc, ValueError) and _raised_by_a_check(exc):
        return str(exc) or type(exc).__name__
    return None


__all__ = ["check_config_files", "check_output", "check_devices", "shipped_dirs", "user_message"]
