"""Reading the columns of a user's ``.csv`` or ``.npz`` file, with errors that name the file's line.

A file's content decides how it is read, not only its suffix: a CSV named ``.npz`` (or an archive named
``.csv``) gets a message saying what it is, instead of numpy's hint about pickles.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from .dataset import DataError, sniff


def read_columns(path: Path, names: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """The named columns as float arrays, and each row's file line number (``None`` for an ``.npz``)."""
    kind = sniff(path)
    if path.suffix == ".npz" or kind == "zip":
        if kind != "zip":
            raise DataError(f"{path}: not an .npz archive ({describe(path, kind)}); a CSV log must be named .csv")
        return _read_npz(path, names), None
    if path.suffix != ".csv":
        raise DataError(f"{path}: unsupported trajectory file type {path.suffix!r} (use .csv or .npz)")
    # Non-UTF-8 and NUL bytes are not refused here: the reader reports them with their line.
    return _read_csv(path, names)


def describe(path: Path, kind: str) -> str:
    return {"empty": "the file is empty", "text": "it is a text file, e.g. a CSV",
            "zip": "it is a zip archive, e.g. an .npz", "binary": "it is a binary file"}[kind]


def _read_npz(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [c for c in names if c not in z.files]
            if missing:
                raise DataError(f"{path}: missing arrays {missing}; file has {sorted(z.files)}")
            cols = {}
            for c in names:
                a = z[c]
                if a.dtype.kind not in "biuf":
                    raise DataError(f"{path}: array {c!r} holds {a.dtype} values, not numbers")
                cols[c] = np.asarray(a, float).reshape(-1)
    except DataError:
        raise
    except Exception as exc:  # a damaged archive: zip, CRC or header errors
        raise DataError(f"{path}: cannot read npz ({type(exc).__name__}: {str(exc)[:200]})") from None
    lengths = {c: len(v) for c, v in cols.items()}
    if len(set(lengths.values())) > 1:
        raise DataError(f"{path}: arrays differ in length: {lengths}")
    return cols


def _read_csv(path: Path, names: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")  # a BOM (Excel's UTF-8 export) is not part of the first column name
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise DataError(f"{path}: line {line} is not UTF-8 text (byte {raw[exc.start]:#04x}); save the file as "
                        "UTF-8") from None
    if "\x00" in text:
        raise DataError(f"{path}: line {text[: text.index(chr(0))].count(chr(10)) + 1} holds a NUL byte; "
                        "not a CSV text file")
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{path}: empty file") from None
    except csv.Error as exc:
        raise DataError(f"{path}: line 1 is not valid CSV ({exc})") from None
    missing = [c for c in names if c not in header]
    if missing:
        raise DataError(f"{path}: missing columns {missing}; header (line 1) has {header}")
    index = [header.index(c) for c in names]
    rows, lines = [], []
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise DataError(f"{path}: line {reader.line_num} is not valid CSV ({exc})") from None
        line_no = reader.line_num  # the physical line (a quoted field may span several)
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise DataError(f"{path}: line {line_no} has {len(row)} columns, the header has {len(header)}")
        try:
            values = [float(row[i]) for i in index]
        except ValueError:
            bad = next(names[k] for k, i in enumerate(index) if not _is_float(row[i]))
            raise DataError(f"{path}: line {line_no} has a non-numeric value in column {bad!r}: "
                            f"{row[header.index(bad)][:40]!r}") from None
        if not np.isfinite(values).all():
            raise DataError(f"{path}: line {line_no} has a NaN or infinite value")
        rows.append(values)
        lines.append(line_no)
    if not rows:
        raise DataError(f"{path}: no data rows")
    table = np.asarray(rows, float)
    return {c: table[:, k] for k, c in enumerate(names)}, np.asarray(lines)


def _is_float(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True
