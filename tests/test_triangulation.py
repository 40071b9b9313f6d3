"""The cached triangulation and its walks (rfvjax.delaunay.triangulation, used by prepare/query):
cells against scipy's Delaunay, memberships against scipy and the LP, batch invariance, the
stated tie-break, and the LP fallback."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import Delaunay

from conftest import scipy_membership
from rfvjax import controller as C, delaunay, rules
from rfvjax.delaunay import triangulation
from rfvjax.tasks.khepera import apriori_path
from rfvjax.testing import scipy_large_simplex_membership

K_CAP = 16  # one padded shape for the fast cases: shared compilations


def _case(rng, K, n, cap=K_CAP):
    sites = rng.random((K, n))
    s = np.zeros((cap, n))
    s[:K] = sites
    return sites, s, np.arange(cap) < K


def _bounding_vertices(n, margin=2.0):
    # Restated from the paper's "very large triangle" as rfvjax.testing states it.
    side = n * (1.0 + margin) + margin
    v0 = -margin * np.ones(n)
    return np.vstack([v0, v0 + side * np.eye(n)])


@pytest.mark.parametrize("rule", delaunay.OUT_OF_HULL)
@pytest.mark.parametrize("n, x64", [(3, False), (2, True), pytest.param(6, False, marks=pytest.mark.slow)],
                         ids=["3-float32", "2-float64", "6-float32"])
def test_walk_matches_scipy_and_the_lp(rule, n, x64):
    rng = np.random.default_rng(40 + n)
    tol = 1e-9 if x64 else 1e-4
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        sites, s, a = _case(rng, 12, n)
        rb = delaunay.prepare(jnp.asarray(s, dt), jnp.asarray(a), out_of_hull=rule)
        tri = rb.tri
        assert tri is not None and bool(tri.complete)
        count = int(tri.count)
        optimal = np.asarray(tri.optimal[:count])
        cells = optimal.sum()
        if n <= 3:
            # Every cell found, and no other (no dead end: every ratio test was clear).
            assert optimal.all()
        else:
            # In 6-D in float32 a few ratio tests are decided by rounding: dead ends, kept so
            # that a walk into one goes to the LP, and the cells only they lead to are missed.
            assert optimal.mean() >= 0.98
        inside = np.all(np.asarray(tri.basis[:count]) < K_CAP, axis=1)
        if rule == "large-simplex":
            # scipy's Delaunay of the sites and the bounding vertices.
            expected = Delaunay(np.vstack([sites, _bounding_vertices(n)])).nsimplex
        else:
            # The cells inside the hull are Delaunay(sites)'s; the rest use a bounding vertex.
            cells, expected = np.sum(inside & optimal), Delaunay(sites).nsimplex
        assert cells == expected if n <= 3 else 0.98 * expected <= cells <= expected
        x = np.concatenate([rng.random((400, n)), rng.dirichlet(np.full(12, 0.4), 400) @ sites])
        mu, info = delaunay.query_info(rb, jnp.asarray(x, dt))
        mu = np.asarray(mu, np.float64)
        assert bool(np.all(info.converged))
        assert float(np.mean(info.pivots)) < 3  # walks from the grid box's cell are short
        if rule == "large-simplex":
            err = np.abs(mu[:, :12] - scipy_large_simplex_membership(sites, x)).max()
        else:
            ref = scipy_membership(sites, x[400:])[0]
            err = np.abs(mu[400:, :12] - ref).max()
        assert err <= tol, f"max error {err:.2e} against scipy"
        assert np.all(mu[:, 12:] == 0)
        lp = np.asarray(delaunay.membership(jnp.asarray(s, dt), jnp.asarray(a), jnp.asarray(x, dt), out_of_hull=rule))
        assert np.abs(mu - lp).max() <= tol


def test_walk_bits_do_not_depend_on_the_batch():
    """A lone query, a batch, a reversed batch, chunks and a vmap of single queries: the same
    bits; and padding only renames columns (memberships equal to rounding)."""
    rng = np.random.default_rng(3)
    sites, s, a = _case(rng, 12, 3)
    rb = delaunay.prepare(jnp.asarray(s, jnp.float32), jnp.asarray(a))
    x = jnp.asarray(np.clip(rng.uniform(-0.2, 1.2, (300, 3)), 0, 1), jnp.float32)
    mu = np.asarray(delaunay.query(rb, x))
    np.testing.assert_array_equal(np.asarray(delaunay.query(rb, x[::-1])), mu[::-1])
    np.testing.assert_array_equal(np.asarray(delaunay.query(rb, x, chunk=64)), mu)
    np.testing.assert_array_equal(np.asarray(delaunay.query(rb, x[17])), mu[17])
    per_query = jax.jit(jax.vmap(lambda q: delaunay.query(rb, q)))(x)
    np.testing.assert_array_equal(np.asarray(per_query), mu)
    compact = delaunay.prepare(jnp.asarray(sites, jnp.float32), jnp.ones(12, bool))
    np.testing.assert_allclose(np.asarray(delaunay.query(compact, x)), mu[:, :12], atol=2e-6)
    # Gradients through the readout, as the LP path's.
    c = jnp.asarray(rng.normal(size=K_CAP), jnp.float32)
    g = jax.grad(lambda q: jnp.dot(c, delaunay.query(rb, q)))(x[5])
    g_lp = jax.grad(lambda q: jnp.dot(c, delaunay.membership(jnp.asarray(s, jnp.float32), jnp.asarray(a), q)))(x[5])
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_lp), rtol=1e-3, atol=1e-4)
    assert np.abs(np.asarray(g)).max() > 0


def test_walks_in_rounds_are_the_lone_walks():
    """A batch's walks run in rounds of halving batches (_walk_batch): each query gets the cell,
    flag and step count of its walk alone (the lock-step vmap of _walk), bit for bit. From cell
    0 the walks are long and of many lengths, so several rounds run."""
    rng = np.random.default_rng(5)
    _, s, a = _case(rng, 12, 3)
    rb = delaunay.prepare(jnp.asarray(s, jnp.float32), jnp.asarray(a))
    x = jnp.asarray(rng.random((256, 3)), jnp.float32)
    start = jnp.zeros((256,), jnp.int32)
    lone = jax.jit(jax.vmap(lambda s0, q: triangulation._walk(rb.ss, rb.tri, s0, q)))(start, x)
    rounds = jax.jit(lambda s0, q: triangulation._walk_batch(rb.ss, rb.tri, s0, q, 1, (1, 2)))(start, x)
    steps = np.asarray(lone[2])
    assert steps.max() >= 6 and len(np.unique(steps)) >= 4
    assert np.asarray(lone[1]).all()
    for want, got in zip(lone, rounds):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_a_triangulation_over_capacity_warns_and_queries_use_the_lp():
    rng = np.random.default_rng(4)
    _, s, a = _case(rng, 12, 3)
    s, a = jnp.asarray(s, jnp.float32), jnp.asarray(a)
    with pytest.warns(RuntimeWarning, match="capacity=16"):
        rb = delaunay.prepare(s, a, capacity=16)
    assert rb.tri is None
    x = jnp.asarray(rng.random((50, 3)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(delaunay.query(rb, x)), np.asarray(delaunay.membership(s, a, x)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rb0 = delaunay.prepare(s, a, capacity=0)  # no triangulation asked for: no warning
    assert rb0.tri is None
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="capacity"):
            delaunay.prepare(s, a, capacity=bad)
    # Inside a trace the table cannot be dropped: an incomplete one sends every query to the LP.
    tri = jax.jit(lambda s, a: delaunay.api._prepare_jit(s, a, delaunay.DEFAULT_OUT_OF_HULL, 16))(s, a)
    assert not bool(tri.tri.complete)
    mu, info = delaunay.query_info(tri, x)
    np.testing.assert_array_equal(np.asarray(mu), np.asarray(delaunay.membership(s, a, x)))
    # More failed walks than an LP batch holds: rounds of `chunk` lanes (here 4 of them), each
    # query still the LP's own answer.
    x = jnp.asarray(rng.random((200, 3)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(delaunay.query(tri, x, chunk=64)),
                                  np.asarray(delaunay.membership(s, a, x)))


def test_failed_walks_take_the_lp_answer_and_the_others_keep_theirs():
    """Cells marked not optimal make their walks fail: 1-16 failures (one LP batch of 16),
    17-64 and more than 64 (rounds of chunk = 64 lanes, filled with lanes that must keep their
    walks). Each failed query gets the LP's bits, pivots included; every other query keeps its
    walk's bits and step count; a lone failed query gets its batched bits."""
    rng = np.random.default_rng(8)
    _, s, a = _case(rng, 12, 3)
    s, a = jnp.asarray(s, jnp.float32), jnp.asarray(a)
    rb = delaunay.prepare(s, a)
    x = jnp.asarray(rng.random((300, 3)), jnp.float32)
    info_of = jax.jit(lambda rb, x: delaunay.query_info(rb, x, chunk=64))
    locate = jax.jit(lambda rb, x: triangulation.locate(rb.ss, rb.tri, x))
    mu_walk, info_walk = info_of(rb, x)
    mu_lp, info_lp = delaunay.membership_info(s, a, x)
    basis, _, found, _ = locate(rb, x)
    assert bool(np.all(np.asarray(found)))
    # Each query's cell, by its basis; the least-visited cells first, until the failures reach
    # each range.
    rows = {tuple(b): i for i, b in enumerate(np.asarray(rb.tri.basis[: int(rb.tri.count)]))}
    cell = np.array([rows[tuple(b)] for b in np.asarray(basis)])
    used, visits = np.unique(cell, return_counts=True)
    order = used[np.argsort(visits, kind="stable")]
    seen = set()
    for lo, hi in ((1, 16), (17, 64), (65, 300)):
        broken = np.zeros(len(cell), bool)
        for k in order:
            if broken.sum() >= lo:
                break
            broken |= cell == k
        if not lo <= broken.sum() <= hi:
            continue  # overshot the range (the assertion below says which)
        bad = rb._replace(tri=rb.tri._replace(optimal=rb.tri.optimal.at[np.unique(cell[broken])].set(False)))
        fail = ~np.asarray(locate(bad, x)[2])
        np.testing.assert_array_equal(fail, broken)
        mu, info = info_of(bad, x)
        for got, walk, lp in ((mu, mu_walk, mu_lp), (info.pivots, info_walk.pivots, info_lp.pivots)):
            got, walk, lp = np.asarray(got), np.asarray(walk), np.asarray(lp)
            np.testing.assert_array_equal(got[fail], lp[fail])
            np.testing.assert_array_equal(got[~fail], walk[~fail])
        i = int(np.flatnonzero(fail)[0])
        np.testing.assert_array_equal(np.asarray(delaunay.query(bad, x[i])), np.asarray(mu)[i])
        seen.add(lo)
    assert seen == {1, 17, 65}, seen  # every branch ran


@pytest.mark.slow
@pytest.mark.parametrize("rule", delaunay.OUT_OF_HULL)
def test_the_walk_keeps_the_stated_tie_break(rule):
    """Table 3's co-circular square in (G, y1): the walk finds the LP's diagonal (see
    test_controller.test_table3_flag_latch_is_the_stated_tie_break), so the latch holds."""
    spec, ctrl = rules.load(apriori_path(), spec=C.ControllerSpec(5, 2, 1, 32, out_of_hull=rule))
    rb = delaunay.prepare(ctrl.sites, ctrl.active, out_of_hull=rule)
    assert rb.tri is not None
    mu = np.asarray(delaunay.query(rb, jnp.array([0, 0, 0, 0, 0.5, 0.25])))
    np.testing.assert_allclose(mu[:4], [0.25, 0.25, 0.5, 0.0], atol=1e-6)
    g = np.linspace(0.0, 1.0, 9, dtype=np.float32)
    G, Y = (v.ravel() for v in np.meshgrid(g, g, indexing="ij"))
    x = np.zeros((G.size, 6), np.float32)
    x[:, 4], x[:, 5] = G, Y
    np.testing.assert_allclose(np.asarray(delaunay.query(rb, x)),
                               np.asarray(delaunay.membership(ctrl.sites, ctrl.active, x, out_of_hull=rule)),
                               atol=1e-6)


def test_default_capacity_grows_with_the_work():
    assert triangulation.default_capacity(32, 6) >= 2 * 3789  # twice what scipy finds for random sites
    assert triangulation.default_capacity(32, 2) < triangulation.default_capacity(32, 3)
    assert triangulation.default_capacity(64, 6) > triangulation.default_capacity(32, 6)
