"""The benchmark scripts: a smoke run of the membership benchmark and the RESULTS.md recorder."""

import pytest

from benchmarks import bench_evaluation, bench_membership
from benchmarks._record import record, report, table


@pytest.mark.slow
def test_benchmark_smoke(tmp_path):
    header, rows, meta = bench_membership.run(K=8, n=2, Q=300, P=2, T=64, repeats=1, scales=((8, 3),))
    assert meta["xla"] == "rfvjax.xla.configure()"  # the settings the suite runs under, recorded
    names = [r[0] for r in rows]
    assert names == ["(a) cold, 1 site set", "(b) warm rollouts", "(c) prepared: preparation",
                     "(c) prepared: queries", "(c0) prepared without triangulation: queries",
                     "(c') prepared, vmap over single queries", "(a') cold, vmap over single queries",
                     "(d) cube-wide, large-simplex rule", "(d') cube-wide, prepared: preparation",
                     "(d') cube-wide, prepared: queries", "(e) cold, K=8 n=3", "(e') prepared, K=8 n=3"]
    assert all(len(r) == len(header) for r in rows)
    checked = [r for r in rows if r[-1].startswith("max |")]
    # Every query row with a scipy reference agrees with it (float32).
    assert [r[0] for r in checked] == [n for i, n in enumerate(names) if i in (0, 3, 6, 7, 9, 10, 11)]
    for r in checked:
        assert float(r[-1].split(";")[0].split()[-1]) < 1e-4
    path = tmp_path / "RESULTS.md"
    record("smoke", table(header, rows), meta, path=path)
    text = path.read_text()
    assert "memberships/s" in text and "jax 0.10.2" in text


def test_report_prints_and_records_only_when_asked(tmp_path, capsys):
    path = tmp_path / "RESULTS.md"
    report("dry", "| a |", save=False, path=path)
    assert capsys.readouterr().out == "| a |\n" and not path.exists()
    report("kept", "| b |", {"k": 1}, path=path)
    assert capsys.readouterr().out == "| b |\n"
    assert "## kept" in path.read_text() and "k=1" in path.read_text()


@pytest.mark.slow
def test_evaluation_benchmark_smoke():
    # Two plant runs (one per device, 50 lanes): one batch against blocks of 8 without the copies;
    # the script itself raises if a result differs.
    rows, meta = bench_evaluation.run("plant", (None, 8), chunks=2, length=2, runs=2)
    assert [r[:2] for r in rows] == [["None", "50 (one batch)"], ["8", "8 of 50"]]
    assert meta["devices"] == 2 and rows[0][-1] == "1.00x"
