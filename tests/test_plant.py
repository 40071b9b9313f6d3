"""The plant task against plain Python loops, fine-tuning against finite differences, the CLI."""

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_batch_invariant, assert_same_bits
from rfvjax import cli, rules
from rfvjax.controller import Controller
from rfvjax.evolution import FinetuneConfig, GAConfig, evolve, finetune
from rfvjax.tasks import plant
from rfvjax.testing import python_closed_loop

SPEC = plant.make_spec(capacity=20)


def _controller(rng, n_rules, dtype=jnp.float64):
    """A tracking-ish controller: u ~ y_r(t+1) - 0.5 y_p(t) plus random rule-wise terms."""
    K, n = SPEC.capacity, SPEC.n_rule_inputs
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T.astype(float)
    sites = np.zeros((K, n))
    # The cube's corners cover the whole domain (scipy has no weights outside the hull). Four
    # corners of a face are co-circular and queries do land on faces (h(0) = 0, clipped
    # inputs), so each face gets a generic site of its own: then the face's triangulation is
    # unique and scipy and rfvjax cannot split the tie differently.
    faces = rng.uniform(0.2, 0.8, (6, n))
    faces[np.arange(6), np.arange(6) % 3] = np.arange(6) // 3
    sites[:n_rules] = np.vstack([corners, faces, rng.uniform(0.1, 0.9, (n_rules - 14, n))])
    coeffs = np.zeros((K, 2, n + 1))
    # In normalised inputs I = (v + 2.5) / 5: u = 5 I1 - 2.5 - 0.5 (5 I2 - 2.5) + noise.
    coeffs[:, 0, :3] = [-1.25, 5.0, -2.5]
    coeffs[:, 0] += rng.normal(0, 0.1, (K, n + 1))
    coeffs[:, 1] = [0.0, 0.0, 1.0, 0.0] + rng.normal(0, 0.05, (K, n + 1))  # h' ~ I2: remembers y_p(t)
    return Controller(jnp.asarray(sites, dtype), jnp.asarray(coeffs, dtype), jnp.asarray(np.arange(K) < n_rules),
                      jnp.zeros(K, bool))


def _python_closed_loop(ctrl, yr):
    """The plant, the reference input and paper eqs. 2-5 step by step in plain Python/scipy."""
    return python_closed_loop(*(np.asarray(a) for a in ctrl[:3]), np.asarray(yr),
                              large_simplex=SPEC.out_of_hull == "large-simplex")


def test_reference_matches_the_paper_formula():
    yr = plant.reference(dtype=np.float64)
    y1, y0, ref = 0.0, 0.0, []  # y_r(t), y_r(t-1)
    for t in range(250):
        r = 0.2 * math.sin(2 * math.pi * t / 25) + 0.4 * math.sin(math.pi * t / 32)
        y1, y0 = 0.6 * y1 + 0.2 * y0 + r, y1
        ref.append(y1)
    np.testing.assert_allclose(yr, ref, rtol=0, atol=1e-12)
    assert yr.shape == (250,) and np.abs(yr).max() < 2.5  # inside the normalisation bounds
    assert plant.plant_next(1.0, 0.5, 0.25) == pytest.approx(0.5 * 3.5 / 2.25 + 0.25)


def test_closed_loop_matches_python_loop_and_population_equals_single():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        yr = jnp.asarray(plant.reference(dtype=np.float64))
        pop = [_controller(rng, n) for n in (16, 18, 20, 20, 17, 15)]
        ref = _python_closed_loop(pop[0], np.asarray(yr))
        yp, u, h, conv = jax.jit(lambda c: plant.simulate(SPEC, c, yr))(pop[0])
        assert bool(conv.all()) and np.ptp(np.asarray(h)) > 0.3  # the internal unit moves
        np.testing.assert_allclose(np.asarray(yp), ref, rtol=0, atol=1e-8)
        rms = float(np.sqrt(np.mean((np.asarray(yr) - ref) ** 2)))
        assert float(plant.rms(SPEC, pop[0], yr)) == pytest.approx(rms, rel=1e-9)
        # The compacted population solve gives every individual its own single rollout.
        stack = jax.tree.map(lambda *a: jnp.stack(a), *pop)
        yps = jax.jit(lambda p: plant.simulate_population(SPEC, p, yr)[0])(stack)
        for i, c in enumerate(pop[1:3], start=1):
            np.testing.assert_allclose(np.asarray(yps[i]), _python_closed_loop(c, np.asarray(yr)), atol=1e-8)
        np.testing.assert_allclose(np.asarray(yps[0]), ref, atol=1e-8)


@pytest.mark.slow
def test_multi_reference_fitness_matches_python_loops():
    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        yrs = plant.training_references(2, np.float64)[:, :60]
        pop = [_controller(rng, n) for n in (16, 19)]
        got = plant.multi_reference_rms(SPEC, yrs)(jax.tree.map(lambda *a: jnp.stack(a), *pop))
        for c, g in zip(pop, np.asarray(got)):
            mse = [np.mean((y - _python_closed_loop(c, y)) ** 2) for y in yrs]
            assert float(g) == pytest.approx(math.sqrt(np.mean(mse)), rel=1e-9)
    assert plant.training_fitness(plant.make_spec(), 0) is plant.paper_fitness(plant.make_spec())
    with pytest.raises(ValueError, match="n_extra"):
        plant.training_references(len(plant.TRAINING_EXCITATIONS) + 1)
    # The training references never use the held-out periods.
    from rfvjax.experiments.plant import HELD_OUT
    assert not {p for e in plant.TRAINING_EXCITATIONS for p in e["periods"]} & set(HELD_OUT["periods"])

def test_overflowing_loop_scores_worst():
    rng = np.random.default_rng(1)
    c = _controller(rng, 15, jnp.float32)
    c = c._replace(coeffs=c.coeffs.at[:, 0, 0].set(1e30))
    assert float(plant.rms(SPEC, c, plant.reference())) == np.inf


@pytest.mark.slow
def test_finetune_gradient_matches_finite_differences_and_never_worsens():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        yr = jnp.asarray(plant.reference(dtype=np.float64)[:80])
        fit = plant.population_rms(SPEC, yr)
        pop = jax.tree.map(lambda *a: jnp.stack(a), *[_controller(rng, n) for n in (15, 16, 17, 18)])
        pop = pop._replace(frozen=pop.frozen.at[:, :2].set(True))  # two a-priori rules each
        base = pop.coeffs[0]
        one = lambda c: fit(jax.tree.map(lambda a: a[:1], pop)._replace(coeffs=c[None]))[0]  # noqa: E731
        g = jax.grad(one)(base)
        eps = 1e-6
        for k, o, j in [(0, 0, 0), (3, 0, 2), (5, 1, 1), (8, 0, 3)]:
            d = jnp.zeros_like(base).at[k, o, j].set(eps)
            fd = (one(base + d) - one(base - d)) / (2 * eps)
            assert float(g[k, o, j]) == pytest.approx(float(fd), rel=1e-4, abs=1e-8)
        assert float(jnp.abs(g[:, 1]).max()) > 0  # gradients flow through the internal unit

        f0 = fit(pop).reshape(2, 2)
        pops = jax.tree.map(lambda a: a.reshape((2, 2) + a.shape[1:]), pop)
        cfg = FinetuneConfig(steps=15, learning_rate=0.02, top=1)
        new, f1, gain = jax.jit(lambda p, f: finetune(fit, p, f, cfg))(pops, f0)
        best = jnp.argmin(f0, axis=1)
        for r in range(2):
            i = int(best[r])
            assert float(f1[r, i]) < float(f0[r, i])  # the best of each run improved...
            assert float(gain[r]) == pytest.approx(float(f0[r, i] - f1[r, i]), rel=1e-9)
            np.testing.assert_array_equal(new.coeffs[r, 1 - i], pops.coeffs[r, 1 - i])  # ...only it (top=1)
            np.testing.assert_array_equal(new.coeffs[r, i, :2], pops.coeffs[r, i, :2])  # frozen: bit-identical
            inactive = ~np.asarray(pops.active[r, i])
            np.testing.assert_array_equal(np.asarray(new.coeffs[r, i])[inactive],
                                          np.asarray(pops.coeffs[r, i])[inactive])
        # The reported fitness is the fitness of the written-back coefficients.
        np.testing.assert_allclose(np.asarray(fit(jax.tree.map(lambda a: a.reshape((4,) + a.shape[2:]), new))),
                                   np.asarray(f1).reshape(-1), rtol=1e-9)



@pytest.mark.slow
def test_closed_loop_gradient_in_the_sites_and_finetuning_them():
    """The closed-loop RMS is differentiable in the sites (against central differences, float64),
    and fine-tuning sites with consequents improves the best, keeps frozen and inactive rules
    bit-identical and every site in the unit cube."""
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        yr = jnp.asarray(plant.reference(dtype=np.float64)[:80])
        fit = plant.population_rms(SPEC, yr)
        pop = jax.tree.map(lambda *a: jnp.stack(a), *[_controller(rng, n) for n in (16, 17, 18, 19)])
        pop = pop._replace(frozen=pop.frozen.at[:, :2].set(True))
        base = pop.sites[0]
        one = lambda s: fit(jax.tree.map(lambda a: a[:1], pop)._replace(sites=s[None]))[0]  # noqa: E731
        g = jax.grad(one)(base)
        eps = 1e-6
        # The random interior sites in every direction, and face sites along their face: a face
        # site moved off its face changes which simplex the clipped queries on that face are in
        # (a kink of the loss, where one-sided derivatives differ).
        checked = [(k, j) for k in (14, 15) for j in range(3)] + [(8, 1), (10, 0), (13, 1)]
        for k, j in checked:
            d = jnp.zeros_like(base).at[k, j].set(eps)
            fd = (one(base + d) - one(base - d)) / (2 * eps)
            assert float(g[k, j]) == pytest.approx(float(fd), rel=1e-4, abs=1e-8), (k, j)
        assert float(jnp.abs(g[14:16]).max()) > 1e-3
        assert np.all(np.asarray(g[16:]) == 0.0)  # inactive slots

        f0 = fit(pop).reshape(2, 2)
        pops = jax.tree.map(lambda a: a.reshape((2, 2) + a.shape[1:]), pop)
        cfg = FinetuneConfig(steps=15, learning_rate=0.02, top=1, sites=True, site_learning_rate=0.005)
        new, f1, gain = jax.jit(lambda p, f: finetune(fit, p, f, cfg))(pops, f0)
        best = jnp.argmin(f0, axis=1)
        moved = 0.0
        for r in range(2):
            i = int(best[r])
            assert float(f1[r, i]) < float(f0[r, i])
            assert float(gain[r]) == pytest.approx(float(f0[r, i] - f1[r, i]), rel=1e-9)
            for a in ("sites", "coeffs"):
                old, nw = np.asarray(getattr(pops, a)[r]), np.asarray(getattr(new, a)[r])
                np.testing.assert_array_equal(nw[1 - i], old[1 - i])  # top=1: the other is untouched
                np.testing.assert_array_equal(nw[i, :2], old[i, :2])  # frozen
                np.testing.assert_array_equal(nw[i][~np.asarray(pops.active[r, i])],
                                              old[i][~np.asarray(pops.active[r, i])])  # inactive
            moved = max(moved, float(np.abs(np.asarray(new.sites[r, i]) - np.asarray(pops.sites[r, i])).max()))
        assert moved > 1e-3  # the sites did move
        assert float(new.sites.min()) >= 0.0 and float(new.sites.max()) <= 1.0
        np.testing.assert_allclose(np.asarray(fit(jax.tree.map(lambda a: a.reshape((4,) + a.shape[2:]), new))),
                                   np.asarray(f1).reshape(-1), rtol=1e-9)

@pytest.mark.slow
def test_reference_construction_fits_the_ideal_control_and_refines_it():
    from rfvjax.experiments.plant import reference_construction

    r = reference_construction(12, refine_steps=4)
    c = r["controller"]
    active = np.asarray(c.active)
    assert active.sum() == 12 and not np.asarray(c.frozen).any()
    sites = np.asarray(c.sites)[active]
    assert sites.min() >= 0.0 and sites.max() <= 1.0
    # Few rules, but the least-squares fit already tracks (the GA's initial populations score ~1).
    assert r["one_step_rms"] < 0.05 and r["rms_lstsq"] < 0.1
    assert r["rms"] <= r["rms_lstsq"]  # the refinement keeps its best iterate
    spec = plant.make_spec()
    assert float(plant.rms(spec, c, plant.reference())) == pytest.approx(r["rms"], rel=1e-6)
    with pytest.raises(ValueError, match="n_rules"):
        reference_construction(8)

@pytest.mark.slow
def test_cli_tiny_protocol_writes_every_file_and_improves(tmp_path, capsys):
    out = tmp_path / "plant"
    argv = ["plant", "--runs", "2", "--generations", "6", "--chunk", "3", "--pop-size", "8", "--out", str(out),
            "--finetune", "--ft-sites", "--ft-every", "3", "--ft-steps", "3", "--ft-top", "2", "--no-progress",
            "--train-references", "1"]
    assert cli.main(argv) == 0
    for name in ("summary.json", "table.md", "best_rules.json", "rms_curves.png", "tracking.png", "diversity.png",
                 "checkpoint.npz"):
        assert (out / name).stat().st_size > 0, name
    assert not list(out.glob("*.tmp*"))
    s = json.loads((out / "summary.json").read_text())
    assert s["protocol"]["runs"] == 2 and s["finetune"]["every"] == 3 and len(s["rms_per_run"]) == 2
    assert s["finetune"]["sites"] and s["method"] == "rfvjax GA + fine-tuning (sites), 2 training references"
    # The GA trained on two references; the table is each run's best on the paper's reference.
    assert s["protocol"]["train_references"] == [{"periods": [15.0, 40.0], "amplitudes": [0.3, 0.3]}]
    assert s["rms_per_run"] != s["training_fitness_per_run"] and len(s["rms_held_out_per_run"]) == 2
    assert s["best_rms_held_out"] == s["rms_held_out_per_run"][s["best_run"]]
    assert set(s["diversity"]["site_distance"]) == {"1", "6"} and s["diversity"]["rules_mean"]["1"] >= plant.MIN_RULES
    # Evolution + fine-tuning improved on generation 0 (in the training fitness, which it sees).
    assert min(s["training_fitness_per_run"]) < s["rms_generation0"]["best"]
    assert s["best_rms_recomputed"] == s["rms"]["best"] and s["best_rms_recomputed_identical"]  # batch-invariant
    table = (out / "table.md").read_text()
    assert "RFV (paper)" in table and "0.0775" in table and "rfvjax GA + fine-tuning (sites), 2 training" in table
    spec, ctrl = rules.load(out / "best_rules.json")
    assert spec == plant.make_spec() and int(ctrl.active.sum()) == s["best_rules"]
    assert "best controller" in capsys.readouterr().out


def test_finetune_checkpoint_settings_name_the_site_options_only_when_sites_move():
    # Checkpoints written before the site options existed (consequents only) still resume.
    assert set(FinetuneConfig().meta()) == {"steps", "learning_rate", "top", "every", "clip"}
    assert FinetuneConfig(sites=True).meta()["site_learning_rate"] == 0.002
    with pytest.raises(ValueError, match="site_learning_rate"):
        FinetuneConfig(site_learning_rate=0.0)


@pytest.mark.parametrize("argv, message", [
    (["--runs", "0"], "--runs must be >= 1"),
    (["--generations", "ten"], "--generations must be an integer"),
    (["--pop-size", "1"], "--pop-size must be >= 2"),
    (["--ft-lr", "0"], "--ft-lr must be > 0"),
    (["--pop-size", "4", "--ft-top", "5"], "--ft-top cannot exceed --pop-size"),
    (["--ft-sites"], "--ft-sites needs --finetune"),
    (["--finetune", "--ft-sites", "--ft-site-lr", "0"], "--ft-site-lr must be > 0"),
])
def test_cli_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["plant", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err


# ---------------------------------------------------------------- lane invariance
@functools.lru_cache(maxsize=1)
def _evolved():
    """Two short GA runs of the plant task, sharded over the two forced host devices (one run
    each) and not; the plant's own fitness on a short horizon."""
    fit = plant.population_rms(SPEC, plant.reference()[:60])
    cfg = GAConfig(SPEC, pop_size=16, init_rules=(4, 12))
    # Sharded: one run per device, evaluated 4 lanes at a time without its copies; unsharded:
    # both runs' 32 individuals in one batch. The same bits are expected of both.
    runs = [evolve(1, fit, cfg, generations=4, chunk=2, runs=2, progress=False, shard=sh, eval_batch=b)
            for sh, b in ((True, 4), (False, None))]
    return fit, runs


@pytest.mark.slow
def test_evolve_sharded_in_blocks_equals_one_device_one_batch_bit_for_bit():
    assert jax.device_count() == 2  # conftest forces two host devices
    _, ((s1, h1), (s2, h2)) = _evolved()
    assert len(s1.population.sites.sharding.device_set) == 2  # really one run per device
    assert_same_bits((s1, h1), (s2, h2))
    assert not np.array_equal(h1["best"][0], h1["best"][1])  # two different runs


@pytest.mark.slow
def test_fitness_of_evolved_controllers_does_not_depend_on_the_batch():
    fit, ((state, _), _) = _evolved()
    pop = jax.tree.map(lambda a: jnp.asarray(a).reshape((-1,) + a.shape[2:]), state.population)  # 32 individuals
    full = assert_batch_invariant(jax.jit(fit), pop, sizes=(1, 3, 16))
    assert np.isfinite(full).all() and np.unique(full).size > 8  # varied, evolved controllers
    # The single-controller entry point agrees too.
    one = jax.tree.map(lambda a: a[5], pop)
    assert float(plant.rms(SPEC, one, plant.reference()[:60])) == full[5]
