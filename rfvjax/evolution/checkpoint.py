"""Checkpoints of a GA run: the whole driver carry (state and key) as a plain ``.npz`` file.

Written atomically (temporary file in the same folder, fsync, rename), read with
``allow_pickle=False`` and validated leaf by leaf against a template of the expected shapes and
dtypes, so a file can neither run code nor be half-loaded.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import jax
import numpy as np

__all__ = ["CheckpointError", "save", "load"]

FORMAT = "rfvjax-ga-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    pass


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


def load(path, template):
    """Reads a checkpoint written for a carry shaped like ``template``.

    Returns (carry, generation, history, meta).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not a readable checkpoint ({e})") from None
    if "header" not in data:
        raise CheckpointError(f"{path}: no header; not an rfvjax checkpoint")
    try:
        header = json.loads(data["header"].tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: corrupt header ({e})") from None
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise CheckpointError(f"{path}: format {header.get('format')!r} v{header.get('version')!r}, "
                              f"expected {FORMAT!r} v{VERSION}")
    t_leaves, t_kinds, treedef = _to_numpy(template)
    if header.get("n_leaves") != len(t_leaves):
        raise CheckpointError(f"{path}: {header.get('n_leaves')} arrays, this run expects {len(t_leaves)} "
                              "(different configuration?)")
    leaves = []
    for i, (t, kind) in enumerate(zip(t_leaves, t_kinds)):
        a = data.get(f"leaf_{i}")
        if a is None or a.shape != t.shape or a.dtype != t.dtype:
            got = None if a is None else (a.shape, str(a.dtype))
            raise CheckpointError(f"{path}: array {i} is {got}, this run expects {(t.shape, str(t.dtype))} "
                                  "(different configuration?)")
        if kind and header["key_impls"][i] != kind:
            raise CheckpointError(f"{path}: array {i} holds {header['key_impls'][i]} keys, expected {kind}")
        leaves.append(jax.random.wrap_key_data(a, impl=kind) if kind else a)
    history = {k: data[f"history_{k}"] for k in header.get("history", []) if f"history_{k}" in data}
    return jax.tree.unflatten(treedef, leaves), int(header["generation"]), history, header.get("meta", {})
