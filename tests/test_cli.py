"""The command line: defaults taken from the experiments, bad files reported in one line with
exit status 1 (nothing overwritten), no Warp notices from mujoco.mjx."""

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rfvjax import cli
from rfvjax.evolution import FinetuneConfig
from rfvjax.experiments import khepera, plant
from rfvjax.tasks.khepera import scenario as S

# Population 5: --ft-top (default 5) may not exceed it, even without --finetune.
TINY = ["--runs", "1", "--generations", "2", "--pop-size", "5", "--chunk", "1", "--no-progress"]


def _defaults(fn):
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not p.empty}


def test_defaults_come_from_the_experiments():
    ap = cli.build_parser()
    pl, want = ap.parse_args(["plant"]), _defaults(plant.run)
    for k in ("runs", "generations", "pop_size", "seed", "chunk", "out"):
        assert getattr(pl, k) == want[k], k
    ft = FinetuneConfig()
    assert (pl.ft_every, pl.ft_steps, pl.ft_top, pl.ft_lr) == (ft.every, ft.steps, ft.top, ft.learning_rate)
    kh, want = ap.parse_args(["khepera"]), _defaults(khepera.run)
    for k in ("pop_size", "seed", "chunk", "steps", "eval_steps", "out", "sensor_noise", "noise", "noise_check",
              "simulator_noise"):
        assert getattr(kh, k) == want[k], k
    assert kh.conditions == list(want["conditions"])
    assert want["runs"] == khepera.REDUCED["runs"] and want["generations"] == khepera.REDUCED["generations"]


def _one_line_error(capsys, command):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"rfvjax {command}: ") and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def plant_checkpoint(tmp_path_factory):
    """A tiny finished plant run (1 run x 2 generations, population 5, chunk 1)."""
    out = tmp_path_factory.mktemp("plant")
    assert cli.main(["plant", *TINY, "--out", str(out)]) == 0
    return out / "checkpoint.npz"


def _resume_fails(tmp_path, checkpoint_bytes, capsys, *extra):
    out = tmp_path / "o"
    out.mkdir()
    ckpt = out / "checkpoint.npz"
    ckpt.write_bytes(checkpoint_bytes)
    argv = ["plant", *TINY, "--out", str(out), "--resume", *extra]
    assert cli.main(argv) == 1
    assert ckpt.read_bytes() == checkpoint_bytes  # nothing overwritten...
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.npz"]  # ...nor written
    return _one_line_error(capsys, "plant")


@pytest.mark.slow
def test_plant_resume_reports_a_truncated_checkpoint_in_one_line(plant_checkpoint, tmp_path, capsys):
    data = plant_checkpoint.read_bytes()
    err = _resume_fails(tmp_path, data[:len(data) // 2], capsys)
    assert "checkpoint.npz: not a readable checkpoint: truncated, or not an .npz file" in err


@pytest.mark.slow
@pytest.mark.parametrize("extra, what", [(["--chunk", "2"], "chunk=1"), (["--pop-size", "6"], "pop_size=5"),
                                         (["--finetune", "--ft-top", "1"], "finetune=None"),
                                         (["--out-of-hull", "least-virtual"], "out_of_hull='large-simplex'")])
def test_plant_resume_reports_a_checkpoint_of_another_configuration_in_one_line(plant_checkpoint, tmp_path, capsys,
                                                                               extra, what):
    err = _resume_fails(tmp_path, plant_checkpoint.read_bytes(), capsys, *extra)
    assert "checkpoint.npz: written with a different configuration" in err and what in err


@pytest.mark.slow
def test_plant_resume_reports_a_checkpoint_of_another_version_in_one_line(plant_checkpoint, tmp_path, capsys):
    with np.load(plant_checkpoint) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes())
    arrays["header"] = np.frombuffer(json.dumps({**header, "version": 99}).encode(), np.uint8)
    other = tmp_path / "v99.npz"
    np.savez(other, **arrays)
    err = _resume_fails(tmp_path, other.read_bytes(), capsys)
    assert "checkpoint version 99" in err


@pytest.mark.slow
def test_a_finished_checkpoint_resumes_to_the_same_numbers(plant_checkpoint, tmp_path, capsys):
    out = tmp_path / "again"
    out.mkdir()
    (out / "checkpoint.npz").write_bytes(plant_checkpoint.read_bytes())
    assert cli.main(["plant", *TINY, "--out", str(out), "--resume"]) == 0
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plant_checkpoint.parent, out))
    assert a["rms_per_run"] == b["rms_per_run"] and a["best_rms_held_out"] == b["best_rms_held_out"]


@pytest.mark.parametrize("command", ["khepera", "scenarios"])
def test_bad_files_give_the_same_exit_status_everywhere(command, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    argv = (["khepera", "--apriori", str(bad), "--out", str(tmp_path / "o"), "--no-progress"] if command == "khepera"
            else ["scenarios", str(bad), "--out", str(tmp_path / "o")])
    assert cli.main(argv) == 1
    assert str(bad) in _one_line_error(capsys, command)


def test_warp_notices_are_filtered_and_nothing_else():
    text = ("Failed to import warp: No module named 'warp'\nkept\n"
            "Failed to import mujoco_warp: No module named 'warp'\nFailed to import warp: CUDA driver too old\n")
    assert cli._without_warp_notices(text) == "kept\nFailed to import warp: CUDA driver too old\n"


@pytest.mark.slow
def test_commands_print_no_warp_notice(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1]))
    r = subprocess.run([sys.executable, "-m", "rfvjax.cli", "scenarios", "--steps", "5", "--out", str(tmp_path)],
                       capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr
    assert "| scenario | fitness |" in r.stdout
    assert "Failed to import" not in r.stdout + r.stderr


@pytest.mark.parametrize("argv, message", [
    (["khepera", "--pop-size", "1"], "--pop-size must be >= 2"),
    (["khepera", "--conditions", "plain", "plain"], "must not repeat"),
    (["khepera", "--runs", "0"], "--runs must be >= 1"),
    (["khepera", "--conditions", "other"], "invalid choice"),
    (["plant", "--shrink-mutation", "0"], "--shrink-mutation must be in (0, 1]"),
    (["plant", "--shrink-mutation", "1.5"], "--shrink-mutation must be in (0, 1]"),
    (["plant", "--ft-sites"], "--ft-sites needs --finetune"),
    (["khepera", "--sensor-noise", "-0.1"], "--sensor-noise must be in [0, 1)"),
    (["khepera", "--sensor-noise", "nan"], "--sensor-noise must be in [0, 1)"),
    (["khepera", "--sensor-noise", "lots"], "--sensor-noise must be a number"),
    (["khepera", "--noise", "redrawn"], "--noise redrawn needs --sensor-noise > 0"),
    (["khepera", "--noise-check", "1.5"], "--noise-check must be in [0, 1)"),
    (["khepera", "--noise", "fresh"], "invalid choice"),
    (["plant", "--compile-cache", "c", "--no-compile-cache"], "not allowed with argument"),
])
def test_commands_refuse_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit):
        cli.main(argv)
    assert message in capsys.readouterr().err

def test_khepera_command_reports_a_bad_rule_file(tmp_path, capsys):
    bad = tmp_path / "rules.json"
    bad.write_text(json.dumps({"format": "rfvjax-rules", "version": 1}))
    assert cli.main(["khepera", "--apriori", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    assert "missing key 'spec'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="conditions must be distinct names"):
        khepera.run(tmp_path / "o", conditions=("plain", "tuned"))
    with pytest.raises(ValueError, match=r"sensor_noise must be in \[0, 1\)"):
        khepera.run(tmp_path / "o", sensor_noise=1.0)
    with pytest.raises(ValueError, match="noise must be one of frozen, redrawn"):
        khepera.run(tmp_path / "o", sensor_noise=0.02, noise="fresh")
    with pytest.raises(ValueError, match="noise='redrawn' needs sensor_noise > 0"):
        khepera.run(tmp_path / "o", noise="redrawn")
    with pytest.raises(ValueError, match="apriori_consequents must be one of frozen, evolve, got 'free'"):
        khepera.run(tmp_path / "o", apriori_consequents="free")

def test_no_compile_cache_keeps_the_cache_off(monkeypatch, capsys):
    from rfvjax import xla

    monkeypatch.setattr(xla, "compile_cache", lambda *a, **k: pytest.fail("the cache was turned on"))
    cli._start_compile_cache(cli.build_parser().parse_args(["plant", "--no-compile-cache"]))
    monkeypatch.setattr(xla, "compile_cache", lambda path: None)  # RFVJAX_COMPILE_CACHE=off
    cli._start_compile_cache(cli.build_parser().parse_args(["plant"]))
    assert capsys.readouterr().err == ""


@pytest.mark.slow
def test_a_second_run_loads_its_programs_from_the_compile_cache(tmp_path):
    """The same tiny plant run twice, in two processes: the second loads every compiled program
    kept by the first (the folder named once by the environment, once by the option) and
    writes the same checkpoint."""
    cache = tmp_path / "cache"

    def run(out, *extra, **env):
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1]), JAX_LOG_COMPILES="1", **env)
        r = subprocess.run([sys.executable, "-m", "rfvjax.cli", "plant", *TINY, "--out", str(tmp_path / out), *extra],
                           capture_output=True, text=True, env=env, timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
        return r.stderr

    first = run("a", RFVJAX_COMPILE_CACHE=str(cache))
    assert f"compile cache: {cache} (0 MB" in first and "compilation cache hit" not in first
    kept = sorted(p.name for p in cache.iterdir())
    assert kept
    second = run("b", "--compile-cache", str(cache))
    assert second.count("Persistent compilation cache hit") >= sum(k.endswith("-cache") for k in kept) > 0
    a, b = np.load(tmp_path / "a" / "checkpoint.npz"), np.load(tmp_path / "b" / "checkpoint.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        if k == "header":  # the same but for the run's wall time
            ha, hb = (json.loads(z[k].tobytes()) for z in (a, b))
            assert ha["meta"].pop("elapsed_s") > 0 and hb["meta"].pop("elapsed_s") > 0 and ha == hb
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_demo_writes_figures(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path), "--rules", "3"]) == 0
    assert (tmp_path / "membership.png").stat().st_size > 1000
    assert (tmp_path / "rollout.png").stat().st_size > 1000
    assert "done in" in capsys.readouterr().out

def test_demo_rejects_bad_arguments():
    with pytest.raises(SystemExit):
        cli.main(["demo", "--rules", "99"])

@pytest.mark.slow
def test_scenarios_command_writes_files_and_refuses_bad_ones(tmp_path, capsys):
    from rfvjax import cli

    assert cli.main(["scenarios", "--out", str(tmp_path), "--policy", "light_memory"]) == 0
    out = capsys.readouterr().out
    assert "| LRL |" in out and "left, right, left | left, right, left |" in out
    assert (tmp_path / "RRL.png").stat().st_size > 10_000
    assert S.load(tmp_path / "RRL.json").turns == ("right", "right", "left")
    bad = json.loads((tmp_path / "RRL.json").read_text())
    bad["start"]["pos"] = bad["walls"][0][:2]  # on a wall's end
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert cli.main(["scenarios", str(tmp_path / "bad.json"), "--out", str(tmp_path / "b")]) == 1
    assert "inside or against walls" in capsys.readouterr().err
