"""rfvjax.describe and ``rfvjax rules``: the rule text parses back to the file's numbers, the
firing statistics are the memberships' own, and the command reports bad files in one line."""

import json
import re
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from rfvjax import cli, delaunay, describe, rules
from rfvjax.controller import Controller, ControllerSpec
from rfvjax.tasks.khepera import apriori_path

# One shape for every membership test below (K = 8 rules over n = 3 inputs, T = 40 steps), so
# the membership solver compiles once for the whole module.
K, N, T = 8, 3, 40
SPEC3 = ControllerSpec(n_inputs=2, n_outputs=1, n_internal=1, capacity=K, input_low=(-2.0, 0.0),
                       input_high=(2.0, 10.0), internal_low=(-1.0,), internal_high=(1.0,))


def _random_controller(rng, spec, n_active, decimals=3):
    """Random sites and coefficients with some exact zeros, rounded to ``decimals`` so that the
    text at that many digits is exact."""
    n, o, cap = spec.n_rule_inputs, spec.n_rule_outputs, spec.capacity
    sites = np.zeros((cap, n), np.float32)
    sites[:n_active] = np.round(rng.random((n_active, n)), decimals - 1)
    coeffs = np.zeros((cap, o, n + 1), np.float32)
    c = np.round(rng.uniform(-2, 2, (n_active, o, n + 1)), decimals)
    c[rng.random(c.shape) < 0.3] = 0.0
    coeffs[:n_active] = c
    active = np.arange(cap) < n_active
    frozen = active & (np.arange(cap) % 2 == 0)
    return Controller(jnp.asarray(sites), jnp.asarray(coeffs), jnp.asarray(active), jnp.asarray(frozen))


def _parse(text, ins, outs):
    """{rule index: (frozen, site, coefficient rows)} read back from :func:`describe.rule_text`."""
    blocks = re.findall(r"^R(\d+)( \[frozen\])?  IF (.*)\n  THEN (.*)$", text, flags=re.M)
    parsed = {}
    for k, fr, cond, then in blocks:
        site = []
        for j, part in enumerate(cond.split(" AND ")):
            name, value = re.fullmatch(r"(\S+) is (-?[\d.]+)(?: \(-?[\d.]+\))?", part).groups()
            assert name == ins[j]
            site.append(float(value))
        rows = []
        for i, part in enumerate(then.split("; ")):
            name, rhs = part.split(" = ")
            assert name == outs[i]
            tok = rhs.split(" ")
            row = [float(tok[0])] + [0.0] * len(ins)
            for sign, term in zip(tok[1::2], tok[2::2]):
                value, var = term.split("*")
                row[1 + ins.index(var)] = (-1 if sign == "-" else 1) * float(value)
            rows.append(row)
        parsed[int(k)] = (bool(fr), site, rows)
    return parsed


def test_the_apriori_text_has_every_rule_its_names_and_its_numbers():
    path = apriori_path()
    spec, ctrl = rules.load(path)
    raw = json.loads(path.read_text())
    names = describe.names_of(path, spec)
    assert names == {k: raw["spec"][k] for k in ("input_names", "output_names", "internal_names")}
    text = describe.rule_text(spec, ctrl, names)
    assert "barycentric weight of the input in the Delaunay simplex that contains it" in text
    assert "normalised" in text and "(" not in text.split("\n")[3]  # unit bounds: no raw values
    parsed = _parse(text, ["L", "C", "R", "B", "G", "y1"], ["v1", "v2", "y1'"])
    assert sorted(parsed) == list(range(len(raw["rules"])))
    for k, rule in enumerate(raw["rules"]):
        frozen, site, rows = parsed[k]
        assert frozen == rule["frozen"] and site == rule["site"] and rows == rule["coeffs"]


def test_the_text_of_a_random_controller_parses_back_with_raw_units(rng):
    ctrl = _random_controller(rng, SPEC3, 6)
    text = describe.rule_text(SPEC3, ctrl, {"input_names": ["e", "de"]}, digits=3)
    parsed = _parse(text, ["e", "de", "h1"], ["y1", "h1'"])
    assert sorted(parsed) == list(range(6))  # the two inactive slots are not printed
    sites, coeffs = np.asarray(ctrl.sites, np.float64), np.asarray(ctrl.coeffs, np.float64)
    for k, (frozen, site, rows) in parsed.items():
        assert frozen == bool(ctrl.frozen[k])
        np.testing.assert_allclose(site, sites[k], atol=5e-3)
        np.testing.assert_allclose(rows, coeffs[k], atol=5e-4)
        # Exact zeros are left out, every other term is there; the constant always is.
        assert text.split("\n")[4 + 2 * k].count("*") == int(np.count_nonzero(coeffs[k][:, 1:]))
    # Raw units: e in [-2, 2], de in [0, 10], h1 in [-1, 1].
    s0 = sites[0]
    want = [f"e is {s0[0]:.2f} ({-2 + 4 * s0[0]:.3f})", f"de is {s0[1]:.2f} ({10 * s0[1]:.3f})",
            f"h1 is {s0[2]:.2f} ({-1 + 2 * s0[2]:.3f})"]
    assert all(w in text for w in want), (want, text)
    with pytest.raises(ValueError, match="input_names has 1 names"):
        describe.rule_text(SPEC3, ctrl, {"input_names": ["e"]})


def test_firing_shares_are_the_mean_memberships(rng):
    ctrl = _random_controller(rng, SPEC3, 6)
    I = rng.random((T, N)).astype(np.float32)
    st = describe.firing(SPEC3, ctrl, I)
    # One query at a time, not the batch firing() solves: the same memberships, step by step.
    lone = np.stack([np.asarray(delaunay.membership(ctrl.sites, ctrl.active, jnp.asarray(I[t:t + 1])))[0]
                     for t in range(0, T, 8)])
    np.testing.assert_allclose(st["membership"][::8], lone, atol=1e-6)
    mu = st["membership"]
    assert mu.shape == (T, K) and st["steps"] == T
    np.testing.assert_allclose(st["share"], mu.mean(0))
    assert abs(st["share"].sum() - 1) < 1e-5 and np.all(st["share"][~st["active"]] == 0)
    np.testing.assert_allclose(st["top"], np.bincount(mu.argmax(1), minlength=K) / T)
    assert abs(st["top"].sum() - 1) < 1e-12 and np.all(st["fires"] >= st["top"])
    np.testing.assert_allclose(st["fires"], (mu > describe.FIRES).mean(0))
    table = describe.firing_table(st)
    assert table.count("\n| R") == 6 and f"over {T} steps" in table
    frozen_pct = f"{100 * st['share'][st['frozen']].sum():.1f}%"
    assert table.endswith(f"carrying {frozen_pct} of the weight")


def test_the_rule_whose_site_the_path_sits_on_fires_most(rng):
    ctrl = _random_controller(rng, SPEC3, 6)
    k = 4
    I = np.repeat(np.asarray(ctrl.sites[k:k + 1]), T, axis=0)
    st = describe.firing(SPEC3, ctrl, I)
    assert np.argmax(st["share"]) == k and st["top"][k] == 1.0 and st["fires"][k] == 1.0
    assert abs(st["share"][k] - 1) < 1e-5


def _one_line_error(capsys):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rfvjax rules: ") and "Traceback" not in err, err
    return err


def test_the_command_prints_a_file_and_a_results_folder(tmp_path, capsys):
    assert cli.main(["rules", str(apriori_path())]) == 0
    out = capsys.readouterr().out
    assert "R5 [frozen]  IF L is 0.00 AND C is 1.00" in out and "THEN v1 = 0.000; v2 = 1.000; y1' = 0.000" in out
    shutil.copy(apriori_path(), tmp_path / "best_apriori.json")
    assert cli.main(["rules", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"{tmp_path / 'best_apriori.json'}:" in out and "best_plain" not in out
    shutil.copy(apriori_path(), tmp_path / "best_plain.json")
    assert cli.main(["rules", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.index("best_plain.json:") < out.index("best_apriori.json:") and out.count("R0 [frozen]") == 2


def test_the_command_reports_bad_files_in_one_line(tmp_path, capsys):
    # Exit status 1, the status of every bad-file error of the commands (cli._fail).
    missing = tmp_path / "missing.json"
    assert cli.main(["rules", str(missing)]) == 1
    assert str(missing) in _one_line_error(capsys)
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert cli.main(["rules", str(bad)]) == 1
    assert "not valid JSON" in _one_line_error(capsys)
    bad.write_text(json.dumps({"format": "rfvjax-rules", "version": 1}))
    assert cli.main(["rules", str(bad)]) == 1
    assert "missing key 'spec'" in _one_line_error(capsys)
    (tmp_path / "empty").mkdir()
    assert cli.main(["rules", str(tmp_path / "empty")]) == 1
    assert "best_plain.json or best_apriori.json" in _one_line_error(capsys)
    with pytest.raises(SystemExit):
        cli.main(["rules", str(apriori_path()), "--plot", str(tmp_path / "x.png")])
    assert "--plot needs --trajectory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["rules", str(apriori_path()), "--trajectory", "LRR", "--steps", "0"])
    assert "--steps must be >= 1" in capsys.readouterr().err


def test_trajectories_are_khepera_scenarios_only(tmp_path, rng, capsys):
    plant = tmp_path / "plant.json"
    rules.save(plant, SPEC3, _random_controller(rng, SPEC3, 6))
    assert cli.main(["rules", str(plant), "--trajectory", "LRR", "--steps", "5"]) == 1
    assert "Khepera scenarios only" in _one_line_error(capsys)
    assert cli.main(["rules", str(apriori_path()), "--trajectory", "XYZ", "--steps", "5"]) == 1
    assert "neither a scenario of the Khepera family" in _one_line_error(capsys)
    bad = tmp_path / "scenario.json"
    bad.write_text("[]")
    assert cli.main(["rules", str(apriori_path()), "--trajectory", str(bad), "--steps", "5"]) == 1
    assert str(bad) in _one_line_error(capsys)


def test_a_results_folder_names_its_arena(tmp_path, capsys):
    assert cli._results_arena(apriori_path()) is None and cli._results_arena(tmp_path) is None
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"protocol": {"runs": 2}}))  # written before the paper arena
    assert cli._results_arena(tmp_path) == "htree"
    summary.write_text(json.dumps({"protocol": {"arena": "paper"}}))
    assert cli._results_arena(tmp_path) == "paper"
    summary.write_text("[]")
    shutil.copy(apriori_path(), tmp_path / "best_apriori.json")
    assert cli.main(["rules", str(tmp_path), "--trajectory", "LRR", "--steps", "5"]) == 1
    assert "not an `rfvjax khepera` summary" in _one_line_error(capsys)


@pytest.mark.slow
def test_trajectory_end_to_end(tmp_path, rng, capsys):
    """A results folder's two controllers on LRR for 5 steps, with the figure (compiles MJX)."""
    from rfvjax.experiments.khepera import NAMES
    from rfvjax.tasks.khepera import sim

    spec = sim.make_spec(capacity=32)
    rules.save(tmp_path / "best_plain.json", spec, _random_controller(rng, spec, 10), names=NAMES)
    shutil.copy(apriori_path(), tmp_path / "best_apriori.json")
    png = tmp_path / "firing.png"
    assert cli.main(["rules", str(tmp_path), "--trajectory", "LRR", "--steps", "5", "--plot", str(png)]) == 0
    cap = capsys.readouterr()
    assert "compiling" in cap.err
    assert cap.out.count("On LRR (paper arena), 5 steps: fitness ") == 2 and cap.out.count("| rule | frozen |") == 2
    tables = cap.out.split("| rule | frozen |")[1:]
    for table, n_rules in zip(tables, (10, 6)):
        shares = [float(s) for s in re.findall(r"^\| R\d+ \| (?:yes)? \| ([\d.]+)%", table, flags=re.M)]
        assert len(shares) == n_rules and abs(sum(shares) - 100) < 0.1 * n_rules, table
    assert png.stat().st_size > 10_000
