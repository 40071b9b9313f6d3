"""Evolution engine: operator invariants, GA on known problems, determinism, runs, checkpoints."""

import json
import logging
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import assert_same_bits
from rfvjax import ControllerSpec, delaunay, ordered
from rfvjax.controller import Controller
from rfvjax.experiments.common import elapsed
from rfvjax.evolution import GAConfig, MutationSchedule, checkpoint, default_params, evolve, init, operators as ops

SPEC = ControllerSpec(n_inputs=2, n_outputs=1, n_internal=0, capacity=10)
PARAMS = default_params()
MIN = ops.min_rules(SPEC)


def _individual(seed, n_free, n_frozen=0):
    rng = np.random.default_rng(seed)
    K = SPEC.capacity
    sites = rng.random((K, 2)).astype(np.float32)
    coeffs = rng.normal(size=(K, 1, 3)).astype(np.float32)
    active = np.arange(K) < n_free + n_frozen
    frozen = np.arange(K) < n_frozen
    sites[:n_frozen] = np.array([[0, 0], [1, 0], [0, 1], [1, 1]])[:n_frozen]  # shared a-priori sites
    coeffs[:n_frozen] = 7.0
    return Controller(jnp.asarray(sites), jnp.asarray(coeffs), jnp.asarray(active), jnp.asarray(frozen))


_cross = jax.jit(lambda k, a, b: ops.voronoi_crossover(k, a, b, SPEC))
_mutate = jax.jit(lambda k, a: ops.mutate(k, a, PARAMS.ops, SPEC))
_mutate_frozen_coeffs = jax.jit(jax.vmap(lambda k, a: ops.mutate(k, a, PARAMS.ops, SPEC, False), in_axes=(0, None)))
_add = jax.jit(lambda k, a: ops.add_site(k, a, SPEC))
_delete = jax.jit(lambda k, a: ops.delete_site(k, a, SPEC))


def _output(ind, x):
    mu = delaunay.membership(ind.sites, ind.active, x)
    return mu @ ind.coeffs[:, 0, 0] + jnp.einsum("qk,kj,qj->q", mu, ind.coeffs[:, 0, 1:], x)


_out = jax.jit(_output)


def _free_sites(ind):
    m = np.asarray(ind.active & ~ind.frozen)
    return {tuple(r) for r in np.asarray(ind.sites)[m].round(6)}, m.sum()


def _frozen_ok(child, parent):
    f = np.asarray(parent.frozen)
    pos = {tuple(r): c for r, c in zip(np.asarray(parent.sites)[f].round(6), np.asarray(parent.coeffs)[f])}
    cf = np.asarray(child.frozen & child.active)
    got = {tuple(r): c for r, c in zip(np.asarray(child.sites)[cf].round(6), np.asarray(child.coeffs)[cf])}
    assert pos.keys() == got.keys()
    for k in pos:
        np.testing.assert_array_equal(pos[k], got[k])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n1=st.integers(MIN, 6), n2=st.integers(MIN, 6), frozen=st.integers(0, 3))
def test_crossover_invariants(seed, n1, n2, frozen):
    n1, n2 = min(n1, SPEC.capacity - frozen), min(n2, SPEC.capacity - frozen)
    p1, p2 = _individual(seed, n1, frozen), _individual(seed + 1, n2, frozen)
    c1, c2 = _cross(jax.random.key(seed), p1, p2)
    for c in (c1, c2):
        k = int(c.active.sum())
        assert MIN <= k <= SPEC.capacity
        _frozen_ok(c, p1)
    trimmed = max(n1, n2) + frozen > SPEC.capacity // 2
    s1, _ = _free_sites(p1)
    s2, _ = _free_sites(p2)
    k1, m1 = _free_sites(c1)
    k2, m2 = _free_sites(c2)
    copied = (k1 == s1) or (k2 == s2)  # a child below the minimum is a copy of its parent
    if not trimmed and not copied:
        # Together the children hold exactly the parents' (non-frozen) rules.
        assert m1 + m2 == n1 + n2
        assert k1 | k2 == s1 | s2


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(MIN, 7), frozen=st.integers(0, 3))
def test_mutation_add_delete_invariants(seed, n, frozen):
    ind = _individual(seed, n, frozen)
    key = jax.random.key(seed)
    m = _mutate(key, ind)
    changed = np.any(np.asarray(m.sites) != np.asarray(ind.sites), axis=1) | np.any(
        np.asarray(m.coeffs) != np.asarray(ind.coeffs), axis=(1, 2))
    assert changed.sum() == 1 and not np.any(changed & np.asarray(ind.frozen))
    assert np.all((np.asarray(m.sites) >= 0) & (np.asarray(m.sites) <= 1))
    d = _delete(key, ind)
    assert int(d.active.sum()) >= MIN and np.array_equal(np.asarray(d.frozen & d.active), np.asarray(ind.frozen))
    assert int(d.active.sum()) == (n + frozen - 1 if n + frozen > MIN and n > 0 else n + frozen)
    a = _add(key, ind)
    new = np.asarray(a.active & ~ind.active)
    assert new.sum() == (1 if n + frozen < SPEC.capacity else 0)
    if new.any():
        z = np.asarray(a.sites)[new]
        # The output is unchanged at the point of insertion.
        np.testing.assert_allclose(np.asarray(_out(a, jnp.asarray(z))), np.asarray(_out(ind, jnp.asarray(z))),
                                   atol=1e-4)


def test_mutation_may_change_frozen_consequents_but_never_frozen_sites():
    # frozen_consequents=False: the rule is drawn among all active ones; a frozen one keeps its
    # site bit for bit and gets new coefficients, a free one moves as with the default.
    ind = _individual(5, 3, 3)
    m = _mutate_frozen_coeffs(jax.random.split(jax.random.key(1), 200), ind)
    site_moved = np.any(np.asarray(m.sites) != np.asarray(ind.sites)[None], axis=2)  # (200, K)
    coeff_changed = np.any(np.asarray(m.coeffs) != np.asarray(ind.coeffs)[None], axis=(2, 3))
    frozen, active = np.asarray(ind.frozen), np.asarray(ind.active)
    assert np.all(coeff_changed.sum(1) == 1) and not np.any(coeff_changed[:, ~active])
    assert not np.any(site_moved[:, frozen]) and np.array_equal(site_moved[:, ~frozen], coeff_changed[:, ~frozen])
    hit_frozen = coeff_changed[:, frozen].any(1).mean()
    assert 0.35 < hit_frozen < 0.65  # 3 of the 6 active rules are frozen
    np.testing.assert_array_equal(np.asarray(m.frozen), np.broadcast_to(frozen, m.frozen.shape))


_disabled = jax.jit(jax.vmap(lambda k, a, b: (ops.voronoi_crossover(k, a, b, SPEC, False),
                                                ops.mutate(k, a, PARAMS.ops, SPEC, True, False),
                                                ops.mutate(k, a, PARAMS.ops, SPEC, False, False),
                                                ops.delete_site(k, a, SPEC, False),
                                                ops.add_site(k, a, SPEC, False))))


def test_a_disabled_operator_returns_its_input_bit_for_bit():
    # The GA applies each operator's draw through ``enabled`` instead of a select after it: a
    # disabled operator must be the identity (crossover: copies of the parents), while the
    # same keys enabled do change most of these individuals.
    ind = [_individual(s, n_free=3 + s % 5, n_frozen=s % 3) for s in range(8)]
    a = jax.tree.map(lambda *x: jnp.stack(x), *ind)
    b = jax.tree.map(lambda *x: jnp.stack(x), *ind[::-1])
    keys = jax.random.split(jax.random.key(4), 8)
    (c1, c2), m, mf, d, ad = _disabled(keys, a, b)
    for got, want in ((c1, a), (c2, b), (m, a), (mf, a), (d, a), (ad, a)):
        assert_same_bits(got, want)
    moved = jax.vmap(_mutate)(keys, a)
    assert np.sum(np.any(np.asarray(moved.coeffs) != np.asarray(a.coeffs), axis=(1, 2, 3))) >= 6


_order = jax.jit(ops._stable_order, static_argnums=1)
_vorder = jax.jit(jax.vmap(ops._stable_order, in_axes=(0, None)), static_argnums=1)


@settings(max_examples=30, deadline=None)
@given(levels=st.lists(st.sampled_from([-1.0, 0.0, 0.25, 0.5, 2.0]), min_size=64, max_size=64),
       K=st.sampled_from([1, 32, 64]))
def test_stable_order_is_a_stable_argsort(levels, K):
    # The crossover packs rules by these ranks instead of a sort: the same permutation, ties
    # (few levels, so many) in index order.
    v = np.asarray(levels, np.float32)
    np.testing.assert_array_equal(np.asarray(_order(jnp.asarray(v), K)), np.argsort(v, kind="stable")[:K])
    # Under vmap too, as the crossover calls it: rows of ties and rows of distinct values.
    rows = np.stack([v, v[::-1], np.linspace(0.0, 1.0, 64, dtype=np.float32)[::-1]])
    np.testing.assert_array_equal(np.asarray(_vorder(jnp.asarray(rows), K)),
                                  np.argsort(rows, axis=1, kind="stable")[:, :K])


@pytest.mark.slow
def test_add_some_gives_each_kid_the_bits_of_a_full_batch_add():
    # _add_some solves only the kids that want an addition, in two halves: the numbers must be
    # those of one add_site per wanted kid in a batch of all of them (the code before the split).
    from rfvjax.evolution import ga

    spec = ControllerSpec(n_inputs=2, n_outputs=1, n_internal=1, capacity=12)
    P, M = 24, 6
    kids = jax.vmap(lambda k, r: ops.random_controller(k, spec, PARAMS.ops, r))(
        jax.random.split(jax.random.key(0), P), jnp.arange(P) % 6 + 4)
    for want in ([3, 5, 11], [0, 1, 2, 3, 4, 20], []):
        w = jnp.zeros(P, bool).at[jnp.asarray(want, int)].set(True)
        got = jax.jit(lambda k, c, w: ga._add_some(k, c, w, spec))(jax.random.key(1), kids, w)
        idx = np.argsort(~np.asarray(w), kind="stable")[:M]
        keys = jax.random.split(jax.random.key(1), P)[idx]
        full = jax.jit(jax.vmap(lambda k, c: ops.add_site(k, c, spec)))(keys, jax.tree.map(lambda a: a[idx], kids))
        expect = jax.tree.map(lambda k, f: np.asarray(k).copy(), kids, full)
        for leaf, f in zip(jax.tree.leaves(expect), jax.tree.leaves(full)):
            for j, i in enumerate(idx):
                if w[i]:
                    leaf[i] = np.asarray(f)[j]
        assert_same_bits(got, expect)


def test_masks_never_leak():
    ind = _individual(3, 6, 2)
    junk = ind._replace(sites=jnp.where(ind.active[:, None], ind.sites, 0.123),
                        coeffs=jnp.where(ind.active[:, None, None], ind.coeffs, 99.0))
    x = jnp.asarray(np.random.default_rng(0).random((50, 2)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(_out(ind, x)), np.asarray(_out(junk, x)))


# ---------------------------------------------------------------- the GA on known problems
XS1 = jnp.linspace(0, 1, 41)[:, None]
TARGET1 = jnp.where(XS1[:, 0] < 0.4, 2 * XS1[:, 0], 0.8 - 1.5 * (XS1[:, 0] - 0.4))
SPEC1 = ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=12)
CFG1 = GAConfig(spec=SPEC1, pop_size=30, init_rules=(2, 6))


def _static_output(ind, xs):
    mu = delaunay.membership(ind.sites, ind.active, xs)
    return jnp.einsum("qk,ko->qo", mu, ind.coeffs[..., 0]) + jnp.einsum("qk,koj,qj->qo", mu, ind.coeffs[..., 1:], xs)


def fitness1(pop):
    # Fixed-order mean (rfvjax.ordered): a fitness of its own must add in a fixed order to be batch-invariant.
    return jax.vmap(lambda ind: jnp.sqrt(ordered.fmean((_static_output(ind, XS1)[:, 0] - TARGET1) ** 2)))(pop)


@pytest.mark.slow
def test_ga_fits_piecewise_linear_function():
    state, hist = evolve(0, fitness1, CFG1, generations=60, chunk=20, progress=False)
    assert hist["best_ever"][0] > 0.1 and float(state.best_fitness) < 0.03
    assert np.all(np.diff(hist["best_ever"]) <= 0)  # elitism: never worse


G = np.linspace(0, 1, 9)
XS2 = jnp.asarray(np.stack(np.meshgrid(G, G), -1).reshape(-1, 2), jnp.float32)
TARGET2 = jnp.abs(XS2[:, 0] - 0.5) + jnp.abs(XS2[:, 1] - 0.3)  # kinks along two lines
CFG2 = GAConfig(spec=ControllerSpec(n_inputs=2, n_outputs=1, n_internal=0, capacity=16), pop_size=30, init_rules=(3, 3))


def fitness2(pop):
    return jax.vmap(lambda ind: jnp.sqrt(jnp.mean((_static_output(ind, XS2)[:, 0] - TARGET2) ** 2)))(pop)


@pytest.mark.slow
def test_ga_grows_rules_when_needed():
    state, hist = evolve(1, fitness2, CFG2, generations=60, chunk=30, progress=False)
    assert float(state.best_fitness) < 0.5 * float(hist["best_ever"][0])
    assert int(state.best.active.sum()) > 3 and hist["rules_mean"][-1] > 3.5



def test_diversity_metrics_match_a_python_loop():
    from rfvjax.evolution.ga import diversity

    rng = np.random.default_rng(11)
    P, K, n = 6, 7, 3
    sites = rng.random((P, K, n)).astype(np.float32)
    active = rng.random((P, K)) < 0.7
    active[:, 0] = True
    fitness = rng.random(P).astype(np.float32)
    fitness[2] = np.inf  # an overflowed rollout is left out of the spread
    best = 4
    pop = Controller(jnp.asarray(sites), jnp.zeros((P, K, 1, n + 1)), jnp.asarray(active), jnp.zeros((P, K), bool))
    got = {k: float(v) for k, v in diversity(pop, jnp.asarray(fitness), jnp.asarray(best)).items()}
    counts = active.sum(1)
    per = [np.mean([min(np.linalg.norm(sites[i, a] - sites[best, b]) for b in range(K) if active[best, b])
                    for a in range(K) if active[i, a]]) for i in range(P)]
    assert got["rules_std"] == pytest.approx(np.std(counts), rel=1e-6)
    assert got["fitness_std"] == pytest.approx(np.std(fitness[np.isfinite(fitness)]), rel=1e-5)
    assert got["site_distance"] == pytest.approx(np.mean(per), rel=1e-5)
    # A population of copies of its best has no diversity at all.
    same = jax.tree.map(lambda a: jnp.broadcast_to(a[best], a.shape), pop)
    zero = diversity(same, jnp.full(P, 0.5, jnp.float32), jnp.asarray(0))
    assert all(float(v) == 0.0 for v in zero.values())

# ---------------------------------------------------------------- determinism, runs, checkpoints
@pytest.mark.slow
def test_determinism_and_no_recompile(caplog):
    a, ha = evolve(5, fitness1, CFG1, generations=6, chunk=3, progress=False)
    with jax.log_compiles(True), caplog.at_level(logging.DEBUG):
        caplog.clear()
        b, hb = evolve(5, fitness1, CFG1, generations=6, chunk=3, progress=False)
    assert not [r for r in caplog.records if "Compiling" in r.getMessage() and "chunk" in r.getMessage()]
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c, _ = evolve(6, fitness1, CFG1, generations=6, chunk=3, progress=False)
    assert not np.array_equal(np.asarray(a.population.sites), np.asarray(c.population.sites))


def test_a_float64_ga_runs_under_x64():
    """default_params(float64) under jax_enable_x64: the population takes the parameters'
    dtype (it was float32 and turned float64 in the first generation, which the scan refused)."""
    spec = ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=4)
    cfg = GAConfig(spec=spec, pop_size=4, init_rules=(2, 4))
    xs = jnp.linspace(0.0, 1.0, 5)[:, None]

    def fit(pop):
        err = lambda ind: _static_output(ind, xs.astype(ind.sites.dtype))[:, 0] - 0.5  # noqa: E731
        return jax.vmap(lambda ind: ordered.fmean(err(ind) ** 2))(pop)

    with jax.enable_x64(True):
        state, hist = evolve(0, fit, cfg, default_params(jnp.float64), generations=2, chunk=2, progress=False)
        assert state.population.sites.dtype == state.population.coeffs.dtype == state.fitness.dtype == jnp.float64
    assert np.all(np.isfinite(np.asarray(state.fitness)))


@pytest.mark.slow
def test_batched_runs_sharded_equal_unsharded():
    assert jax.device_count() == 2  # conftest forces two host devices
    s1, h1 = evolve(2, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, shard=True)
    s2, h2 = evolve(2, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, shard=False)
    assert h1["best"].shape == (2, 4)
    assert len(s1.population.sites.sharding.device_set) == 2  # really spread over both devices
    # One run per device (padded to two inside, rfvjax.ordered) against two runs on one device:
    # the same bits, states and histories alike.
    assert_same_bits((s1, h1), (s2, h2))
    assert not np.array_equal(np.asarray(s1.population.sites[0]), np.asarray(s1.population.sites[1]))


# ---------------------------------------------------------------- evaluation in blocks, copies skipped
def test_same_bits_tells_signed_zeros_apart_and_nans_alike():
    from rfvjax.evolution.evolve import _same_bits

    nan = jnp.float32(jnp.nan)
    a = {"x": jnp.array([[0.0, nan], [1.0, 2.0], [0.0, 1.0]]), "m": jnp.array([True, False, True])}
    b = {"x": jnp.array([[-0.0, nan], [1.0, 2.0], [0.0, 1.0]]), "m": jnp.array([True, False, False])}
    assert _same_bits(a, b).tolist() == [False, True, False]


def test_auto_blocks_split_large_batches_only():
    from rfvjax.evolution.evolve import block_size

    # A single run's 50 and four runs' 200 stay one batch; Khepera's 250 and the plant's 1,250
    # lanes per device go in 8 blocks; a block as large as the batch is the batch.
    assert [block_size("auto", B) for B in (50, 200, 250, 1250)] == [None, None, 32, 157]
    assert (block_size(4, 16), block_size(16, 16), block_size(None, 16)) == (4, None, None)
    for bad in (1, 0, True, 2.5, "all"):
        with pytest.raises(ValueError, match="eval_batch"):
            evolve(0, fitness1, CFG1, generations=1, eval_batch=bad, progress=False)


@settings(max_examples=20, deadline=None)
@given(B=st.integers(2, 24), M=st.integers(2, 9), seed=st.integers(0, 2**16))
def test_blocks_evaluate_the_flagged_lanes_only_and_keep_the_known_values(B, M, seed):
    from rfvjax.evolution.evolve import _in_blocks

    rng = np.random.default_rng(seed)
    todo = rng.random(B) < rng.random()
    vals, known = rng.standard_normal((2, B)).astype(np.float32)
    blocks = []

    def evaluate(keys, x):
        jax.debug.callback(lambda v: blocks.append(v.shape[0]), x)
        return x * 2.0  # exact: any wrong lane or slot shows

    keys = jax.random.split(jax.random.key(0), B)
    got = jax.jit(lambda k, x, t, f: _in_blocks(evaluate, k, x, t, f, M))(keys, vals, todo, known)
    jax.effects_barrier()
    np.testing.assert_array_equal(np.asarray(got), np.where(todo, vals * 2.0, known))
    assert blocks == [M] * -(-int(todo.sum()) // M)  # as many blocks of M as the flagged lanes need


@pytest.mark.slow
def test_sources_name_the_individual_each_slot_copies():
    from rfvjax.evolution.ga import ask_with_sources, tell

    zero = jnp.float32(0.0)
    still = PARAMS._replace(p_crossover=zero, p_mutation=zero, p_add=zero, p_delete=zero)
    state = init(jax.random.key(1), CFG1, PARAMS)
    pop, state, src = ask_with_sources(jax.random.key(2), state, still, CFG1)
    assert np.asarray(src).tolist() == list(range(CFG1.pop_size))  # generation 0: the slots themselves
    state, _ = tell(jax.random.key(3), pop, fitness1(pop), state, still, CFG1)
    for params, copies in ((still, CFG1.pop_size), (PARAMS, None)):
        new, _, src = ask_with_sources(jax.random.key(4), state, params, CFG1)
        assert int(src[0]) == int(jnp.argmin(state.fitness))  # the elite
        same = [all(np.array_equal(np.asarray(a[j]), np.asarray(b[int(src[j])]))
                    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(state.population))) for j in range(len(src))]
        if copies:
            assert all(same)  # no operator ran: every slot is its source
        else:
            assert same[0] and 0 < sum(same) < CFG1.pop_size  # the paper's rates: some copies, mostly not


@pytest.mark.slow
def test_blocks_skip_the_copies_and_change_no_bit():
    blocks = []

    def counted(pop):
        jax.debug.callback(lambda v: blocks.append(v.shape[0]), pop.sites[:, 0, 0])
        return fitness1(pop)

    kw = dict(generations=6, chunk=3, runs=2, progress=False, shard=False)
    got = evolve(7, counted, CFG1, eval_batch=2, **kw)
    jax.effects_barrier()
    assert_same_bits(got, evolve(7, fitness1, CFG1, eval_batch=None, **kw))
    B = 2 * CFG1.pop_size
    assert set(blocks) == {2}
    # Generation 0 evaluates all 60; every later one skips at least each run's elite.
    assert 2 * len(blocks) <= B + 5 * (B - 2)
    # A keyed (noisy) fitness changes every generation: nothing is skipped, and no bit moves.
    blocks.clear()

    def keyed(keys, pop):
        jax.debug.callback(lambda v: blocks.append(v.shape[0]), pop.sites[:, 0, 0])
        return probe(keys, pop)

    got = evolve(7, keyed, CFG1, eval_batch=2, keyed=True, **kw)
    jax.effects_barrier()
    assert 2 * len(blocks) == 6 * B
    assert_same_bits(got, evolve(7, probe, CFG1, eval_batch=None, keyed=True, **kw))
    with pytest.raises(ValueError, match="eval_batch"):
        evolve(7, fitness1, CFG1, eval_batch=1, **kw)


@pytest.mark.slow
def test_checkpoint_resume_is_bit_identical(tmp_path):
    path = tmp_path / "ga.npz"
    full, hf = evolve(3, fitness1, CFG1, generations=8, chunk=2, runs=2, progress=False)
    evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, checkpoint=path)  # "killed" at 4
    assert path.exists() and not list(tmp_path.glob("*.tmp"))
    first_session = checkpoint.read_meta(path)["elapsed_s"]
    time.sleep(0.2)  # the resumed session's own time, on any clock resolution
    t0 = time.perf_counter()
    res, hr = evolve(3, fitness1, CFG1, generations=8, chunk=2, runs=2, progress=False, checkpoint=path, resume=True)
    # The elapsed time adds up over sessions: the first one's plus at most the second one's.
    total = checkpoint.read_meta(path)["elapsed_s"]
    assert 0 < first_session < total <= first_session + time.perf_counter() - t0
    assert elapsed(path, 123.0) == total and elapsed(tmp_path / "absent.npz", 123.0) == 123.0
    # A file from before elapsed times were recorded: the sum stays unknown through a resume,
    # and the experiments fall back on the time they measured.
    with np.load(path) as z:
        arrays = dict(z)
    header = json.loads(arrays["header"].tobytes())
    del header["meta"]["elapsed_s"]
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    legacy = tmp_path / "legacy.npz"
    np.savez(legacy, **arrays)
    evolve(3, fitness1, CFG1, generations=10, chunk=2, runs=2, progress=False, checkpoint=legacy, resume=True)
    assert checkpoint.read_meta(legacy)["elapsed_s"] is None and elapsed(legacy, 123.0) == 123.0
    for x, y in zip(jax.tree.leaves(full), jax.tree.leaves(res)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for k in hf:
        np.testing.assert_array_equal(hf[k], hr[k])
    with pytest.raises(checkpoint.CheckpointError, match="different configuration"):
        evolve(3, fitness1, CFG1, generations=8, chunk=2, runs=3, progress=False, checkpoint=path, resume=True)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="not a readable checkpoint"):
        evolve(3, fitness1, CFG1, generations=8, chunk=2, progress=False, checkpoint=path, resume=True)


def probe(keys, pop):
    # The key itself as the fitness: shows which key each individual got.
    return jax.vmap(lambda k: jax.random.uniform(k))(keys)


def noisy1(keys, pop):
    return fitness1(pop) + 0.05 * probe(keys, pop)


@pytest.mark.slow
def test_keyed_fitness_gets_a_new_key_each_generation_shared_within_a_run(tmp_path):
    last, h = evolve(4, probe, CFG1, generations=5, chunk=5, runs=2, progress=False, keyed=True)
    # Every individual of a run: one key (common random numbers), in every generation.
    f = np.asarray(last.fitness)
    assert np.all(f == f[:, :1]) and np.all(h["fitness_std"] < 1e-6)
    assert len(np.unique(h["best"])) == 10  # new every generation, its own for every run
    # Sharded or not, resumed or not: the same keys, so the same bits. (The probe is exact: noisy1's
    # own arithmetic, fused with its consumer, may round differently in a batch of another size.)
    assert_same_bits((last, h), evolve(4, probe, CFG1, generations=5, chunk=5, runs=2, progress=False, keyed=True,
                                       shard=False))
    path = tmp_path / "ga.npz"
    full = evolve(3, noisy1, CFG1, generations=4, chunk=2, runs=2, progress=False, keyed=True)
    evolve(3, noisy1, CFG1, generations=2, chunk=2, runs=2, progress=False, keyed=True, checkpoint=path)
    assert_same_bits(full, evolve(3, noisy1, CFG1, generations=4, chunk=2, runs=2, progress=False, keyed=True,
                                  checkpoint=path, resume=True))
    # The best's recorded fitness is one noisy evaluation: its own plus 0.05 x a draw in [0, 1).
    excess = np.asarray(full[0].best_fitness) - np.asarray(fitness1(full[0].best))
    assert np.all((excess > 0) & (excess < 0.05))
    with pytest.raises(checkpoint.CheckpointError, match="different configuration"):
        evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, checkpoint=path, resume=True)


def test_keyed_fitness_refuses_finetuning():
    from rfvjax.evolution import FinetuneConfig

    with pytest.raises(ValueError, match="finetune needs a fixed fitness"):
        evolve(0, noisy1, CFG1, generations=2, progress=False, keyed=True, finetune=FinetuneConfig())


def test_mutation_schedule_formula_and_validation():
    s = MutationSchedule(final=0.25)
    assert s.factor(0, 8) == 1.0 and s.factor(4, 8) == 0.5 and s.factor(8, 8) == 0.25
    assert MutationSchedule(1.0).apply(PARAMS, 3, 8) is PARAMS  # the paper's fixed scales: the same arrays
    half = s.apply(PARAMS, 4, 8)
    assert float(half.ops.sigma_site) == float(PARAMS.ops.sigma_site) * 0.5
    assert float(half.ops.sigma_coeff) == float(PARAMS.ops.sigma_coeff) * 0.5
    assert np.asarray(half.ops.sigma_site).dtype == np.asarray(PARAMS.ops.sigma_site).dtype
    # Nothing else moves: the rates and the initial coefficient scale.
    assert_same_bits(half._replace(ops=half.ops._replace(sigma_site=PARAMS.ops.sigma_site,
                                                         sigma_coeff=PARAMS.ops.sigma_coeff)), PARAMS)
    assert s.meta() == {"final": 0.25}
    for bad in (0, -0.1, 1.5, float("nan"), "0.5"):
        with pytest.raises(ValueError, match="final must be in"):
            MutationSchedule(final=bad)


@pytest.mark.slow
def test_mutation_schedule_scales_each_chunk_and_resumes(tmp_path):
    sched = MutationSchedule(final=0.25)  # 4 generations in chunks of 2: factors 1, then 0.5
    ref, href = evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False)
    same, hsame = evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False,
                         schedule=MutationSchedule(final=1.0))
    assert_same_bits((same, hsame), (ref, href))  # a factor of 1 is the paper's GA, bit for bit
    got, hgot = evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, schedule=sched)
    assert not np.array_equal(np.asarray(got.population.sites), np.asarray(ref.population.sites))
    # The reference: the fixed-scale GA, stopped after generation 2, its checkpoint's scales
    # halved by hand, then continued.
    path = tmp_path / "hand.npz"
    evolve(3, fitness1, CFG1, generations=2, chunk=2, runs=2, progress=False, checkpoint=path)
    keys = jax.random.split(jax.random.key(0), 2)
    bparams = jax.tree.map(lambda a: jnp.broadcast_to(a, (2,) + a.shape), PARAMS)
    template = (jax.vmap(lambda k: init(k, CFG1, PARAMS))(keys), bparams, keys)
    carry, done, hist, meta = checkpoint.load(path, template)
    halved = jax.tree.map(lambda a: jnp.broadcast_to(a, (2,) + a.shape), sched.apply(PARAMS, 2, 4))
    checkpoint.save(path, (carry[0], halved, carry[2]), done, hist, meta)
    hand, hhand = evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, checkpoint=path,
                         resume=True)
    assert_same_bits((hand, hhand), (got, hgot))
    # A scheduled run resumes bit-identically, and only with its own schedule.
    path = tmp_path / "sched.npz"
    evolve(3, fitness1, CFG1, generations=2, chunk=2, runs=2, progress=False, checkpoint=path, schedule=sched)
    res, hres = evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, checkpoint=path,
                       resume=True, schedule=sched)
    assert_same_bits((res, hres), (got, hgot))
    with pytest.raises(checkpoint.CheckpointError, match="schedule"):
        evolve(3, fitness1, CFG1, generations=4, chunk=2, runs=2, progress=False, checkpoint=path, resume=True)


def test_checkpoint_settings_added_later_default_for_older_files(tmp_path):
    path = tmp_path / "old.npz"
    carry = {"x": jnp.arange(3.0)}
    checkpoint.save(path, carry, 2, meta={"chunk": 1})  # written before out_of_hull was recorded
    missing = {"out_of_hull": "least-virtual"}
    got, gen, _, _ = checkpoint.load(path, carry, expect={"chunk": 1, "out_of_hull": "least-virtual"}, missing=missing)
    assert gen == 2 and np.array_equal(np.asarray(got["x"]), [0.0, 1.0, 2.0])
    with pytest.raises(checkpoint.CheckpointError, match="out_of_hull='least-virtual'; this run has "
                                                         "out_of_hull='large-simplex'"):
        checkpoint.load(path, carry, expect={"out_of_hull": "large-simplex"}, missing=missing)
    checkpoint.save(path, carry, 2, meta={"chunk": 1, "out_of_hull": "large-simplex"})
    with pytest.raises(checkpoint.CheckpointError, match="different configuration"):
        checkpoint.load(path, carry, expect={"out_of_hull": "least-virtual"}, missing=missing)


@pytest.mark.slow
def test_apriori_rules_survive_evolution():
    apriori = _individual(0, 0, 4)
    cfg = GAConfig(spec=SPEC, pop_size=8, init_rules=(3, 5))
    st0 = init(jax.random.key(0), cfg, PARAMS, apriori)
    assert bool(jnp.all(st0.population.frozen[:, :4]))
    assert bool(jnp.all(st0.population.sites[:, :4] == apriori.sites[:4]))
    with pytest.raises(ValueError, match="capacity"):
        init(jax.random.key(0), GAConfig(spec=SPEC, pop_size=8, init_rules=(7, 8)), PARAMS, apriori)
    # Through a whole evolution, every individual keeps the a-priori rules bit for bit.
    pad = lambda a, n: jnp.concatenate([a, jnp.zeros((n,) + a.shape[1:], a.dtype)])  # noqa: E731
    apriori16 = jax.tree.map(lambda a: pad(a, 6), apriori)
    state, _ = evolve(4, fitness2, CFG2, generations=6, chunk=3, progress=False, apriori=apriori16)
    for ind in (state.best, jax.tree.map(lambda a: a[-1], state.population)):
        assert bool(jnp.all(ind.frozen[:4] & ind.active[:4]))
        np.testing.assert_array_equal(np.asarray(ind.sites[:4]), np.asarray(apriori.sites[:4]))
        np.testing.assert_array_equal(np.asarray(ind.coeffs[:4]), np.asarray(apriori.coeffs[:4]))


@pytest.mark.slow
def test_apriori_consequents_may_evolve_and_the_choice_is_checked_on_resume(tmp_path):
    import dataclasses

    apriori = jax.tree.map(lambda a: jnp.concatenate([a, jnp.zeros((6,) + a.shape[1:], a.dtype)]),
                           _individual(0, 0, 4))
    cfg = dataclasses.replace(CFG2, frozen_consequents=False)
    path = tmp_path / "ga.npz"
    state, _ = evolve(4, fitness2, cfg, generations=6, chunk=3, progress=False, apriori=apriori, checkpoint=path)
    pop = state.population
    assert bool(jnp.all(pop.frozen[:, :4] & pop.active[:, :4]))
    np.testing.assert_array_equal(np.asarray(pop.sites[:, :4]), np.broadcast_to(apriori.sites[:4], (30, 4, 2)))
    # Some individual's a-priori coefficients have moved (6 generations at mutation rate 0.3).
    assert np.any(np.asarray(pop.coeffs[:, :4]) != np.asarray(apriori.coeffs[:4])[None])
    assert checkpoint.read_meta(path)["frozen_consequents"] is False
    with pytest.raises(checkpoint.CheckpointError, match="frozen_consequents=False; this run has "
                                                         "frozen_consequents=True"):
        evolve(4, fitness2, CFG2, generations=9, chunk=3, progress=False, apriori=apriori, checkpoint=path,
               resume=True)


def test_config_validation():
    with pytest.raises(ValueError, match="tournament_size"):
        GAConfig(spec=SPEC, pop_size=4, tournament_size=5)
    with pytest.raises(ValueError, match="init_rules"):
        GAConfig(spec=SPEC, init_rules=(1, 2))
