"""What the experiments share (rfvjax.experiments.common), their tables, and evolve's word on
the first chunk's compilation."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from rfvjax import ControllerSpec
from rfvjax.evolution import GAConfig, default_params, evolve
from rfvjax.experiments import common, khepera, plant


def test_stats_know_which_end_is_best():
    x = [0.3, 0.1, 0.2, 0.6]
    lo, hi = common.stats(x, maximize=False), common.stats(x, maximize=True)
    assert list(lo) == ["mean", "median", "best", "worst", "var", "std"]
    assert (lo["best"], lo["worst"], hi["best"], hi["worst"]) == (0.1, 0.6, 0.6, 0.1)
    assert lo["mean"] == hi["mean"] == float(np.mean(np.asarray(x, np.float64)))
    assert lo["median"] == 0.25 and lo["std"] == pytest.approx(np.sqrt(lo["var"]))


def test_ga_settings_are_the_engines():
    config = GAConfig(SPEC, pop_size=8, tournament_size=3, elites=2, init_rules=(2, 4))
    s = common.ga_settings(config)
    assert s == {"p_crossover": 0.8, "p_mutation": 0.3, "p_add": 0.1, "p_delete": 0.1, "sigma_site": 0.1,
                 "sigma_coeff": 0.2, "init_coeff_scale": 0.5, "tournament_size": 3, "elites": 2,
                 "out_of_hull": SPEC.out_of_hull}
    p = default_params()
    for k in ("p_crossover", "p_mutation", "p_add", "p_delete"):
        assert np.float32(s[k]) == np.asarray(getattr(p, k))
    assert common.ga_settings(config, p._replace(p_add=jnp.float32(0.25)))["p_add"] == 0.25
    tuned = p._replace(ops=p.ops._replace(sigma_site=jnp.float32(0.025)))
    assert common.ga_settings(config, tuned)["sigma_site"] == 0.025


def test_markdown_table():
    assert common.markdown_table(["a", "b"], [["x", ""], [1, "y"]]) == "| a | b |\n|---|---|\n| x |  |\n| 1 | y |"
    assert common.markdown_table(["a", "b"], [["", ""]], tight_blanks=True) == "| a | b |\n|---|---|\n| | |"


def _plant_summary(**kw):
    s = {"method": "rfvjax GA", "protocol": {"runs": 2, "generations": 4}, "finetune": None, "best_rms_held_out": 0.5,
         "wall_time_s": 90.0, "rms": {"mean": 0.125, "median": 0.12, "best": 0.1, "worst": 0.15, "std": 0.025}}
    return {**s, **kw}


def test_table1_layouts():
    rows = plant.table1([_plant_summary()]).splitlines()
    assert rows[0] == "| method | runs x generations | mean RMS | median | best | worst | std |"
    assert rows[4] == "| RFV (paper) | 50 x 1200 | 0.0775 | | 0.0235 | | |"
    assert rows[5] == "| **rfvjax GA** | 2 x 4 | 0.1250 | 0.1200 | 0.1000 | 0.1500 | 0.0250 |"
    ft = {"every": 3, "steps": 4, "top": 2, "learning_rate": 0.01}
    rows = plant.table1([_plant_summary(), _plant_summary(method="rfvjax GA + fine-tuning", finetune=ft)],
                        benchmark=True).splitlines()
    assert rows[4] == "| RFV (paper) | 50 x 1200 | 0.0775 |  | 0.0235 |  |  |  |  |"
    # A summary from before the per-run held-out figures leaves their mean blank.
    assert rows[5] == "| rfvjax GA | 2 x 4 | 0.1250 | 0.1200 | 0.1000 | 0.1500 | 0.5000 |  | 1.5 |"
    assert rows[6].startswith("| rfvjax GA + fine-tuning (every 3, 4 Adam steps, top 2, lr 0.01) | 2 x 4 |")


def test_table2_experiment_layout():
    cond = {"fitness": {"mean": 0.25, "best": 0.3, "var": 0.001}, "fitness_alone": {"mean": 0.2, "best": 0.29,
                                                                                     "var": 0.002},
            "held_out_turns_correct_mean": 0.5, "best_controller": {"held_out_turns_correct": 2 / 3, "semantics": 0.42},
            "wall_time_s": 60.0}
    s = {"protocol": {"runs": 3, "generations": 5}, "fitness_bound": {"mean": 0.8296},
         "conditions": {"plain": cond, "apriori": cond}}
    rows = khepera.table2([s]).splitlines()
    assert 'variance | std (paper: its "variance") |' in rows[0]
    assert rows[2] == "| RFV (paper) | 10 x 200 | 0.7728 | 0.8723 | | 0.0686 | | | |"
    assert rows[4] == "| **rfvjax RFV** | 3 x 5 | 0.2500 | 0.3000 | 0.0010 | 0.0316 | 67% | 50% | 0.42 |"
    assert rows[5].startswith("| **rfvjax RFV + a-priori** |")
    assert rows[6] == ("| rfvjax RFV, each run's best re-evaluated alone | 3 x 5 | 0.2000 | 0.2900 | 0.0020 | 0.0447 "
                       "| | | |")
    assert rows[8] == ("| upper bound on this arena (full speed along the route, no proximity penalty) | | 0.8296 | "
                       "0.8296 | | | | | |")
    # Evolved under frozen sensor noise: the rows say so, and each condition gets a noise-free row.
    noisy = {**cond, "fitness_noise_free": {"mean": 0.15, "best": 0.2, "var": 0.0004}}
    s = {**s, "protocol": {**s["protocol"], "arena": "paper", "sensor_noise": 0.02},
         "conditions": {"apriori": noisy}}
    rows = khepera.table2([s]).splitlines()
    assert rows[4].startswith("| **rfvjax RFV + a-priori (paper arena, evolved under sensor noise 0.02)** | 3 x 5 |")
    assert rows[6] == ("| rfvjax RFV + a-priori (paper arena, evolved under sensor noise 0.02), each run's best "
                       "without the noise it evolved under | 3 x 5 | 0.1500 | 0.2000 | 0.0004 | 0.0200 | | | |")
    sim_noise = {**s, "protocol": {**s["protocol"], "sensor_noise": 0.0, "simulator_noise": True,
                                   "noise": "redrawn"}}
    assert khepera.table2([sim_noise]).splitlines()[4].startswith(
        "| **rfvjax RFV + a-priori (paper arena, evolved under the simulator's noise redrawn every generation; "
        "GA figures: best single noisy evaluations)** |")
    # A-priori consequents left to evolve (ours): the a-priori rows say so, the plain ones not.
    adaptive = {**s, "protocol": {"runs": 3, "generations": 5, "arena": "paper", "apriori_consequents": "evolve"},
                "conditions": {"plain": cond, "apriori": cond}}
    rows = khepera.table2([adaptive]).splitlines()
    assert rows[4].startswith("| **rfvjax RFV (paper arena)** |")
    assert rows[5].startswith("| **rfvjax RFV + a-priori (paper arena, a-priori consequents evolve, ours)** |")
    # A noise-free run's bests scored under sensor noise they never evolved with: a row of their own.
    checked = {**cond, "fitness_under_noise": {"mean": 0.1, "best": 0.12, "var": 0.0001, "draws": 8,
                                               "noise_std": 0.02}}
    rows = khepera.table2([{**s, "protocol": {"runs": 3, "generations": 5, "arena": "paper", "sensor_noise": 0.0},
                            "conditions": {"plain": checked}}]).splitlines()
    assert rows[6] == ("| rfvjax RFV (paper arena), each run's best under sensor noise 0.02, never evolved with (ours; "
                       "mean of 8 draws) | 3 x 5 | 0.1000 | 0.1200 | 0.0001 | 0.0100 | | | |")
    rows = khepera.table2([s], benchmark=True).splitlines()
    assert [r.split(" |")[0] for r in rows[4:7]] == [
        "| rfvjax RFV + a-priori (paper arena, evolved under sensor noise 0.02)",
        "| rfvjax RFV + a-priori (paper arena, evolved under sensor noise 0.02), each run's best re-evaluated alone",
        "| rfvjax RFV + a-priori (paper arena, evolved under sensor noise 0.02), each run's best without the noise it "
        "evolved under"]


SPEC = ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=4)


@pytest.mark.slow
@pytest.mark.parametrize("progress", [True, False])
def test_evolve_says_when_the_first_chunk_compiles(progress, capsys):
    def fitness(pop):  # a new function each time: a chunk not compiled yet
        return jnp.sum(jnp.where(pop.active[..., None, None], pop.coeffs, 0.0) ** 2, axis=(1, 2, 3))

    config = GAConfig(SPEC, pop_size=4, init_rules=(2, 4))
    evolve(0, fitness, config, generations=2, chunk=1, progress=progress)
    out = capsys.readouterr().out
    assert ("compiling (first chunk)..." in out) == progress
    assert ("compiled the first chunk in" in out) == progress
    assert out.count("compiling") <= 1
    evolve(1, fitness, config, generations=2, chunk=1, progress=progress)  # compiled already: no word
    assert "compiling" not in capsys.readouterr().out


def test_lamp_flag_is_set_by_light_and_cleared_by_leaving_an_intersection():
    light = np.zeros(30)
    light[3:6] = 0.1  # a lamp before the first intersection
    light[20:22] = 0.05  # and one before the third
    flag = khepera.lamp_flag(light, leaves=[10, 15, 25])
    want = np.zeros(30)
    want[3:10] = 1  # remembered until the robot leaves intersection 1 at step 10
    want[20:25] = 1
    np.testing.assert_array_equal(flag, want)
    assert khepera.semantics(flag * 0.8 + 0.1, flag) == pytest.approx(1.0)
    assert khepera.semantics(-flag, flag) == pytest.approx(-1.0)
    assert np.isnan(khepera.semantics(np.ones(30), flag))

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
    assert rows[2].startswith("| RFV (paper) | 10 x 200 | 0.7728 | 0.8723 |  | 0.0686 |")
    assert rows[4] == "| rfvjax RFV | 10 x 200 | 0.2500 | 0.3000 | 0.0010 | 0.0316 | 67% | 50% | 0.42 | 2.0 |"
    assert rows[5] == ("| rfvjax RFV, each run's best re-evaluated alone | 10 x 200 | 0.2000 | 0.2900 | 0.0020 "
                       "| 0.0447 |  |  |  |  |")
    assert rows[6].startswith("| rfvjax RFV + a-priori |") and rows[6].endswith("| 1.0 |")
    assert "| 0.8296 |" in rows[7]


def test_compare_against_scipy_and_a_plain_bootstrap():
    from scipy import stats as sps

    a, b = np.array([0.2, 0.25, 0.3, 0.22, 0.27]), np.array([0.3, 0.35, 0.33, 0.4, 0.31, 0.36])
    c = common.compare(a, b, n_boot=2000, seed=3)
    assert c["p_mann_whitney"] == pytest.approx(sps.mannwhitneyu(b, a).pvalue)
    assert c["p_b_greater"] == pytest.approx(sps.mannwhitneyu(b, a, alternative="greater").pvalue)
    assert c["p_b_greater"] < 0.01 and c["mean_diff"] == pytest.approx(b.mean() - a.mean())
    # The intervals are those of a bootstrap written out by hand with the same generator.
    rng = np.random.default_rng(3)
    ra, rb = a[rng.integers(0, 5, (2000, 5))], b[rng.integers(0, 6, (2000, 6))]
    np.testing.assert_allclose(c["mean_diff_ci95"], np.percentile(rb.mean(1) - ra.mean(1), [2.5, 97.5]))
    np.testing.assert_allclose(c["std_diff_ci95"], np.percentile(rb.std(1) - ra.std(1), [2.5, 97.5]))
    assert c["mean_diff_ci95"][0] > 0 and c == common.compare(a, b, n_boot=2000, seed=3)  # reproducible
    line = khepera.comparison_line(c)
    assert line.startswith("RFV + a-priori against RFV (6 and 5 runs): mean difference +0.0937 (bootstrap 95% interval "
                           "[+0.0")
    with pytest.raises(ValueError, match=">= 2 runs"):
        common.compare(a[:1], b)


@pytest.mark.slow
def test_khepera_run_under_frozen_sensor_noise(tmp_path):
    kw = dict(runs=2, generations=1, pop_size=2, chunk=1, steps=5, eval_steps=5, progress=False)
    s = khepera.run(tmp_path, sensor_noise=0.05, **kw)
    assert s["protocol"]["sensor_noise"] == 0.05
    for r in s["conditions"].values():
        assert r["alone_equals_ga"] and len(r["fitness_noise_free_per_run"]) == 2
        assert set(r["fitness_noise_free"]) >= {"mean", "best", "std"}
        assert r["fitness_fresh_noise"]["draws"] == khepera.FRESH_DRAWS and len(r["fitness_fresh_noise_per_run"]) == 2
    assert s["protocol"]["light_seen_threshold"] == pytest.approx(0.15)
    assert s["comparison"]["n"] == [2, 2] and 0 <= s["comparison"]["p_mann_whitney"] <= 1
    table = (tmp_path / "table.md").read_text()
    assert "evolved under sensor noise 0.05" in table and "without the noise it evolved under" in table
    assert f"under fresh noise (mean of {khepera.FRESH_DRAWS} draws)" in table
    assert "Mann-Whitney U two-sided p =" in table
    assert "the least proximity a place allows, arrival at the earliest step, noise-free)" in table
    assert json.loads((tmp_path / "summary.json").read_text())["comparison"] == s["comparison"]
    # benchmarks/khepera_stalls.py reads every run's best back through evolve's resume and
    # replays it noise-free: it scores what the experiment's own noise-free re-evaluation did.
    from benchmarks import khepera_stalls

    rows = khepera_stalls.main([str(tmp_path), "--no-record"])
    assert [r[:2] for r in rows] == [[c, str(i)] for c in ("plain", "apriori") for i in range(2)]
    for cond, run, best, replayed, *_ in rows:
        c = s["conditions"][cond]
        assert float(best) == pytest.approx(c["fitness_per_run"][int(run)], abs=1e-4)
        assert float(replayed) == pytest.approx(c["fitness_noise_free_per_run"][int(run)], abs=1e-4)
    # The noise is part of the task the checkpoints belong to: resuming with another is refused.
    with pytest.raises(ValueError, match="task"):
        khepera.run(tmp_path, sensor_noise=0.0, resume=True, **kw)
    # Redrawn every generation: each run's best picked again under fresh draws, which then rank
    # the runs and enter the rank test.
    r = khepera.run(tmp_path / "r", sensor_noise=0.05, noise="redrawn", **{**kw, "generations": 2})
    assert r["protocol"]["noise"] == "redrawn"
    for c in r["conditions"].values():
        assert "alone_equals_ga" not in c and all(0 <= i <= 2 for i in c["picked"])  # 1 + pop_size candidates
        assert c["best_run"] == int(np.argmax(c["fitness_fresh_noise_per_run"]))
        assert len(c["fitness_pick_per_run"]) == 2 and len(c["fitness_noise_free_per_run"]) == 2
    assert r["comparison"]["what"].endswith("under fresh noise")
    assert "redrawn every generation" in (tmp_path / "r" / "table.md").read_text()
    with pytest.raises(ValueError, match="task"):
        khepera.run(tmp_path / "r", sensor_noise=0.05, resume=True, **{**kw, "generations": 2})
    # The simulator's noise: recorded, its light floor raises the "lamp seen" threshold, and it is
    # part of the task too.
    m = khepera.run(tmp_path / "m", simulator_noise=True, conditions=("plain",), **kw)
    assert m["protocol"]["simulator_noise"] and m["protocol"]["noise"] == "frozen"
    assert m["protocol"]["light_seen_threshold"] == pytest.approx(25 / 450)
    assert "fitness_noise_free" in m["conditions"]["plain"] and "fitness_under_noise" not in m["conditions"]["plain"]
    assert "evolved under the simulator's noise" in (tmp_path / "m" / "table.md").read_text()
    with pytest.raises(ValueError, match="task"):
        khepera.run(tmp_path / "m", resume=True, conditions=("plain",), **kw)
