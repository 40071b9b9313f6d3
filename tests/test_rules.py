"""Rule files: exact round trips, the shipped Table 3 rules, strict validation, atomic saves."""

import copy
import json
import os

import hypothesis.strategies as st
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from rfvjax import jsonio, rules
from rfvjax.controller import Controller, ControllerSpec, empty
from rfvjax.rules import RuleFileError
from rfvjax.tasks.khepera import apriori_path


def _controller(spec, n_rules, seed=0, slots=None):
    """Random float32 controller with rules in ``slots`` (default the first n_rules), every other one frozen."""
    rng = np.random.default_rng(seed)
    K, n, o = spec.capacity, spec.n_rule_inputs, spec.n_rule_outputs
    slots = np.arange(n_rules) if slots is None else np.asarray(slots)
    sites, coeffs = np.zeros((K, n), np.float32), np.zeros((K, o, n + 1), np.float32)
    active, frozen = np.zeros(K, bool), np.zeros(K, bool)
    sites[slots] = rng.random((len(slots), n), dtype=np.float32)
    coeffs[slots] = rng.standard_normal((len(slots), o, n + 1)).astype(np.float32)
    active[slots] = True
    frozen[slots[::2]] = True
    return Controller(*map(jnp.asarray, (sites, coeffs, active, frozen)))


def _bits(a):
    """Bit pattern of a float array: equality here is exact, -0.0 and all."""
    a = np.asarray(a)
    return a.view(np.uint32 if a.dtype == np.float32 else np.uint64)


SPEC = ControllerSpec(2, 1, 1, 4, input_low=(-1.0, 0.0), input_high=(1.0, 10.0), internal_low=(0.0,),
                      internal_high=(2.0,), refactor_every=16)


def test_round_trip_is_exact(tmp_path):
    ctrl = _controller(SPEC, 3)
    path = tmp_path / "r.json"
    rules.save(path, SPEC, ctrl)
    spec2, ctrl2 = rules.load(path)
    # refactor_every is not stored, everything else in the spec is.
    assert spec2 == ControllerSpec(2, 1, 1, 4, SPEC.input_low, SPEC.input_high, SPEC.internal_low, SPEC.internal_high)
    for a, b in zip(ctrl, ctrl2):
        assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(_bits(ctrl2.sites), _bits(ctrl.sites))
    np.testing.assert_array_equal(_bits(ctrl2.coeffs), _bits(ctrl.coeffs))
    np.testing.assert_array_equal(ctrl2.active, [True, True, True, False])
    np.testing.assert_array_equal(ctrl2.frozen, [True, False, True, False])
    # The given spec is returned as is, refactor_every included.
    assert rules.load(path, spec=SPEC)[0] is SPEC


def test_inactive_slots_are_dropped_and_rules_compacted(tmp_path):
    ctrl = _controller(SPEC, 2, slots=[1, 3])
    # Stale values in an inactive slot must not leak into the file.
    ctrl = ctrl._replace(sites=ctrl.sites.at[0].set(0.5), coeffs=ctrl.coeffs.at[0].set(7.0))
    d = rules.to_dict(SPEC, ctrl)
    assert len(d["rules"]) == 2
    _, ctrl2 = rules.from_dict(d, spec=SPEC)
    np.testing.assert_array_equal(ctrl2.sites[:2], ctrl.sites[jnp.array([1, 3])])
    np.testing.assert_array_equal(ctrl2.coeffs[:2], ctrl.coeffs[jnp.array([1, 3])])
    np.testing.assert_array_equal(ctrl2.active, [True, True, False, False])
    np.testing.assert_array_equal(ctrl2.frozen, [True, False, False, False])
    assert not np.any(ctrl2.sites[2:]) and not np.any(ctrl2.coeffs[2:])


def test_load_into_larger_capacity_and_other_bounds(tmp_path):
    path = tmp_path / "r.json"
    rules.save(path, SPEC, _controller(SPEC, 3))
    big = ControllerSpec(2, 1, 1, 10, input_low=(0.0, 0.0), input_high=(1023.0, 1023.0))
    spec2, ctrl2 = rules.load(path, spec=big)
    assert spec2 is big and ctrl2.sites.shape == (10, 3) and int(ctrl2.active.sum()) == 3


def test_names_and_description_are_written_and_accepted(tmp_path):
    path = tmp_path / "r.json"
    names = {"input_names": ["a", "b"], "output_names": ["u"], "internal_names": ["h"]}
    rules.save(path, SPEC, _controller(SPEC, 1), names=names, description="hello")
    d = json.loads(path.read_text())
    assert d["description"] == "hello" and d["spec"]["input_names"] == ["a", "b"]
    rules.load(path)
    with pytest.raises(ValueError, match="unknown names key"):
        rules.to_dict(SPEC, _controller(SPEC, 1), names={"inputs": ["a", "b"]})


def test_unsaveable_controller_is_refused(tmp_path):
    with pytest.raises(RuleFileError, match="no rules"):
        rules.to_dict(SPEC, empty(SPEC))
    bad = _controller(SPEC, 2)
    with pytest.raises(RuleFileError, match=r"rules\[1\].coeffs\[0\]\[2\].*finite"):
        rules.to_dict(SPEC, bad._replace(coeffs=bad.coeffs.at[1, 0, 2].set(jnp.nan)))
    with pytest.raises(RuleFileError, match=r"outside \[0, 1\]"):
        rules.to_dict(SPEC, bad._replace(sites=bad.sites.at[0, 0].set(1.5)))


def test_khepera_table3():
    spec, ctrl = rules.load(apriori_path())
    assert (spec.n_inputs, spec.n_outputs, spec.n_internal, spec.capacity) == (5, 2, 1, 32)
    assert spec.input_low == (0.0,) * 5 and spec.input_high == (1.0,) * 5
    assert spec.internal_low == (0.0,) and spec.internal_high == (1.0,)
    np.testing.assert_array_equal(ctrl.active, np.arange(32) < 6)
    np.testing.assert_array_equal(ctrl.frozen, np.arange(32) < 6)
    #                   L  C  R  B  G  y1
    sites = np.array([[0, 0, 0, 0, 0, 0],
                      [0, 0, 0, 0, 0, 1],
                      [0, 0, 0, 0, 1, 0],
                      [0, 0, 0, 0, 1, 1],
                      [0, 1, 0, 0, 0, 0],
                      [0, 1, 0, 0, 0, 1]], np.float32)
    # Constant terms of (v1, v2, y1); every slope in Table 3 is zero.
    a0 = np.array([[1, 1, 0], [1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 0, 0], [0, 1, 0]], np.float32)
    np.testing.assert_array_equal(ctrl.sites[:6], sites)
    np.testing.assert_array_equal(ctrl.coeffs[:6, :, 0], a0)
    assert not np.any(ctrl.coeffs[:, :, 1:]) and not np.any(ctrl.sites[6:])
    d = json.loads(apriori_path().read_text())
    assert d["spec"]["input_names"] == ["L", "C", "R", "B", "G"]
    assert d["spec"]["output_names"] == ["v1", "v2"] and d["spec"]["internal_names"] == ["y1"]
    assert "GECCO 2005" in d["description"] and "Table 3" in d["description"]


def test_apriori_khepera_path_is_a_deprecated_alias():
    with pytest.warns(DeprecationWarning, match=r"rfvjax\.tasks\.khepera\.apriori_path\(\)"):
        old = rules.apriori_khepera_path()
    assert old == apriori_path() and old.is_file()


# ---- validation -------------------------------------------------------------------------------

def _valid():
    return rules.to_dict(SPEC, _controller(SPEC, 2))


def _set(path, value):
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return mutate


def _delete(path):
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        del d[last]
    return mutate


BAD = {
    "site dims": (_set(["rules", 1, "site"], [0.5, 0.5]), r"rules\[1\]\.site: has 2 entries, expected 3"),
    "coeff row dims": (_set(["rules", 0, "coeffs", 1], [0.0] * 5),
                       r"rules\[0\]\.coeffs\[1\]: has 5 entries, expected 4"),
    "coeff row count": (_set(["rules", 0, "coeffs"], [[0.0] * 4]), r"rules\[0\]\.coeffs: has 1 entries, expected 2"),
    "bound dims": (_set(["spec", "input_low"], [0.0]), r"spec\.input_low: has 1 entries, expected 2"),
    "NaN": (_set(["rules", 1, "coeffs", 0, 3], float("nan")), r"rules\[1\]\.coeffs\[0\]\[3\]: NaN is not allowed"),
    "Infinity": (_set(["rules", 0, "site", 2], float("inf")), r"rules\[0\]\.site\[2\]: Infinity is not allowed"),
    "-Infinity": (_set(["spec", "input_high", 0], -float("inf")), r"spec\.input_high\[0\]: -Infinity is not allowed"),
    "too many rules": (lambda d: d["rules"].extend(copy.deepcopy(d["rules"]) * 2),
                       "6 rules exceed the file's capacity 4"),
    "zero rules": (_set(["rules"], []), "no rules"),
    "unknown top key": (_set(["comment"], "x"), "top level: unknown key 'comment'"),
    "unknown spec key": (_set(["spec", "refactor_every"], 8), "spec: unknown key 'refactor_every'"),
    "unknown rule key": (_set(["rules", 1, "weight"], 1.0), r"rules\[1\]: unknown key 'weight'"),
    "missing top key": (_delete(["rules"]), "top level: missing key 'rules'"),
    "missing spec key": (_delete(["spec", "internal_high"]), "spec: missing key 'internal_high'"),
    "missing rule key": (_delete(["rules", 0, "frozen"]), r"rules\[0\]: missing key 'frozen'"),
    "site above 1": (_set(["rules", 1, "site", 0], 1.25), r"rules\[1\]\.site\[0\]: 1.25 is outside \[0, 1\]"),
    "site below 0": (_set(["rules", 0, "site", 1], -0.5), r"rules\[0\]\.site\[1\]: -0.5 is outside \[0, 1\]"),
    "bool for number": (_set(["rules", 0, "coeffs", 0, 0], True),
                        r"rules\[0\]\.coeffs\[0\]\[0\]: expected a number, got boolean true"),
    "bool for int": (_set(["spec", "n_inputs"], True), r"spec\.n_inputs: expected an integer, got boolean true"),
    "string for number": (_set(["rules", 0, "site", 0], "0.5"), r"expected a number, got a string"),
    "number for bool": (_set(["rules", 0, "frozen"], 1), r"rules\[0\]\.frozen: expected true or false"),
    "wrong format": (_set(["format"], "rfv"), "format: expected 'rfvjax-rules'"),
    "wrong version": (_set(["version"], 3), "version: expected one of 1, 2, got 3"),
    "version true": (_set(["version"], True), "version: expected one of 1, 2, got True"),
    "rules not array": (_set(["rules"], {}), "rules: expected an array, got an object"),
    "low above high": (_set(["spec", "internal_low"], [3.0]), "spec: internal_low must be finite and strictly below"),
    "zero capacity": (_set(["spec", "capacity"], 0), r"spec\.capacity: must be >= 1"),
    "huge number": (_set(["rules", 0, "coeffs", 0, 0], 10 ** 400), "too large"),
    "float32 overflow": (_set(["rules", 1, "coeffs", 0, 0], 1e300), r"rules\[1\]\.coeffs: a value overflows float32"),
    "name count": (_set(["spec", "output_names"], ["a", "b"]), r"spec\.output_names: has 2 entries, expected 1"),
    "description type": (_set(["description"], 3), "description: expected a string"),
    "unknown out-of-hull rule": (_set(["spec", "out_of_hull"], "nearest"),
                                 "spec.out_of_hull: expected one of 'large-simplex', 'least-virtual', got 'nearest'"),
    "v2 without out-of-hull rule": (_delete(["spec", "out_of_hull"]), "spec: missing key 'out_of_hull'"),
    "v1 with out-of-hull rule": (_set(["version"], 1), "spec: unknown key 'out_of_hull'"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_file_is_rejected(tmp_path, case):
    mutate, match = BAD[case]
    d = _valid()
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))  # json.dumps writes NaN/Infinity tokens, as a careless writer would
    with pytest.raises(RuleFileError, match=match):
        rules.load(path)
    if case not in ("NaN", "Infinity", "-Infinity"):  # from_dict sees real floats there, checked below
        with pytest.raises(RuleFileError, match=match):
            rules.from_dict(d)


def test_non_finite_python_floats_in_dict():
    d = _valid()
    d["rules"][0]["coeffs"][1][1] = float("nan")
    with pytest.raises(RuleFileError, match=r"rules\[0\]\.coeffs\[1\]\[1\]: nan is not allowed.*finite"):
        rules.from_dict(d)


@pytest.mark.parametrize("text, match", [
    ("{not json", "not valid JSON"),
    ("", "not valid JSON"),
    ("[1, 2]", "top level: expected an object, got an array"),
    ('{"format": "rfvjax-rules", "format": "rfvjax-rules"}', "duplicate key 'format'"),
])
def test_not_a_rule_file(tmp_path, text, match):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(RuleFileError, match=match):
        rules.load(path)


def test_not_utf8(tmp_path):
    path = tmp_path / "bad.json"
    path.write_bytes(b'{"format": "\xff"}')
    with pytest.raises(RuleFileError, match="not valid JSON"):
        rules.load(path)


def test_given_spec_must_match(tmp_path):
    path = tmp_path / "r.json"
    rules.save(path, SPEC, _controller(SPEC, 3))
    with pytest.raises(RuleFileError, match="n_outputs: the file has 1 but the given spec has 2"):
        rules.load(path, spec=ControllerSpec(2, 2, 1, 4))
    with pytest.raises(RuleFileError, match="3 rules exceed the given spec's capacity 2"):
        rules.load(path, spec=ControllerSpec(2, 1, 1, 2))


def test_out_of_hull_rule_is_stored_and_checked(tmp_path):
    spec = ControllerSpec(2, 1, 1, 4, out_of_hull="large-simplex")
    path = tmp_path / "r.json"
    rules.save(path, spec, _controller(spec, 3))
    d = json.loads(path.read_text())
    assert d["version"] == 2 and d["spec"]["out_of_hull"] == "large-simplex"
    assert rules.load(path)[0].out_of_hull == "large-simplex"
    # Rules made for one extension compute something else under the other: refused.
    with pytest.raises(RuleFileError, match="made for 'large-simplex' but the given spec has 'least-virtual'"):
        rules.load(path, spec=ControllerSpec(2, 1, 1, 4, out_of_hull="least-virtual"))


def test_version_1_files_load_with_the_least_virtual_rule(tmp_path):
    d = _valid()
    d["version"] = 1
    del d["spec"]["out_of_hull"]
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(d))
    spec, ctrl = rules.load(path)
    assert spec.out_of_hull == "least-virtual"
    np.testing.assert_array_equal(_bits(ctrl.sites), _bits(rules.from_dict(_valid())[1].sites))
    # A version 1 file states no rule: it takes the given spec's (the a-priori file is one).
    other = ControllerSpec(2, 1, 1, 4, out_of_hull="large-simplex")
    assert rules.load(path, spec=other)[0] is other
    assert rules.load(apriori_path(), spec=ControllerSpec(5, 2, 1, 32, out_of_hull="large-simplex"))[0].out_of_hull \
        == "large-simplex"


# ---- atomic save ------------------------------------------------------------------------------

def _fail_midway(monkeypatch, where):
    real = rules._iter_json

    def broken(obj, level=0):
        for i, chunk in enumerate(real(obj, level)):
            if i == 20:
                raise RuntimeError("disk on fire")
            yield chunk
    if where == "serialise":
        monkeypatch.setattr(rules, "_iter_json", broken)
    else:
        monkeypatch.setattr(jsonio.os, "replace", lambda *a: (_ for _ in ()).throw(RuntimeError("disk on fire")))


@pytest.mark.parametrize("where", ["serialise", "rename"])
def test_failed_save_keeps_old_file(tmp_path, monkeypatch, where):
    path = tmp_path / "r.json"
    rules.save(path, SPEC, _controller(SPEC, 1, seed=1))
    before = path.read_bytes()
    _fail_midway(monkeypatch, where)
    with pytest.raises(RuntimeError, match="disk on fire"):
        rules.save(path, SPEC, _controller(SPEC, 3, seed=2))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["r.json"]


def test_save_replaces_and_keeps_mode(tmp_path):
    path = tmp_path / "r.json"
    path.write_text("old")
    os.chmod(path, 0o640)
    rules.save(path, SPEC, _controller(SPEC, 2))
    assert rules.load(path)[1].active.sum() == 2
    assert path.stat().st_mode & 0o777 == 0o640
    assert os.listdir(tmp_path) == ["r.json"]


def test_file_is_human_readable(tmp_path):
    path = tmp_path / "r.json"
    rules.save(path, SPEC, _controller(SPEC, 2))
    text = path.read_text()
    assert text.startswith('{\n  "format": "rfvjax-rules",\n') and text.endswith("}\n")
    # One line per site and per coefficient row.
    assert sum('"site": [' in line and line.rstrip().endswith("],") for line in text.splitlines()) == 2


# ---- property ---------------------------------------------------------------------------------

@st.composite
def _spec_and_controller(draw):
    l, m, r = draw(st.integers(0, 3)), draw(st.integers(0, 2)), draw(st.integers(0, 2))
    if l + r == 0:
        l = 1
    if m + r == 0:
        m = 1
    K = draw(st.integers(1, 5))
    n, o = l + r, m + r
    f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
    unit = st.floats(0.0, 1.0, width=32)
    n_rules = draw(st.integers(1, K))
    sites = np.array(draw(st.lists(st.lists(unit, min_size=n, max_size=n), min_size=n_rules, max_size=n_rules)),
                     np.float32).reshape(n_rules, n)
    coeffs = np.array(draw(st.lists(f32, min_size=n_rules * o * (n + 1), max_size=n_rules * o * (n + 1))),
                      np.float32).reshape(n_rules, o, n + 1)
    frozen = np.array(draw(st.lists(st.booleans(), min_size=n_rules, max_size=n_rules)), bool)
    lo = draw(st.lists(st.floats(-100, 100), min_size=l, max_size=l))
    spec = ControllerSpec(l, m, r, K, input_low=tuple(lo), input_high=tuple(v + 1.5 for v in lo))
    pad = ((0, K - n_rules),)
    ctrl = Controller(jnp.asarray(np.pad(sites, pad + ((0, 0),))), jnp.asarray(np.pad(coeffs, pad + ((0, 0),) * 2)),
                      jnp.asarray(np.arange(K) < n_rules), jnp.asarray(np.pad(frozen, pad)))
    return spec, ctrl


@settings(max_examples=25, deadline=None)
@given(_spec_and_controller())
def test_round_trip_property(tmp_path_factory, sc):
    spec, ctrl = sc
    path = tmp_path_factory.mktemp("prop") / "r.json"
    rules.save(path, spec, ctrl)
    spec2, ctrl2 = rules.load(path)
    assert spec2 == spec
    for a, b in zip(ctrl, ctrl2):
        assert a.shape == b.shape and a.dtype == b.dtype
    np.testing.assert_array_equal(_bits(ctrl2.sites), _bits(ctrl.sites))
    np.testing.assert_array_equal(_bits(ctrl2.coeffs), _bits(ctrl.coeffs))
    np.testing.assert_array_equal(ctrl2.active, ctrl.active)
    np.testing.assert_array_equal(ctrl2.frozen, ctrl.frozen)
