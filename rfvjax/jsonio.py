"""Strict JSON for the files rfvjax reads (rule files, scenarios): parsing and validation helpers.

Files are data, never code: they are read with :mod:`json` only. Parsing rejects duplicate keys
and the non-standard NaN/Infinity tokens, and each helper names the key at fault, so a file
either loads completely or raises :class:`DataFileError` saying where it is wrong.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any
from collections.abc import Iterable

__all__ = ["DataFileError", "read_json", "atomic_write", "object_", "array", "number", "int_", "kind"]


class DataFileError(ValueError):
    """A data file (rule file, scenario) is malformed; the message names the key at fault."""


class _NonFinite:
    """Stands in for a NaN/Infinity token while parsing, so validation can say where it was."""

    __slots__ = ("token",)

    def __init__(self, token: str):
        self.token = token

    def __repr__(self):
        return self.token


def no_duplicates(pairs):
    # json would keep only the last of two equal keys; in a hand-edited file that hides a mistake.
    d = {}
    for k, v in pairs:
        if k in d:
            raise DataFileError(f"duplicate key {k!r} in a JSON object")
        d[k] = v
    return d


def kind(v) -> str:
    """The JSON name of a value's type, for error messages."""
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if v is None:
        return "null"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "an object"
    if isinstance(v, (list, tuple)):
        return "an array"
    if isinstance(v, _NonFinite):
        return v.token
    return type(v).__name__


def object_(v, where: str, required, optional=()) -> dict:
    if not isinstance(v, dict):
        raise DataFileError(f"{where}: expected an object, got {kind(v)}")
    allowed = set(required) | set(optional)
    unknown = sorted(str(k) for k in v if k not in allowed)
    if unknown:
        raise DataFileError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in v:
            raise DataFileError(f"{where}: missing key {k!r}")
    return v


def array(v, where: str, length: int | None = None, what: str = "") -> list:
    if not isinstance(v, (list, tuple)):
        raise DataFileError(f"{where}: expected an array, got {kind(v)}")
    if length is not None and len(v) != length:
        raise DataFileError(f"{where}: has {len(v)} entries, expected {length}{f' ({what})' if what else ''}")
    return list(v)


def number(v, where: str) -> float:
    if isinstance(v, _NonFinite):
        raise DataFileError(f"{where}: {v.token} is not allowed (numbers must be finite)")
    # bool is an int subclass in Python; `true` where a number belongs is a mistake, not a 1.
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DataFileError(f"{where}: expected a number, got {kind(v)}")
    try:
        f = float(v)
    except OverflowError:
        raise DataFileError(f"{where}: {v} is too large for a float") from None
    if not math.isfinite(f):
        raise DataFileError(f"{where}: {f} is not allowed (numbers must be finite, no NaN or Infinity)")
    return f


def int_(v, where: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DataFileError(f"{where}: expected an integer, got {kind(v)}")
    if v < minimum:
        raise DataFileError(f"{where}: must be >= {minimum}, got {v}")
    return v


def read_json(path, error=DataFileError) -> Any:
    """Parses a JSON file strictly; any problem raises ``error`` with the path in the message."""
    try:
        raw = Path(path).read_bytes()
        d = json.loads(raw.decode("utf-8"), parse_constant=_NonFinite, object_pairs_hook=no_duplicates)
    except UnicodeDecodeError as e:
        raise error(f"{path}: not valid JSON (not UTF-8 text: {e})") from None
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise error(f"{path}: not valid JSON (nested too deeply)") from None
    except DataFileError as e:
        raise error(f"{path}: {e}") from None
    return d


def atomic_write(path, chunks: Iterable[str] | str) -> None:
    """Writes text to ``path`` atomically: a temporary file in the same folder, fsync, rename.

    Readers see the old file or the new one, never a partial one, and a failure leaves the old
    file untouched and no temporary file behind.
    """
    path = Path(path)
    # mkstemp creates 0600 files; keep an existing file's mode, else use the usual 0644.
    mode = path.stat().st_mode & 0o7777 if path.exists() else 0o644
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            for chunk in ([chunks] if isinstance(chunks, str) else chunks):
                fh.write(chunk)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    # Make the rename itself durable; not every platform can open a directory.
    with contextlib.suppress(OSError):
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
