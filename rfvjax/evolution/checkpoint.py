"""Checkpoints of a GA run: the whole driver carry (state and key) as a plain ``.npz`` file.

Written atomically (temporary file in the same folder, fsync, rename), read with
``allow_pickle=False`` and validated leaf by leaf against a template of the expected shapes and
dtypes, so a file can neither run code nor be half-loaded. Every way a file can be wrong (not an
``.npz``, truncated, another format or version, written for another configuration) raises
:class:`CheckpointError`, whose message names the file and the fault; nothing is written then.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import jax
import numpy as np

from rfvjax.jsonio import DataFileError

__all__ = ["CheckpointError", "save", "load", "read_meta"]

FORMAT = "rfvjax-ga-checkpoint"
VERSION = 1


class CheckpointError(DataFileError):
    """A checkpoint file cannot be continued; the message starts with the file's path."""


def _to_numpy(tree):
    """Leaves as numpy arrays; typed PRNG keys become their raw key data."""
    leaves, treedef = jax.tree.flatten(tree)
    out, kinds = [], []
    for leaf in leaves:
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            out.append(np.asarray(jax.random.key_data(leaf)))
            kinds.append(str(jax.random.key_impl(leaf)))
        else:
            out.append(np.asarray(leaf))
            kinds.append("")
    return out, kinds, treedef


def save(path, carry, generation: int, history: dict | None = None, meta: dict | None = None) -> None:
    """Writes ``carry`` (any pytree of arrays and typed keys) and the metrics history so far."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    leaves, kinds, _ = _to_numpy(carry)
    arrays = {f"leaf_{i}": a for i, a in enumerate(leaves)}
    for k, v in (history or {}).items():
        arrays[f"history_{k}"] = np.asarray(v)
    header = {"format": FORMAT, "version": VERSION, "generation": int(generation), "n_leaves": len(leaves),
              "key_impls": kinds, "history": sorted(history or {}), "meta": meta or {}}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read(path: Path, arrays: bool = True):
    """A checkpoint's arrays (the header alone unless ``arrays``) and its validated header
    (format and version)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files if arrays or k == "header"}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise CheckpointError(f"{path}: not a readable checkpoint: truncated, or not an .npz file "
                              f"({type(e).__name__}: {e})") from None
    if "header" not in data:
        raise CheckpointError(f"{path}: no header; not an rfvjax checkpoint")
    try:
        header = json.loads(data["header"].tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: corrupt header ({e})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else header
        raise CheckpointError(f"{path}: format {got!r}, expected {FORMAT!r}; not an rfvjax checkpoint")
    if header.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {header.get('version')!r}, this rfvjax reads version "
                              f"{VERSION} only")
    return data, header


def read_meta(path) -> dict:
    """The settings a checkpoint was written with (its ``meta``), validated like :func:`load`
    but without a template: for reading back what a run recorded (its elapsed time, say)."""
    path = Path(path)
    meta = _read(path, arrays=False)[1].get("meta", {})
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: corrupt header (meta is not a mapping)")
    return meta


def load(path, template, expect: dict | None = None, missing: dict | None = None):
    """Reads a checkpoint written for a carry shaped like ``template``.

    ``expect``: settings the file's ``meta`` must hold with the same values (a missing one
    counts as different, unless ``missing`` gives the value it stands for: settings added
    after a file was written), checked before the arrays so that the message names them.

    Returns (carry, generation, history, meta).
    """
    path = Path(path)
    data, header = _read(path)
    meta = header.get("meta", {})
    if isinstance(meta, dict):
        meta = {**(missing or {}), **meta}
    diff = [k for k, v in (expect or {}).items() if not isinstance(meta, dict) or k not in meta or meta[k] != v]
    if diff:
        saved = ", ".join(f"{k}={meta.get(k) if isinstance(meta, dict) else None!r}" for k in diff)
        wanted = ", ".join(f"{k}={expect[k]!r}" for k in diff)
        raise CheckpointError(f"{path}: written with a different configuration ({saved}; this run has {wanted}); "
                              "resume with the same settings, or write to another folder")
    try:
        generation, kinds = int(header["generation"]), list(header["key_impls"])
        names = [str(k) for k in header.get("history", [])]
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: corrupt header ({type(e).__name__}: {e})") from None
    t_leaves, t_kinds, treedef = _to_numpy(template)
    if header.get("n_leaves") != len(t_leaves) or len(kinds) != len(t_leaves):
        raise CheckpointError(f"{path}: {header.get('n_leaves')} arrays, this run expects {len(t_leaves)} "
                              "(different configuration?)")
    leaves = []
    for i, (t, kind) in enumerate(zip(t_leaves, t_kinds)):
        a = data.get(f"leaf_{i}")
        if a is None or a.shape != t.shape or a.dtype != t.dtype:
            got = None if a is None else (a.shape, str(a.dtype))
            raise CheckpointError(f"{path}: array {i} is {got}, this run expects {(t.shape, str(t.dtype))} "
                                  "(different configuration?)")
        if kind and kinds[i] != kind:
            raise CheckpointError(f"{path}: array {i} holds {kinds[i]} keys, expected {kind}")
        leaves.append(jax.random.wrap_key_data(a, impl=kind) if kind else a)
    history = {k: data[f"history_{k}"] for k in names if f"history_{k}" in data}
    for k, v in history.items():
        if v.ndim < 1 or v.shape[-1] != generation:
            raise CheckpointError(f"{path}: history {k!r} has shape {v.shape}, expected {generation} generations "
                                  "on its last axis (corrupt file?)")
    return jax.tree.unflatten(treedef, leaves), generation, history, meta
