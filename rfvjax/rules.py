"""Human-readable JSON rule files: save, load and validate RFV rule bases.

A rule file holds the active rules of one controller plus the spec they were made for. It is
meant to be written by hand (a-priori knowledge, paper Table 3) as well as by :func:`save`, so
:func:`load` checks everything and reports the first problem with its location, before any
array is built: a file either loads completely or raises :class:`RuleFileError`.

Format (version 2), a single JSON object::

    {
      "format": "rfvjax-rules",
      "version": 2,
      "description": "optional free text",
      "spec": {
        "n_inputs": 5, "n_outputs": 2, "n_internal": 1, "capacity": 32,
        "out_of_hull": "least-virtual",                         # or "large-simplex"
        "input_low": [0.0, ...], "input_high": [1.0, ...],      # n_inputs numbers each
        "internal_low": [0.0], "internal_high": [1.0],          # n_internal numbers each
        "input_names": ["L", ...],                              # optional, n_inputs strings
        "output_names": ["v1", "v2"],                           # optional, n_outputs strings
        "internal_names": ["y1"]                                # optional, n_internal strings
      },
      "rules": [
        {
          "site": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],               # n_inputs + n_internal, in [0, 1]
          "coeffs": [[1.0, 0.0, ...], ...],                      # n_outputs + n_internal rows of
                                                                 # 1 + n_inputs + n_internal numbers
          "frozen": true
        },
        ...
      ]
    }

Meaning follows :mod:`rfvjax.controller`: sites live in the normalised input space ``I = x:h``;
coefficient row ``i`` gives output ``O_i = a_0 + sum_j a_j I_j`` with the outputs ordered
``y : h'`` (external outputs first, then internal units) and column 0 the constant term.

Rules:

* ``out_of_hull`` names how memberships extend beyond the sites' convex hull
  (:data:`rfvjax.delaunay.OUT_OF_HULL`): it changes what the rules compute, so it is part of the
  file. Version 1 files (still read; the a-priori file is one) have no such key and mean
  ``"least-virtual"``, the only rule there was.
* Every key listed above is required except ``description`` and the three ``*_names`` lists;
  any other key, at any level, is an error (a typo must not be silently ignored).
* Numbers are JSON integers or floats; ``true``/``false`` are not numbers, and ``NaN``,
  ``Infinity`` and ``-Infinity`` (which Python's ``json`` would otherwise accept) are rejected.
* There must be at least one rule and no more than ``capacity``. Rules fill slots
  ``0 .. len(rules) - 1`` in file order; the remaining slots are inactive and all zero. Only
  active rules are written, so slots are compacted by a save/load round trip.
* Names and the description are checked but not returned by :func:`load`; ``refactor_every`` is
  not stored (pass ``spec=`` to keep a non-default value).
* When :func:`load` is given a ``spec``, the file must match its ``n_inputs``, ``n_outputs`` and
  ``n_internal``, and a version 2 file its ``out_of_hull`` (a version 1 file states no rule and
  takes the spec's: hand-written knowledge such as Table 3 is meant for any); the given spec
  (its capacity, bounds and ``refactor_every``) is what is returned, and its capacity must hold
  all the rules. Bounds may differ on purpose: rules act on
  normalised inputs, so the same rules can drive a robot whose raw sensors have other ranges.

Floats are written as Python ``float`` reprs, so every float32 or float64 value reads back
bit-for-bit. Files are written atomically (temporary file in the same folder, fsync, rename).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any
from collections.abc import Iterator

import jax.numpy as jnp
import numpy as np

from rfvjax.jsonio import DataFileError, atomic_write, read_json
from rfvjax.jsonio import array as _array, int_ as _int, kind as _kind, number as _number, object_ as _object
from rfvjax.controller import Controller, ControllerSpec
from rfvjax.delaunay import LEGACY_OUT_OF_HULL, OUT_OF_HULL

__all__ = ["FORMAT", "VERSION", "RuleFileError", "to_dict", "from_dict", "save", "load", "apriori_khepera_path"]

FORMAT = "rfvjax-rules"
VERSION = 2
READS = (1, 2)  # versions load() accepts

_TOP_REQUIRED = ("format", "version", "spec", "rules")
_TOP_OPTIONAL = ("description",)
_SPEC_INTS = ("n_inputs", "n_outputs", "n_internal", "capacity")
_SPEC_BOUNDS = ("input_low", "input_high", "internal_low", "internal_high")
_NAME_KEYS = ("input_names", "output_names", "internal_names")
_RULE_KEYS = ("site", "coeffs", "frozen")
_SIZE_OF = {"input_low": "n_inputs", "input_high": "n_inputs", "internal_low": "n_internal",
            "internal_high": "n_internal", "input_names": "n_inputs", "output_names": "n_outputs",
            "internal_names": "n_internal"}  # which spec dimension each per-unit list has


class RuleFileError(DataFileError):
    """A rule file (or rule dict) is malformed; the message names the key or rule at fault."""


def _parse(d: Any, spec: ControllerSpec | None):
    try:
        return _parse_checked(d, spec)
    except RuleFileError:
        raise
    except DataFileError as e:  # the shared helpers raise the generic error
        raise RuleFileError(str(e)) from None


def _parse_checked(d: Any, spec: ControllerSpec | None):
    """Validates a rule dict; returns (spec to use, [(site, coeffs, frozen), ...]) of plain floats."""
    _object(d, "top level", _TOP_REQUIRED, _TOP_OPTIONAL)
    if d["format"] != FORMAT:
        raise RuleFileError(f"format: expected {FORMAT!r}, got {d['format']!r}")
    if isinstance(d["version"], bool) or d["version"] not in READS:
        raise RuleFileError(f"version: expected one of {', '.join(map(str, READS))}, got {d['version']!r}")
    v1 = d["version"] == 1
    if "description" in d and not isinstance(d["description"], str):
        raise RuleFileError(f"description: expected a string, got {_kind(d['description'])}")

    s = _object(d["spec"], "spec", _SPEC_INTS + _SPEC_BOUNDS + (() if v1 else ("out_of_hull",)), _NAME_KEYS)
    rule = LEGACY_OUT_OF_HULL if v1 else s["out_of_hull"]
    if rule not in OUT_OF_HULL:
        raise RuleFileError(f"spec.out_of_hull: expected one of {', '.join(map(repr, OUT_OF_HULL))}, got {rule!r}")
    dims = {k: _int(s[k], f"spec.{k}", 1 if k == "capacity" else 0) for k in _SPEC_INTS}
    bounds = {}
    for k in _SPEC_BOUNDS:
        dim = _SIZE_OF[k]
        bounds[k] = tuple(_number(v, f"spec.{k}[{i}]") for i, v in enumerate(_array(s[k], f"spec.{k}", dims[dim], dim)))
    for k in _NAME_KEYS:
        if k in s:
            dim = _SIZE_OF[k]
            names = _array(s[k], f"spec.{k}", dims[dim], dim)
            for i, name in enumerate(names):
                if not isinstance(name, str):
                    raise RuleFileError(f"spec.{k}[{i}]: expected a string, got {_kind(name)}")
    try:
        file_spec = ControllerSpec(**dims, **bounds, out_of_hull=rule)
    except ValueError as e:  # dimension combinations and low < high are ControllerSpec's to judge
        raise RuleFileError(f"spec: {e}") from None

    if spec is not None:
        for k in ("n_inputs", "n_outputs", "n_internal"):
            if getattr(spec, k) != dims[k]:
                raise RuleFileError(f"spec.{k}: the file has {dims[k]} but the given spec has {getattr(spec, k)}")
        if not v1 and rule != spec.out_of_hull:
            raise RuleFileError(f"spec.out_of_hull: the file's rules were made for {rule!r} but the given spec has "
                                f"{spec.out_of_hull!r}")
    target = file_spec if spec is None else spec

    rules = _array(d["rules"], "rules")
    if not rules:
        raise RuleFileError("rules: the file has no rules (at least one is needed)")
    for label, cap in (("the file's", file_spec.capacity), ("the given spec's", target.capacity)):
        if len(rules) > cap:
            raise RuleFileError(f"rules: {len(rules)} rules exceed {label} capacity {cap}")

    n, o = file_spec.n_rule_inputs, file_spec.n_rule_outputs
    parsed = []
    for k, rule in enumerate(rules):
        where = f"rules[{k}]"
        _object(rule, where, _RULE_KEYS)
        site = tuple(_number(v, f"{where}.site[{j}]")
                     for j, v in enumerate(_array(rule["site"], f"{where}.site", n, "n_inputs + n_internal")))
        for j, v in enumerate(site):
            if not 0.0 <= v <= 1.0:
                raise RuleFileError(f"{where}.site[{j}]: {v} is outside [0, 1]")
        rows = _array(rule["coeffs"], f"{where}.coeffs", o, "n_outputs + n_internal rows")
        coeffs = tuple(
            tuple(_number(v, f"{where}.coeffs[{i}][{j}]")
                  for j, v in enumerate(_array(row, f"{where}.coeffs[{i}]", n + 1, "1 + n_inputs + n_internal")))
            for i, row in enumerate(rows))
        if not isinstance(rule["frozen"], bool):
            raise RuleFileError(f"{where}.frozen: expected true or false, got {_kind(rule['frozen'])}")
        parsed.append((site, coeffs, rule["frozen"]))
    return target, parsed


def from_dict(d: Any, spec: ControllerSpec | None = None, dtype=jnp.float32) -> tuple[ControllerSpec, Controller]:
    """Builds (spec, controller) from a parsed rule file; raises :class:`RuleFileError` if invalid."""
    target, parsed = _parse(d, spec)
    dt = np.dtype(dtype)
    K, n, o = target.capacity, target.n_rule_inputs, target.n_rule_outputs
    sites, coeffs = np.zeros((K, n), dt), np.zeros((K, o, n + 1), dt)
    active, frozen = np.zeros((K,), bool), np.zeros((K,), bool)
    # A value finite in float64 can still overflow a narrower dtype (1e300 in float32): let the
    # cast overflow quietly and report it with the rule index just below.
    with np.errstate(over="ignore"):
        for k, (site, rows, fr) in enumerate(parsed):
            sites[k], coeffs[k], active[k], frozen[k] = site, rows, True, fr
    bad = ~np.isfinite(coeffs).reshape(K, -1).all(axis=1)
    if bad.any():
        raise RuleFileError(f"rules[{int(np.argmax(bad))}].coeffs: a value overflows {dt.name}")
    ctrl = Controller(jnp.asarray(sites), jnp.asarray(coeffs), jnp.asarray(active), jnp.asarray(frozen))
    return target, ctrl


def to_dict(spec: ControllerSpec, ctrl: Controller, names: dict | None = None,
            description: str | None = None) -> dict:
    """The rule-file dict of a controller's active rules (in slot order).

    Args:
      names: optional ``{"input_names": [...], "output_names": [...], "internal_names": [...]}``
        (any subset), stored in the spec for people reading the file.
      description: optional free text.

    Raises :class:`RuleFileError` if the result would not load back (no active rule, a non-finite
    value, a site outside [0, 1]), so a bad controller never reaches the disk.
    """
    K, n, o = spec.capacity, spec.n_rule_inputs, spec.n_rule_outputs
    sites, coeffs = np.asarray(ctrl.sites), np.asarray(ctrl.coeffs)
    active, frozen = np.asarray(ctrl.active, bool), np.asarray(ctrl.frozen, bool)
    if sites.shape != (K, n) or coeffs.shape != (K, o, n + 1) or active.shape != (K,) or frozen.shape != (K,):
        raise ValueError(f"controller shapes {sites.shape}, {coeffs.shape}, {active.shape}, {frozen.shape} do not "
                         f"match the spec ({K}, {n}), ({K}, {o}, {n + 1}), ({K},), ({K},)")
    s = {k: int(getattr(spec, k)) for k in _SPEC_INTS}  # a spec may hold numpy ints
    s["out_of_hull"] = spec.out_of_hull
    s.update({k: [float(v) for v in getattr(spec, k)] for k in _SPEC_BOUNDS})
    for k, v in (names or {}).items():
        if k not in _NAME_KEYS:
            raise ValueError(f"unknown names key {k!r} (allowed: {', '.join(_NAME_KEYS)})")
        s[k] = list(v)
    d = {"format": FORMAT, "version": VERSION}
    if description is not None:
        d["description"] = description
    d["spec"] = s
    # float() of a float32 scalar is exact, and its repr reads back to the same float32.
    d["rules"] = [{"site": [float(v) for v in sites[k]],
                   "coeffs": [[float(v) for v in row] for row in coeffs[k]],
                   "frozen": bool(frozen[k])}
                  for k in np.flatnonzero(active)]
    try:
        _parse(d, spec)
    except RuleFileError as e:
        raise RuleFileError(f"controller cannot be written as a rule file: {e}") from None
    return d


def _iter_json(obj, level: int = 0) -> Iterator[str]:
    """JSON text in chunks, indented by 2, with arrays of scalars (sites, coefficient rows) on one line.

    ``json.dump(indent=2)`` would put every number on its own line, which makes a rule base
    unreadable; this keeps one line per site and per coefficient row.
    """
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(obj, dict) and obj:
        yield "{\n"
        for i, (k, v) in enumerate(obj.items()):
            yield inner + json.dumps(k, ensure_ascii=False) + ": "
            yield from _iter_json(v, level + 1)
            yield ",\n" if i < len(obj) - 1 else "\n"
        yield pad + "}"
    elif isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        yield "[\n"
        for i, v in enumerate(obj):
            yield inner
            yield from _iter_json(v, level + 1)
            yield ",\n" if i < len(obj) - 1 else "\n"
        yield pad + "]"
    else:
        yield json.dumps(obj, ensure_ascii=False, allow_nan=False)


def _lines(d):
    yield from _iter_json(d)
    yield "\n"


def save(path, spec: ControllerSpec, ctrl: Controller, names: dict | None = None,
         description: str | None = None) -> None:
    """Writes the controller's active rules to ``path`` atomically (see :func:`to_dict` for args).

    The text goes to a temporary file in the same folder, is fsynced and then renamed over
    ``path``: readers see the old file or the new one, never a partial one, and a failure leaves
    the old file untouched and no temporary file behind.
    """
    d = to_dict(spec, ctrl, names=names, description=description)  # validate before touching the disk
    atomic_write(path, _lines(d))


def load(path, spec: ControllerSpec | None = None, dtype=jnp.float32) -> tuple[ControllerSpec, Controller]:
    """Reads and validates a rule file; returns (spec, controller). See the module docstring."""
    d = read_json(path, RuleFileError)
    try:
        return from_dict(d, spec=spec, dtype=dtype)
    except RuleFileError as e:
        raise RuleFileError(f"{path}: {e}") from None


def apriori_khepera_path() -> Path:
    """Deprecated alias of :func:`rfvjax.tasks.khepera.apriori_path` (the file moved to the task);
    removed in the next release."""
    import warnings

    from rfvjax.tasks.khepera import apriori_path

    warnings.warn("rfvjax.rules.apriori_khepera_path() is deprecated; use rfvjax.tasks.khepera.apriori_path()",
                  DeprecationWarning, stacklevel=2)
    return apriori_path()
