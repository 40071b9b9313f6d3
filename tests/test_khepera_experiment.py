"""The Khepera experiment's analysis helpers and command line (the end-to-end run is
notebooks/khepera.ipynb, which the suite executes)."""

import json

import numpy as np
import pytest

from rfvjax import cli
from rfvjax.experiments import khepera as X
from rfvjax.tasks.khepera import scenario as S


def test_lamp_flag_is_set_by_light_and_cleared_by_leaving_an_intersection():
    light = np.zeros(30)
    light[3:6] = 0.1  # a lamp before the first intersection
    light[20:22] = 0.05  # and one before the third
    flag = X.lamp_flag(light, leaves=[10, 15, 25])
    want = np.zeros(30)
    want[3:10] = 1  # remembered until the robot leaves intersection 1 at step 10
    want[20:25] = 1
    np.testing.assert_array_equal(flag, want)
    assert X.semantics(flag * 0.8 + 0.1, flag) == pytest.approx(1.0)
    assert X.semantics(-flag, flag) == pytest.approx(-1.0)
    assert np.isnan(X.semantics(np.ones(30), flag))


def test_passages_and_turns_on_a_drawn_path():
    sc = S.family(["LRL"])[0]
    up = np.stack([np.zeros(40), np.linspace(-0.6, 0.0, 40)], 1)  # the stem, to junction 1
    west = np.stack([np.linspace(0.0, -0.72, 50), np.zeros(50)], 1)  # left, to junction 2
    north = np.stack([np.full(30, -0.72), np.linspace(0.0, 0.3, 30)], 1)  # right
    xy = np.concatenate([up, west, north])
    p = S.passages(sc, xy)
    assert p[0] is not None and p[1] is not None and p[2] is None
    assert p[0][0] < p[0][1] < p[1][0] < p[1][1]
    assert S.turns_taken(sc, xy) == ["left", "right", None]
    wrong = np.concatenate([up, -west * [1, 0] + west * [0, 1]])  # right at junction 1
    assert S.turns_taken(sc, wrong)[0] == "right"


@pytest.mark.parametrize("argv, message", [
    (["khepera", "--pop-size", "1"], "--pop-size must be >= 2"),
    (["khepera", "--conditions", "plain", "plain"], "must not repeat"),
    (["khepera", "--runs", "0"], "--runs must be >= 1"),
    (["khepera", "--conditions", "other"], "invalid choice"),
])
def test_khepera_command_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit):
        cli.main(argv)
    assert message in capsys.readouterr().err


def test_khepera_command_reports_a_bad_rule_file(tmp_path, capsys):
    bad = tmp_path / "rules.json"
    bad.write_text(json.dumps({"format": "rfvjax-rules", "version": 1}))
    assert cli.main(["khepera", "--apriori", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    assert "missing key 'spec'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="conditions must be distinct names"):
        X.run(tmp_path / "o", conditions=("plain", "tuned"))


def test_protocol_table_puts_our_rows_next_to_the_papers(tmp_path):
    from benchmarks import bench_khepera as bk

    cond = {"fitness": {"mean": 0.25, "best": 0.3, "var": 0.001}, "wall_time_s": 120.0,
            "held_out_turns_correct_mean": 0.5,
            "best_controller": {"held_out_turns_correct": 2 / 3, "semantics": 0.42}}
    summary = {"protocol": {"runs": 10, "generations": 200}, "fitness_bound": {"mean": 0.8296},
               "conditions": {"plain": dict(cond, fitness_alone={"mean": 0.2, "best": 0.29, "var": 0.002}),
                              "apriori": dict(cond, wall_time_s=60.0)}}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    rows = bk.protocol_table([tmp_path]).splitlines()
    assert rows[2].startswith("| RFV (paper) | 10 x 200 | 0.7728 | 0.8723 | 0.0686 |")
    assert rows[4] == "| rfvjax RFV | 10 x 200 | 0.2500 | 0.3000 | 0.0010 | 67% | 50% | 0.42 | 2.0 |"
    assert rows[5] == "| rfvjax RFV, each run's best re-evaluated alone | 10 x 200 | 0.2000 | 0.2900 | 0.0020 |  |  |  |  |"
    assert rows[6].startswith("| rfvjax RFV + a-priori |") and rows[6].endswith("| 1.0 |")
    assert "| 0.8296 |" in rows[7]
