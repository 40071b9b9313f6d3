"""Membership against scipy.spatial.Delaunay, properties, degenerate sets, warm starts, API."""

import functools
import itertools
import logging
from pathlib import Path

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from conftest import scipy_membership
from rfvjax.testing import scipy_large_simplex_membership
from rfvjax import delaunay
from rfvjax.delaunay import membership, membership_info, membership_trajectory

CAP = 40  # one capacity for every oracle case: fewer compilations, and padding is exercised
Q = 2000
_info = jax.jit(membership_info, static_argnames=("chunk", "out_of_hull"))


def _inside_queries(rng, sites, q):
    # Sparse Dirichlet weights spread queries over the hull, near faces and sites too.
    return rng.dirichlet(np.full(len(sites), 0.4), q) @ sites


def _padded(sites, cap=CAP):
    K, n = sites.shape
    s = np.zeros((cap, n))
    s[:K] = sites
    a = np.zeros(cap, bool)
    a[:K] = True
    return s, a


_SLOW = pytest.mark.slow


# The fast tier keeps one case per dimension that matters (a compilation each): n = 2 in float64,
# the plant's n = 3 and the Khepera's n = 6 in float32.
@pytest.mark.parametrize("n, x64", [
    (2, True), (3, False), (6, False), pytest.param(2, False, marks=_SLOW), pytest.param(3, True, marks=_SLOW),
    pytest.param(4, True, marks=_SLOW), pytest.param(4, False, marks=_SLOW), pytest.param(6, True, marks=_SLOW)],
    ids=lambda v: {True: "float64", False: "float32"}.get(v, str(v)))
def test_matches_scipy_delaunay(n, x64):
    rng = np.random.default_rng(n)
    tol = 1e-9 if x64 else 1e-4
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        for K in sorted({n + 2, 12, 25, CAP}):
            sites = rng.random((K, n))
            x = _inside_queries(rng, sites, Q)
            ref, simplex = scipy_membership(sites, x)
            s, a = _padded(sites)
            # scipy's Delaunay(sites) is the oracle of the rule that keeps the sites' own triangulation.
            mu, info = _info(jnp.asarray(s, dt), jnp.asarray(a), jnp.asarray(x, dt), out_of_hull="least-virtual")
            mu = np.asarray(mu, np.float64)
            assert bool(np.all(info.converged)), "iteration cap hit"
            assert np.all(mu[:, K:] == 0.0), "inactive sites must have membership exactly 0"
            err = np.abs(mu[:, :K] - ref).max()
            assert err <= tol, f"K={K}: max error {err:.2e}"
            if x64:  # same simplex: the same vertex set carries the weight
                assert np.array_equal(mu[:, :K] > 1e-7, ref > 1e-7)


# The paper's "very large triangle" taken literally: its oracle is scipy's Delaunay of the sites
# together with the bounding simplex's vertices, on the whole cube (inside and outside the hull).
@pytest.mark.parametrize("n, x64", [(2, True), (6, False), pytest.param(3, False, marks=_SLOW),
                                    pytest.param(6, True, marks=_SLOW)],
                         ids=lambda v: {True: "float64", False: "float32"}.get(v, str(v)))
def test_large_simplex_rule_matches_scipy_with_the_bounding_vertices(n, x64):
    rng = np.random.default_rng(10 + n)
    tol = 1e-9 if x64 else 1e-4
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        differ = []
        for K in sorted({n + 2, 25, CAP}):
            sites = rng.random((K, n))
            x = np.concatenate([rng.random((Q // 2, n)), _inside_queries(rng, sites, Q // 2)])
            ref = scipy_large_simplex_membership(sites, x)
            s, a = _padded(sites)
            mu, info = _info(jnp.asarray(s, dt), jnp.asarray(a), jnp.asarray(x, dt), out_of_hull="large-simplex")
            mu = np.asarray(mu, np.float64)
            assert bool(np.all(info.converged)), "iteration cap hit"
            assert np.all(mu[:, K:] == 0.0)
            err = np.abs(mu[:, :K] - ref).max()
            assert err <= tol, f"K={K}: max error {err:.2e}"
            # It is another function than the other rule's, inside the hull too (for some site
            # sets: with few sites the two can coincide on every query drawn).
            lv = _info(jnp.asarray(s, dt), jnp.asarray(a), jnp.asarray(x, dt), out_of_hull="least-virtual")[0]
            differ.append(float(np.abs(np.asarray(lv, np.float64) - mu).max()))
        assert max(differ) > 0.1



@_SLOW  # four compilations
def test_public_membership_honours_the_out_of_hull_rule():
    # Queries over the whole cube, most of them outside the sites' hull, where the rules differ.
    rng = np.random.default_rng(7)
    sites = jnp.asarray(rng.uniform(0.3, 0.7, (8, 3)), jnp.float32)
    act = jnp.ones(8, bool)
    x = jnp.asarray(rng.random((256, 3)), jnp.float32)
    got = {r: np.asarray(membership(sites, act, x, out_of_hull=r)) for r in delaunay.OUT_OF_HULL}
    for r in delaunay.OUT_OF_HULL:
        np.testing.assert_array_equal(got[r], np.asarray(_info(sites, act, x, out_of_hull=r)[0]))
    assert np.abs(got["large-simplex"] - got["least-virtual"]).max() > 0.5


@_SLOW
@pytest.mark.parametrize("rule", ["large-simplex", "least-virtual"])
def test_memberships_are_differentiable_in_the_sites(rule):
    """jax.grad in the site coordinates against central differences (float64), at a query a
    hair from a simplex facet, an interior one and one outside the hull; inactive sites get 0."""
    rng = np.random.default_rng(8)
    K, n = 12, 3
    with jax.enable_x64(True):
        sites = jnp.asarray(rng.uniform(0.15, 0.85, (K, n)))
        act = jnp.asarray(np.arange(K) < 10)
        X = jnp.asarray(rng.random((4000, n)))
        mu = np.asarray(membership(sites, act, X, out_of_hull=rule))
        smallest = np.where(mu > 0, mu, 2.0).min(axis=1)  # the query's distance to its simplex's boundary
        near = int(np.argmin(smallest))
        assert smallest[near] < 1e-3
        inner = int(np.argmax(np.where(np.asarray(delaunay.outside_hull(sites, act, X)) == 0, smallest, 0)))
        outside = jnp.asarray([0.02, 0.97, 0.05])
        assert float(delaunay.outside_hull(sites, act, outside)) > 0
        c = jnp.asarray(rng.normal(size=K))
        f = jax.jit(lambda s, x: jnp.dot(c, membership(s, act, x, out_of_hull=rule)))
        grad = jax.jit(jax.grad(f))
        eps = 1e-7  # far below the near query's distance to its facet: no difference crosses it
        for x in (X[near], X[inner], outside):
            g = np.asarray(grad(sites, x))
            fd = np.zeros_like(g)
            for k in range(K):
                for j in range(n):
                    d = jnp.zeros_like(sites).at[k, j].set(eps)
                    fd[k, j] = (f(sites + d, x) - f(sites - d, x)) / (2 * eps)
            assert np.abs(g).max() > 0.05  # a gradient worth checking
            np.testing.assert_allclose(g, fd, rtol=0, atol=1e-7 * max(1.0, np.abs(g).max()))
            assert np.all(g[10:] == 0.0)

def test_outside_hull_is_zero_exactly_inside_scipys_hull():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(4)
    sites = rng.uniform(0.2, 0.8, (12, 3))
    x = np.concatenate([rng.random((1500, 3)), _inside_queries(rng, sites, 500)])
    s, a = _padded(sites)
    w = np.asarray(delaunay.outside_hull(jnp.asarray(s, jnp.float32), jnp.asarray(a), jnp.asarray(x, jnp.float32)))
    inside = Delaunay(sites).find_simplex(x) >= 0
    assert w.shape == (len(x),) and inside.sum() > 500 and (~inside).sum() > 500
    assert np.all(w[inside] <= 1e-6) and np.all(w[~inside] > 1e-6)
    # It grows with the distance from the hull: a far corner needs more virtual weight than a near point.
    far = float(delaunay.outside_hull(jnp.asarray(sites), jnp.ones(12, bool), jnp.zeros(3)))
    just_out = sites.min(0) - 0.02  # beyond every site's coordinates, so outside the hull, but close
    near = float(delaunay.outside_hull(jnp.asarray(sites), jnp.ones(12, bool), jnp.asarray(just_out)))
    assert far > near > 1e-6


# ---------------------------------------------------------------- properties (hypothesis)
N_P, K_P, Q_P = 3, 12, 32
# The properties below hold for both rules but reproduction inside the hull, which is the
# least-virtual rule's (the other one's simplices near the boundary use a bounding vertex).
_prop = jax.jit(functools.partial(membership_info, out_of_hull="least-virtual"))

sites_strategy = hnp.arrays(np.float64, (K_P, N_P), elements=st.floats(0, 1, width=32))


def _check_partition(mu):
    assert np.all(mu >= 0)
    np.testing.assert_allclose(mu.sum(-1), 1.0, atol=2e-6)


def _flat_sites():
    # Found by hypothesis: a flat hull (all sites in one plane) where float32 rounding left the
    # dual simplex with no column to enter; it used to report convergence with zero weights.
    s = np.full((K_P, N_P), 0.0703125)
    s[3, 1], s[7, 2], s[10, 2] = 0.22265625, 0.09375, 0.6875
    return s


@settings(max_examples=30, deadline=None)
@given(sites=sites_strategy, n_active=st.integers(N_P + 1, K_P), seed=st.integers(0, 2**31 - 1))
@example(sites=_flat_sites(), n_active=9, seed=2)
def test_partition_of_unity_and_reproduction(sites, n_active, seed):
    rng = np.random.default_rng(seed)
    sites = np.round(sites, 3)  # coarse grid: duplicates and co-spherical sets come up naturally
    active = np.zeros(K_P, bool)
    active[rng.choice(K_P, n_active, replace=False)] = True
    x = np.vstack([rng.random((Q_P // 2, N_P)), _inside_queries(rng, sites[active], Q_P // 2)])
    mu, info = _prop(jnp.asarray(sites, jnp.float32), jnp.asarray(active), jnp.asarray(x, jnp.float32))
    mu = np.asarray(mu, np.float64)
    assert bool(np.all(info.converged))
    _check_partition(mu)
    assert np.all(mu[:, ~active] == 0)
    # Inside the hull the memberships reproduce the query (and so any linear consequent).
    inside = slice(Q_P // 2, None)
    np.testing.assert_allclose(mu[inside] @ sites, x[inside], atol=2e-5)
    f = lambda p: 0.3 + p @ np.array([1.0, -2.0, 0.5])  # noqa: E731
    np.testing.assert_allclose(mu[inside] @ f(sites), f(x[inside]), atol=5e-5)


@jax.jit
def _two_and_three_levels(ss, x, y):
    """Cold solves of x, then warm solves of y from them, on the large-simplex site set ``ss``
    (two cost levels) and on the same set with the all-zero virtual level it no longer carries."""
    ss3 = ss._replace(C=jnp.concatenate([jnp.zeros_like(ss.C[:1]), ss.C]))

    def solves(s):
        cold = jax.vmap(lambda q: delaunay.solve_primal(s, q))(x)
        return cold, jax.vmap(lambda c, q: delaunay.solve_dual(s, c, q))(cold, y)

    return solves(ss), solves(ss3)


@settings(max_examples=25, deadline=None)
@given(sites=sites_strategy, n_active=st.integers(N_P + 1, K_P), seed=st.integers(0, 2**31 - 1))
@example(sites=_flat_sites(), n_active=9, seed=2)
def test_large_simplex_without_its_zero_cost_level_takes_the_same_pivots_to_the_same_bits(sites, n_active, seed):
    """Large-simplex site sets leave out the virtual cost level, which would be all zero: every
    lexicographic test passed over it and its reduced costs stayed exactly +0.0. With that level
    put back, the primal and dual solvers must take the same pivots to the same bits."""
    rng = np.random.default_rng(seed)
    sites = np.round(sites, 2)  # coarse grid: co-spherical ties that the tie-break level decides
    active = np.zeros(K_P, bool)
    active[rng.choice(K_P, n_active, replace=False)] = True
    ss = delaunay.build(jnp.asarray(sites, jnp.float32), jnp.asarray(active), "large-simplex")
    assert ss.C.shape[0] == 2
    assert delaunay.build(jnp.asarray(sites, jnp.float32), jnp.asarray(active), "least-virtual").C.shape[0] == 3
    x, y = (jnp.asarray(rng.random((16, N_P)), jnp.float32) for _ in range(2))
    two, three = _two_and_three_levels(ss, x, y)
    for a, b in zip(two, three):
        zero = np.asarray(b.D[:, 0])  # (lanes, N): the virtual level of each lane
        assert np.all(zero == 0.0) and not np.any(np.signbit(zero))
        for name in ("basis", "Binv", "xB", "converged", "pivots"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert np.array_equal(a.D, b.D[:, 1:])
    assert np.any(np.asarray(two[0].pivots) > 0)


@settings(max_examples=20, deadline=None)
@given(sites=sites_strategy, seed=st.integers(0, 2**31 - 1))
def test_one_at_own_site_and_padding_invariance(sites, seed):
    rng = np.random.default_rng(seed)
    sites = np.unique(np.round(sites, 3), axis=0)
    K = len(sites)
    if K < N_P + 1:
        return
    # Membership is 1 at each (distinct) site.
    padded = np.zeros((K_P, N_P))
    padded[:K] = sites
    act = np.arange(K_P) < K
    q = np.vstack([sites, rng.random((Q_P - K, N_P))])
    # float64 here: hypothesis finds flat (lower-dimensional) hulls, where float32 cannot tell
    # a zero-weight virtual vertex from a tiny positive one. General position float32 is
    # covered by the scipy oracle above.
    with jax.enable_x64(True):
        mu, _ = _prop(jnp.asarray(padded), jnp.asarray(act), jnp.asarray(q))
    mu = np.asarray(mu)
    np.testing.assert_allclose(mu[np.arange(K), np.arange(K)], 1.0, atol=1e-9)
    # Padded with holes and permuted == compact: holes hold junk that must not leak.
    perm = rng.permutation(K_P)
    junk = rng.random((K_P, N_P))
    junk[perm[:K]] = sites
    act2 = np.zeros(K_P, bool)
    act2[perm[:K]] = True
    # In float64: in float32, queries far outside a flat hull can see near-ties at the
    # virtual-weight level that rounding (and hence site order) decides.
    with jax.enable_x64(True):
        mu1, _ = _prop(jnp.asarray(padded), jnp.asarray(act), jnp.asarray(q))
        mu2, _ = _prop(jnp.asarray(junk), jnp.asarray(act2), jnp.asarray(q))
    np.testing.assert_allclose(np.asarray(mu2)[:, perm[:K]], np.asarray(mu1)[:, :K], atol=1e-12)


# ---------------------------------------------------------------- degenerate site sets
def _degenerate_families():
    rng = np.random.default_rng(7)
    for n in (2, 3, 4):
        cube = np.array(list(itertools.product([0.0, 1.0], repeat=n)))
        yield f"cube{n}", cube
        yield f"cube+random{n}", np.vstack([cube, rng.random((5, n))])
    for n in (2, 3):
        yield f"grid{n}", np.array(list(itertools.product([0.0, 0.5, 1.0], repeat=n)))
    yield "duplicates3", np.vstack([np.eye(3), np.zeros((1, 3)), np.eye(3)[:2], rng.random((3, 3))])


def _simplices_overlap(sites, mu):
    """Count pairs of distinct full simplices used by queries whose interiors overlap."""
    n = sites.shape[1]
    simp = {tuple(np.flatnonzero(m > 1e-6)) for m in mu}
    simp = [s for s in simp if len(s) == n + 1]
    cents = np.array([sites[list(s)].mean(0) for s in simp])
    bad = 0
    for s in simp:
        T = np.c_[sites[list(s)], np.ones(n + 1)].T
        lam = np.linalg.solve(T, np.c_[cents, np.ones(len(cents))].T).T
        bad += int((lam > 1e-9).all(1).sum()) - 1
    return bad


# The fast tier keeps the 2-D families (the a-priori flag's square is one); each further
# dimension is a compilation of its own.
@pytest.mark.parametrize("rule", ["least-virtual", "large-simplex"])
@pytest.mark.parametrize("name,sites", [(name, s) if s.shape[1] == 2 else pytest.param(name, s, marks=_SLOW)
                                        for name, s in _degenerate_families()],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_degenerate_sets_are_consistent_and_continuous(name, sites, rule):
    rng = np.random.default_rng(1)
    K, n = sites.shape
    s, a = _padded(sites, 32)
    info_of = lambda s_, a_, x_: _info(s_, a_, x_, out_of_hull=rule)  # noqa: E731
    with jax.enable_x64(True):
        # Consistency: all queries see one triangulation (no two used simplices overlap).
        x = rng.random((Q, n))
        mu, info = info_of(jnp.asarray(s), jnp.asarray(a), jnp.asarray(x))
        mu = np.asarray(mu)[:, :K]
        assert bool(np.all(info.converged))
        _check_partition(mu)
        if not name.startswith("duplicates"):  # shared weight makes supports larger than simplices
            assert _simplices_overlap(sites, mu) == 0
        # Continuity along random segments across many simplex faces (and outside the hull).
        p0, p1 = rng.random((2, 4, n))
        t = np.linspace(0, 1, Q // 4)[:, None]
        path = np.concatenate([(1 - t) * a0 + t * b0 for a0, b0 in zip(p0, p1)])
        mu_p, _ = info_of(jnp.asarray(s), jnp.asarray(a), jnp.asarray(path))
        mu_p = np.asarray(mu_p).reshape(4, Q // 4, -1)
        step = np.linalg.norm(p1 - p0, axis=1).max() / (Q // 4 - 1)
        jump = np.abs(np.diff(mu_p, axis=1)).max()
        assert jump < 50 * step, f"membership jumps by {jump:.3g} over a step of {step:.3g}"
    if name.startswith(("cube", "grid")) and "random" not in name:
        # float32 breaks the ties the same way as float64.
        mu32, _ = info_of(jnp.asarray(s, jnp.float32), jnp.asarray(a), jnp.asarray(x, jnp.float32))
        np.testing.assert_allclose(np.asarray(mu32)[:, :K], mu, atol=1e-4)


@pytest.mark.slow
def test_duplicates_share_weight_equally():
    sites = np.array([[0, 0], [1, 0], [0, 1], [1, 0], [1, 1.0]])
    mu = np.asarray(membership(jnp.asarray(sites, jnp.float32), jnp.ones(5, bool), jnp.array([[0.9, 0.05]])))[0]
    assert mu[1] == pytest.approx(mu[3]) and mu[1] > 0.3
    _check_partition(mu)


# ---------------------------------------------------------------- warm starts
_traj = jax.jit(jax.vmap(membership_trajectory, in_axes=(0, 0, 0)))


@pytest.mark.slow
def test_warm_start_equals_cold_start():
    rng = np.random.default_rng(3)
    P, K, n, T = 3, 20, 4, 300
    sites = rng.random((P, K, n))
    active = rng.random((P, K)) < 0.8
    # Smooth paths that wander in and out of the hull.
    knots = rng.random((P, 7, n)) * 1.2 - 0.1
    t = np.linspace(0, 6, T)
    i = np.minimum(t.astype(int), 5)
    f = (t - i)[None, :, None]
    xs = (1 - f) * knots[:, i] + f * knots[:, i + 1]
    mu_w, info = _traj(jnp.asarray(sites, jnp.float32), jnp.asarray(active), jnp.asarray(xs, jnp.float32))
    assert bool(np.all(info.converged))
    for p in range(P):
        mu_c, _ = _info(jnp.asarray(sites[p], jnp.float32), jnp.asarray(active[p]), jnp.asarray(xs[p], jnp.float32))
        np.testing.assert_allclose(np.asarray(mu_w[p]), np.asarray(mu_c), atol=2e-5)
    assert float(np.mean(info.pivots)) < 1.0  # the point of warm starts


def test_warm_trajectory_in_float64_matches_scipy():
    """membership_trajectory under jax_enable_x64 (its loop counter once turned int64 there and
    the call raised): float64 memberships along a path, against scipy's barycentric weights."""
    rng = np.random.default_rng(5)
    sites = rng.random((9, 2))
    ends = rng.dirichlet(np.ones(9), size=2) @ sites  # inside the hull, where scipy's weights apply
    t = np.linspace(0.0, 1.0, 70)[:, None]
    xs = ends[0] * (1 - t) + ends[1] * t
    with jax.enable_x64(True):
        mu, info = membership_trajectory(jnp.asarray(sites), jnp.ones(9, bool), jnp.asarray(xs), block=8,
                                         out_of_hull="least-virtual")
        assert mu.dtype == jnp.float64
    assert bool(np.all(info.converged)) and int(np.sum(np.asarray(info.pivots))) > 0
    np.testing.assert_allclose(np.asarray(mu), scipy_membership(sites, xs)[0], atol=1e-9)



@pytest.mark.slow
@pytest.mark.parametrize("rule", delaunay.OUT_OF_HULL)
def test_vmapped_trajectories_get_each_lanes_lone_bits(rule):
    """Under vmap the trajectory search runs every lane through its blocks at its own pace
    (tracking._search_lanes) instead of block by block in lock step. Each lane must still get
    the bits of its trajectory alone (tracking._search), however many basis changes the other
    lanes make: with batched or shared site masks, and under a vmap inside a vmap."""
    rng = np.random.default_rng(21)
    P, K, n, T, block = 4, 10, 3, 150, 8  # 150 steps: the last block is padded
    sites = jnp.asarray(rng.random((P, K, n)), jnp.float32)
    active = jnp.asarray(rng.random((P, K)) < 0.85)
    # Lanes from standing still to fast, in and out of the hull: very different event counts.
    xs = []
    for knots in (1, 3, 8, 20):
        pts = rng.random((knots + 1, n)) * 1.2 - 0.1
        t = np.linspace(0, knots, T)
        i = np.minimum(t.astype(int), max(knots - 1, 0))
        f = (t - i)[:, None] if knots > 1 else np.zeros((T, 1))
        xs.append((1 - f) * pts[i] + f * pts[np.minimum(i + 1, knots)])
    xs = jnp.asarray(np.stack(xs), jnp.float32)
    f = functools.partial(membership_trajectory, block=block, out_of_hull=rule)
    mu, info = jax.jit(jax.vmap(f))(sites, active, xs)
    mu_shared, info_shared = jax.jit(jax.vmap(f, in_axes=(0, None, 0)))(sites, active[0], xs)
    mu_nested, _ = jax.jit(jax.vmap(jax.vmap(f)))(*(jnp.stack([a[::-1], a]) for a in (sites, active, xs)))
    lone = jax.jit(f)
    changes = []
    for p in range(P):
        m1, i1 = lone(sites[p], active[p], xs[p])
        np.testing.assert_array_equal(np.asarray(mu[p]), np.asarray(m1))
        np.testing.assert_array_equal(np.asarray(info.pivots[p]), np.asarray(i1.pivots))
        np.testing.assert_array_equal(np.asarray(info.converged[p]), np.asarray(i1.converged))
        np.testing.assert_array_equal(np.asarray(mu_nested[1, p]), np.asarray(m1))
        np.testing.assert_array_equal(np.asarray(mu_nested[0, P - 1 - p]), np.asarray(m1))
        m2, i2 = lone(sites[p], active[0], xs[p])
        np.testing.assert_array_equal(np.asarray(mu_shared[p]), np.asarray(m2))
        np.testing.assert_array_equal(np.asarray(info_shared.pivots[p]), np.asarray(i2.pivots))
        changes.append(int(np.sum(np.asarray(i1.pivots) > 0)))
    assert changes[0] <= 1 and changes[-1] > 3 * max(changes[1], 1)  # the lanes really differ
    # Differentiable through the readout, like membership (the search is cut from autodiff).
    loss = lambda mus: jnp.sum(mus * jnp.arange(K, dtype=jnp.float32))  # noqa: E731
    g = jax.jit(jax.grad(lambda s: loss(jax.vmap(f)(s, active, xs)[0])))(sites)
    cold = jax.vmap(functools.partial(membership, out_of_hull=rule))
    g_cold = jax.jit(jax.grad(lambda s: loss(cold(s, active, xs))))(sites)
    assert float(jnp.max(jnp.abs(g))) > 1.0
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_cold), rtol=1e-3, atol=1e-3)

@pytest.mark.parametrize("rule", delaunay.OUT_OF_HULL)
def test_a_cold_solve_from_a_precomputed_start_is_the_same_bits(rule):
    """solve_primal / primal_fallback from virtual_start(ss) computed once (what the warm
    tracker hoists out of its loop) give every field of the solve from scratch, bit for bit,
    under vmap over site sets and with the fallback on and off."""
    from rfvjax.delaunay import simplex

    rng = np.random.default_rng(11)
    sites = jnp.asarray(rng.random((4, 10, 3)), jnp.float32)
    active = jnp.asarray(rng.random((4, 10)) < 0.8)
    x = jnp.asarray(rng.random((4, 3)), jnp.float32)

    def both(s, a, q):
        ss = delaunay.build(s, a, rule)
        start = simplex.virtual_start(ss)
        warm = simplex.solve_dual(ss, simplex.solve_primal(ss, s[0]), q)
        failed = warm._replace(converged=jnp.zeros((), bool))
        return ((simplex.solve_primal(ss, q), simplex.primal_fallback(ss, failed, q), simplex.recover(ss, warm, q)),
                (simplex.solve_primal(ss, q, start=start), simplex.primal_fallback(ss, failed, q, start),
                 simplex.recover(ss, warm, q, start)))

    fresh, hoisted = jax.jit(jax.vmap(both))(sites, active, x)
    for a, b in zip(jax.tree.leaves(fresh), jax.tree.leaves(hoisted)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(np.sum(np.asarray(fresh[0].pivots))) > 0  # real solves, not the start returned


def test_the_batched_fallback_redoes_only_the_failed_lanes_and_gives_their_bits():
    """recover_batch gathers its unconverged lanes into a batch of 4, 16 or all 64 here (the
    smallest that holds them): each lane must get what the fallback over the whole batch gives
    (recover vmapped, i.e. recover_batch before the gathering), bit for bit, whichever batch
    ran it, with one site set per lane and shared; converged lanes come back untouched."""
    from rfvjax.delaunay import simplex

    rng = np.random.default_rng(12)
    B, K, n = 64, 10, 3
    sites = jnp.asarray(rng.random((B, K, n)), jnp.float32)
    active = jnp.asarray(rng.random((B, K)) < 0.8)
    x = jnp.asarray(rng.random((B, n)), jnp.float32)
    ss = jax.vmap(lambda s, a: delaunay.build(s, a))(sites, active)
    one = jax.tree.map(lambda a: a[0], ss)

    @jax.jit
    def both(failed):
        out = {}
        for name, sset, axis in (("own", ss, 0), ("shared", one, None)):
            warm = jax.vmap(lambda s, q: simplex.solve_dual(s, simplex.solve_primal(s, q), q), (axis, 0))(sset, x)
            warm = warm._replace(converged=warm.converged & ~failed, xB=jnp.where(failed[:, None], 7.0, warm.xB))
            out[name] = (simplex.recover_batch(sset, warm, x, shared_sites=axis is None),
                         jax.vmap(simplex.recover, (axis, 0, 0))(sset, warm, x), warm)
        return out

    for count in (0, 1, 3, 4, 5, 16, 17, 64):  # every branch and both edges of each
        failed = np.zeros(B, bool)
        failed[rng.permutation(B)[:count]] = True
        for name, (got, want, warm) in both(jnp.asarray(failed)).items():
            for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{name}, {count} failed")
            assert bool(jnp.all(got.converged)), (name, count)
            np.testing.assert_array_equal(np.asarray(got.xB)[~failed], np.asarray(warm.xB)[~failed])
            assert not np.any(np.asarray(got.xB)[failed] == 7.0)  # the failed lanes were redone


def test_cold_queries_that_fail_verification_are_solved_by_the_primal_method_in_rounds(monkeypatch):
    """solve_chunk's fallback: queries whose tableau result fails verification (made to fail
    here for 40 of 100, by a test of the query alone) are solved by the primal method, 16 at a
    time (three rounds): the same optimal bases and memberships to rounding as the verified
    path, each failed query's bits equal to its own solve alone, and every other query's bits
    untouched."""
    from rfvjax.delaunay import anchors
    from rfvjax.delaunay.readout import basis_memberships

    rng = np.random.default_rng(21)
    sites, active = _padded(rng.random((14, 3)), cap=16)
    sites, active = jnp.asarray(sites, jnp.float32), jnp.asarray(active)
    x = jnp.asarray(np.concatenate([_inside_queries(rng, np.asarray(sites[:14]), 50), rng.random((50, 3))]),
                    jnp.float32)
    fail = jnp.asarray(rng.permutation(100) < 40)
    assert len(np.unique(np.asarray(x[:, 0]))) == 100  # a query's first input tags it, alone as in the batch
    failing = x[fail, 0]

    def solve(qs):
        ss = delaunay.build(sites, active, delaunay.DEFAULT_OUT_OF_HULL)
        st = anchors.solve_chunk(ss, anchors.build_anchors(ss, sites, active), qs)
        return st, jax.vmap(lambda b, Bi, q: basis_memberships(ss, b, Bi, q))(st.basis, st.Binv, qs)

    verified, mu_verified = jax.jit(lambda q: solve(q))(x)  # a fresh function: traced again when patched
    verify = anchors._tableau_verify

    def failing_verify(ss, tab, q):
        st = verify(ss, tab, q)
        return st._replace(converged=st.converged & ~jnp.any(q[0] == failing))

    monkeypatch.setattr(anchors, "_tableau_verify", failing_verify)
    patched = jax.jit(lambda q: solve(q))
    redone, mu = patched(x)
    assert bool(redone.converged.all())
    f = np.asarray(fail)
    # The same optimal bases (the primal method may order a basis's columns otherwise).
    np.testing.assert_array_equal(np.sort(np.asarray(redone.basis), 1), np.sort(np.asarray(verified.basis), 1))
    np.testing.assert_allclose(np.asarray(mu), np.asarray(mu_verified), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(mu)[~f], np.asarray(mu_verified)[~f])
    for a, b in zip(jax.tree.leaves(redone), jax.tree.leaves(verified)):  # the other lanes untouched
        np.testing.assert_array_equal(np.asarray(a)[~f], np.asarray(b)[~f])
    assert np.all(np.asarray(redone.pivots)[f] > np.asarray(verified.pivots)[f])  # the primal really ran
    for i in np.flatnonzero(f)[::9]:  # alone: a batch of two copies (a lone lane is run as two)
        alone = patched(jnp.stack([x[i], x[i]]))[1][0]
        np.testing.assert_array_equal(np.asarray(alone), np.asarray(mu)[i])


@pytest.mark.parametrize("rule", delaunay.OUT_OF_HULL)
def test_cold_queries_over_the_cube_start_from_their_orthants_corner(rule):
    """Cube-wide cold queries start from the anchors at the cube's corners: from the sites'
    anchors alone (the corners made invalid) they need several times more pivots. Also checks
    the corner index: a query at a corner's anchor point starts from a basis optimal there (that
    anchor's) and needs no pivot, whichever corner."""
    from rfvjax.delaunay import anchors

    rng = np.random.default_rng(22)
    sites, active = _padded(rng.random((12, 3)), cap=16)
    sites, active = jnp.asarray(sites, jnp.float32), jnp.asarray(active)
    x = jnp.asarray(rng.random((400, 3)), jnp.float32)

    @functools.partial(jax.jit, static_argnums=0)
    def pivots(sites_only, qs):
        ss = delaunay.build(sites, active, rule)
        an = anchors.build_anchors(ss, sites, active)
        if sites_only:
            an = an._replace(valid=an.valid & (jnp.arange(an.valid.shape[0]) < 16))
        st = anchors.solve_chunk(ss, an, qs)
        return st.pivots, st.converged, an

    with_corners, conv, an = pivots(False, x)
    without, conv_without, _ = pivots(True, x)
    assert bool(conv.all()) and bool(conv_without.all())
    assert an.points.shape == (16 + 8, 3) and bool(an.valid[16:].all())
    assert float(np.mean(without)) > 2.0 * float(np.mean(with_corners))
    at_corners, conv, _ = pivots(False, an.points[16:])
    assert bool(conv.all()) and int(np.max(at_corners)) == 0


@pytest.mark.slow
def test_above_six_dimensions_each_active_site_has_a_corner_anchor_and_cold_queries_match_scipy():
    """Above ``ALL_CORNERS_UP_TO`` dimensions the corner anchors are one per site, the corner
    behind it seen from the active sites' centroid, valid only for active sites; every anchor is
    then scored. Cube-wide cold queries must still give scipy's large-simplex memberships, and a
    query at any valid anchor's point starts from a basis optimal there (no pivot)."""
    from rfvjax.delaunay import anchors

    rng = np.random.default_rng(23)
    n, K, cap = anchors.ALL_CORNERS_UP_TO + 1, 12, 14
    raw = rng.random((K, n))
    sites, active = _padded(raw, cap=cap)
    sites[K:] = 0.9  # inactive padding: no corner of its own, whatever its coordinates
    s_j, a_j = jnp.asarray(sites, jnp.float32), jnp.asarray(active)

    @jax.jit
    def solve(qs):
        ss = delaunay.build(s_j, a_j, "large-simplex")
        an = anchors.build_anchors(ss, s_j, a_j)
        st = anchors.solve_chunk(ss, an, qs)
        return st.pivots, st.converged, an

    x = rng.random((300, n))
    _, conv, an = solve(jnp.asarray(x, jnp.float32))
    assert bool(conv.all())
    assert an.points.shape == (2 * cap, n)
    corner_bits = raw > raw.mean(0)
    want = anchors._CORNER_INSET + (1 - 2 * anchors._CORNER_INSET) * corner_bits
    np.testing.assert_allclose(np.asarray(an.points[cap:cap + K]), want, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(an.valid), np.r_[active, active])
    mu = membership(s_j, a_j, jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(mu)[:, :K], scipy_large_simplex_membership(raw, x), atol=2e-5)
    assert float(np.abs(np.asarray(mu)[:, K:]).max()) == 0.0
    at_anchors, conv, _ = solve(an.points[np.asarray(an.valid)])
    assert bool(conv.all()) and int(np.max(at_anchors)) == 0


@pytest.mark.parametrize("rule", delaunay.OUT_OF_HULL)
def test_a_dual_solve_ending_on_a_non_delaunay_simplex_is_not_converged(rule):
    """Primal feasible is not optimal. Rounding at the ratio test's tolerances can walk a long
    dual path onto a simplex that contains x but is not Delaunay's (seen from anchors with
    several virtual vertices: memberships off by 0.47, reported converged). Here a start whose
    prices are already wrong (the other diagonal of a convex quadrilateral) takes one pivot onto
    such a simplex: the solve must say so, and recover() must then give scipy's memberships."""
    from scipy.spatial import Delaunay

    sites = np.array([[0.2, 0.3], [0.8, 0.2], [0.9, 0.7], [0.3, 0.9]])  # convex, in general position
    delaunay_triangles = {frozenset(t) for t in Delaunay(sites).simplices}
    flipped = [t for t in itertools.combinations(range(4), 3) if frozenset(t) not in delaunay_triangles]
    assert len(flipped) == 2  # the other diagonal's two triangles
    s, a = _padded(sites, 6)
    ss = delaunay.build(jnp.asarray(s, jnp.float32), jnp.asarray(a), rule)
    oracle = (lambda p, q: scipy_membership(p, q)[0]) if rule == "least-virtual" else scipy_large_simplex_membership
    for start_t, query_t in (flipped, flipped[::-1]):
        x = jnp.asarray(sites[list(query_t)].mean(0), jnp.float32)  # inside the other flipped triangle
        st = delaunay.solve_dual(ss, delaunay.refactor(ss, jnp.asarray(start_t, jnp.int32), x), x)
        assert int(st.pivots) >= 1 and set(np.asarray(st.basis).tolist()) == set(query_t)
        assert bool(jnp.all(st.xB >= -1e-6))  # primal feasible: the dual simplex stops there
        assert not bool(st.converged)
        fixed = delaunay.recover(ss, st, x)
        assert bool(fixed.converged)
        mu = np.asarray(delaunay.weights(ss, fixed, x))
        np.testing.assert_allclose(mu[:4], oracle(sites, np.asarray(x, np.float64)[None])[0], atol=2e-5)


@pytest.mark.slow
@pytest.mark.parametrize("jump", [0.05, 1.0], ids=["small-steps", "far-jumps"])
def test_batched_compacted_solve_equals_per_lane_solve(jump):
    """solve_dual_batch (capped stages, gathered stragglers) == solve_dual lane by lane, for
    batches where few lanes pivot (the few-left rounds) and where most pivot a lot (all at once)."""
    rng = np.random.default_rng(4)
    B, K, n = 64, 24, 3
    with jax.enable_x64(True):
        sites = jnp.asarray(rng.random((B, K, n)))
        active = jnp.asarray(rng.random((B, K)) < 0.8)
        # The least-virtual rule: its far jumps pivot beyond every stage cap, which is what this
        # test needs (the default rule's lanes pivot less here; the solver is the same).
        ss = jax.vmap(lambda si, ac: delaunay.build(si, ac, "least-virtual"))(sites, active)
        x0 = rng.random((B, n))
        x1 = np.clip(x0 + jump * rng.uniform(-1, 1, (B, n)), 0, 1)
        st0 = jax.vmap(delaunay.solve_primal)(ss, jnp.asarray(x0))
        one = jax.jit(jax.vmap(delaunay.solve_dual))(ss, st0, jnp.asarray(x1))
        batch = jax.jit(delaunay.solve_dual_batch)(ss, st0, jnp.asarray(x1))
        assert bool(one.converged.all()) and bool(batch.converged.all())
        # Stages resume a lane's solver exactly: the same bits as the lane alone, pivots included.
        for f in delaunay.LPState._fields:
            np.testing.assert_array_equal(np.asarray(getattr(batch, f)), np.asarray(getattr(one, f)), err_msg=f)
        piv = np.asarray(one.pivots)
        # The cases really exercise the stages: some lanes pivot beyond every stage cap.
        assert piv.max() > 10 if jump == 1.0 else (0 < piv.mean() < 1.5)


_flagged_first = jax.jit(lambda f, M: delaunay.compaction.flagged_first(f, M), static_argnums=1)


@settings(max_examples=40, deadline=None)
@given(flags=hnp.arrays(bool, st.integers(1, 70)), frac=st.floats(0.0, 1.0))
def test_flagged_first_is_a_stable_argsort_of_the_flags(flags, frac):
    """The compaction rounds' gather order, from ranks and a scatter: exactly numpy's stable
    argsort of ~flags (flagged lanes in order, then the rest in order), cut to M."""
    M = max(1, int(round(frac * flags.size)))
    np.testing.assert_array_equal(np.asarray(_flagged_first(jnp.asarray(flags), M)),
                                  np.argsort(~flags, kind="stable")[:M])


def test_sized_rounds_give_each_lane_its_caps_until_done():
    """Toy lanes needing w steps each: every lane does exactly w, in as many rounds as the cap
    schedule says, whichever batch size each round picked (here 32, 16, 8, then 4 of 64 lanes)."""
    from rfvjax.delaunay.compaction import sized_rounds

    caps = (1, 2, 3, 100)
    w = np.array([0] * 40 + [1] * 12 + [3] * 6 + [6] * 3 + [40] * 2 + [7], np.int32)  # B = 64
    np.random.default_rng(0).shuffle(w)

    def run(t, idx, cap):
        left, done, rounds = t
        step = jnp.minimum(cap, left)  # a finished lane (left 0) is left as it is
        return left - step, done + step, rounds + (left > 0)

    t0 = (jnp.asarray(w), jnp.zeros_like(jnp.asarray(w)), jnp.zeros_like(jnp.asarray(w)))
    left, done, rounds = jax.jit(lambda t: sized_rounds(t, lambda t: t[0] > 0, run, caps))(t0)
    assert not np.asarray(left).any() and np.array_equal(np.asarray(done), w)
    need = np.searchsorted(np.cumsum(caps), w)  # rounds until the caps sum to w
    np.testing.assert_array_equal(np.asarray(rounds), np.where(w > 0, need + 1, 0))


@pytest.mark.parametrize("B, sizes", [(1, [1]), (2, [2]), (3, [3]), (16, [2, 4, 8, 16]), (50, [3, 6, 12, 25, 50])])
def test_sized_rounds_never_gather_a_batch_of_one(B, sizes):
    """The batch sizes the rounds compile: halvings of B down to 2 lanes, never a gathered lane
    alone (XLA compiles a batch of one differently), with the default 6 levels, which would
    reach 1 for B < 64."""
    from rfvjax.delaunay.compaction import sized_rounds

    seen = set()

    def run(t, idx, cap):
        seen.add(t.shape[0])  # at trace time: one entry per compiled batch size
        return jnp.maximum(t - cap, 0)

    sized_rounds(jnp.arange(B, dtype=jnp.int32), lambda t: t > 0, run, (1, 100))
    assert sorted(seen) == sizes


# ---------------------------------------------------------------- compilation and API
@pytest.mark.slow
def test_no_recompile_with_new_values(caplog):
    rng = np.random.default_rng(4)
    f = jax.jit(membership)
    args = lambda: (jnp.asarray(rng.random((8, 2)), jnp.float32), jnp.ones(8, bool),  # noqa: E731
                    jnp.asarray(rng.random((5, 2)), jnp.float32))
    for fn in (f, membership):  # a caller's jit, and the public function called eagerly
        fn(*args()).block_until_ready()
        with jax.log_compiles(True), caplog.at_level(logging.DEBUG):
            caplog.clear()
            fn(*args()).block_until_ready()
        assert not [r for r in caplog.records if "Compiling" in r.getMessage()]
    # The check can fail: a new shape does compile.
    with jax.log_compiles(True), caplog.at_level(logging.DEBUG):
        caplog.clear()
        membership(jnp.zeros((9, 2)), jnp.ones(9, bool), jnp.zeros((5, 2))).block_until_ready()
    assert [r for r in caplog.records if "Compiling" in r.getMessage()]


def test_bad_input_raises_clear_errors():
    s = jnp.zeros((4, 2))
    with pytest.raises(ValueError, match="active must have shape"):
        membership(s, jnp.ones(3, bool), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\)"):
        membership(s, jnp.ones(4, bool), jnp.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        membership(s, jnp.ones(4, bool), jnp.array([0.1, jnp.nan]))
    with pytest.raises(ValueError, match="NaN"):
        membership(s.at[0, 0].set(jnp.nan), jnp.ones(4, bool), jnp.zeros(2))
    with pytest.raises(ValueError, match="unit cube"):
        membership(s.at[0, 0].set(2.0), jnp.ones(4, bool), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"sites must have shape \(K, n\)"):
        membership(jnp.zeros(4), jnp.ones(4, bool), jnp.zeros(2))
    # The prepared API checks the same, and what it is handed.
    with pytest.raises(ValueError, match="active must have shape"):
        delaunay.prepare(s, jnp.ones(3, bool))
    with pytest.raises(ValueError, match="unit cube"):
        delaunay.prepare(s.at[0, 0].set(2.0), jnp.ones(4, bool))
    with pytest.raises(ValueError, match="out_of_hull"):
        delaunay.prepare(s, jnp.ones(4, bool), out_of_hull="nearest")
    with pytest.raises(TypeError, match="rfvjax.delaunay.prepare"):
        delaunay.query((s, jnp.ones(4, bool)), jnp.zeros(2))


@pytest.mark.slow
def test_outside_hull_is_continuous_partition():
    sites = jnp.array([[0.4, 0.4], [0.6, 0.4], [0.5, 0.6], [0.5, 0.45]])
    t = jnp.linspace(0, 1, 400)[:, None]
    path = (1 - t) * jnp.array([0.0, 0.0]) + t * jnp.array([1.0, 1.0])
    mu = np.asarray(membership(sites, jnp.ones(4, bool), path))
    _check_partition(mu)
    assert np.abs(np.diff(mu, axis=0)).max() < 0.1  # steep near the hull's corners, never a jump
    assert delaunay.Info._fields == ("converged", "pivots")


@pytest.mark.slow
@pytest.mark.parametrize("x64", [True, False], ids=["float64", "float32"])
def test_batched_queries_equal_queries_one_at_a_time_bit_for_bit(x64):
    """A query's memberships do not depend on the batch it is solved in: the same bits alone, in
    a batch (with compacted pivot rounds) and under a vmap of single queries."""
    rng = np.random.default_rng(5)
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        sites, active = _padded(rng.random((24, 4)))
        sites, active = jnp.asarray(sites, dt), jnp.asarray(active)
        # Inside the hull, outside it, and on faces of the cube (clipped inputs).
        x = np.concatenate([_inside_queries(rng, np.asarray(sites[:24]), 40), rng.random((40, 4)),
                            np.clip(rng.uniform(-0.3, 1.3, (40, 4)), 0, 1)])
        x = jnp.asarray(x, dt)
        mu, info = _info(sites, active, x)
        assert bool(info.converged.all()) and int(info.pivots.max()) > 5  # compaction rounds really ran
        one = np.stack([np.asarray(_info(sites, active, x[i])[0]) for i in range(0, 120, 7)])
        np.testing.assert_array_equal(one, np.asarray(mu)[::7])
        per_query = jax.jit(jax.vmap(lambda q: membership(sites, active, q)))(x)
        np.testing.assert_array_equal(np.asarray(per_query), np.asarray(mu))
        np.testing.assert_array_equal(np.asarray(_info(sites, active, x[::-1])[0]), np.asarray(mu)[::-1])


def _control_flow(jaxpr) -> dict:
    """How many ``while`` loops and ``cond`` branches a jaxpr holds, through every sub-jaxpr."""
    count = {"while": 0, "cond": 0}
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in count:
            count[eqn.primitive.name] += 1
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            for k, v in _control_flow(sub).items():
                count[k] += v
    return count


def _vmap_case():
    rng = np.random.default_rng(11)
    sites, active = _padded(rng.random((10, 3)), cap=12)
    sites, active = jnp.asarray(sites, jnp.float32), jnp.asarray(active)
    x = jnp.asarray(rng.random((40, 3)), jnp.float32)
    rb = delaunay.prepare(sites, active, capacity=0)  # the LP search (the walk's: test_triangulation)
    return rng, x, lambda q: delaunay.query(rb, q, chunk=16)


def test_vmap_over_single_queries_traces_to_the_batched_search():
    """``jax.vmap`` of a one-query call traces to the batched search, not to a lane-by-lane
    batching of its loops and branches (5-10x slower): the same loops and branches as the
    batched call. Batched naively, every cond on a per-lane flag would become a select that
    runs both sides."""
    _, x, one = _vmap_case()
    batched = _control_flow(jax.make_jaxpr(one)(x).jaxpr)
    assert _control_flow(jax.make_jaxpr(jax.vmap(one))(x).jaxpr) == batched and batched["cond"] > 0


@_SLOW
def test_vmap_over_single_queries_gives_the_batched_bits_and_gradients():
    """What the vmap rule returns: the batched call's bits, gradients through the readout equal
    to lone ones, and a population of rule bases with a query each under one vmap."""
    rng, x, one = _vmap_case()
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(one))(x)), np.asarray(one(x)))
    c = jnp.asarray(rng.normal(size=12), jnp.float32)
    grad = jax.grad(lambda q: jnp.dot(c, one(q)))
    g = jax.jit(jax.vmap(grad))(x[:3])
    lone = jax.jit(grad)
    for i in range(3):
        np.testing.assert_array_equal(np.asarray(g[i]), np.asarray(lone(x[i])))
    assert np.abs(np.asarray(g)).max() > 0
    pop = jnp.asarray(rng.random((3, 12, 3)), jnp.float32)
    act = jnp.asarray(np.arange(12) < np.array([[5], [9], [12]]))
    rbs = jax.vmap(lambda s, a: delaunay.prepare(s, a, capacity=0))(pop, act)
    mus = jax.vmap(lambda r, q: delaunay.query(r, q, chunk=16))(rbs, x[:3])
    for p in range(3):
        np.testing.assert_array_equal(np.asarray(mus[p]), np.asarray(membership(pop[p], act[p], x[p])))


@pytest.mark.slow
def test_prepared_queries_equal_membership_bit_for_bit():
    """prepare once without a triangulation (capacity=0), query many times: membership's bits,
    for batches (chunked too), a lone query and a population of rule bases under vmap; with
    one (the default), the same to rounding."""
    rng = np.random.default_rng(7)
    sites, active = _padded(rng.random((12, 3)), cap=16)
    sites, active = jnp.asarray(sites, jnp.float32), jnp.asarray(active)
    x = jnp.asarray(np.concatenate([rng.random((30, 3)), _inside_queries(rng, np.asarray(sites[:12]), 30)]),
                    jnp.float32)
    rb = delaunay.prepare(sites, active, capacity=0)
    mu = np.asarray(membership(sites, active, x, chunk=16))  # 60 queries in chunks of 16: lax.map
    np.testing.assert_array_equal(np.asarray(delaunay.query(rb, x, chunk=16)), mu)
    np.testing.assert_array_equal(np.asarray(delaunay.query(rb, x[5])), mu[5])  # a lone query
    got, info = delaunay.query_info(rb, x.reshape(6, 10, 3), chunk=16)
    assert got.shape == (6, 10, 16) and info.converged.shape == (6, 10) and bool(info.converged.all())
    np.testing.assert_array_equal(np.asarray(got).reshape(60, 16), mu)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 3\)"):
        delaunay.query(rb, jnp.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        delaunay.query(rb, jnp.array([0.1, jnp.nan, 0.2]))
    # A population of rule bases, prepared and queried under vmap.
    pop = jnp.asarray(rng.random((3, 16, 3)), jnp.float32)
    act = jnp.asarray(np.arange(16) < np.array([[5], [9], [16]]))
    rbs = jax.vmap(lambda s, a: delaunay.prepare(s, a, capacity=0))(pop, act)
    with pytest.raises(ValueError, match="vmap"):
        delaunay.query(rbs, x)
    mus = jax.vmap(lambda r: delaunay.query(r, x, chunk=16))(rbs)
    for p in range(3):
        np.testing.assert_array_equal(np.asarray(mus[p]), np.asarray(membership(pop[p], act[p], x, chunk=16)))
    assert np.all(np.asarray(mus)[~np.broadcast_to(np.asarray(act)[:, None], mus.shape)] == 0)
    # With the triangulation: the same simplices, memberships to rounding, under vmap too.
    np.testing.assert_allclose(np.asarray(delaunay.query(delaunay.prepare(sites, active), x)), mu, atol=1e-5)
    walked = jax.vmap(lambda r: delaunay.query(r, x, chunk=16))(jax.vmap(delaunay.prepare)(pop, act))
    np.testing.assert_allclose(np.asarray(walked), np.asarray(mus), atol=1e-5)
    for p in range(3):  # each rule base's walks, batched with the others', are its own alone
        alone = delaunay.query(delaunay.prepare(pop[p], act[p]), x, chunk=16)
        np.testing.assert_array_equal(np.asarray(walked[p]), np.asarray(alone))


WARM_NAN_CASE = Path(__file__).parent / "data" / "warm_nan_case.npz"
_WARM_NAN_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
from rfvjax import delaunay
from rfvjax.delaunay import api, membership, membership_trajectory, tracking
# The case was recorded when large-simplex site sets carried their all-zero virtual cost level;
# without rfvjax's XLA flags that level changes how XLA fuses (and rounds) the pivots, so it is
# put back here, where the solvers give the same bits with or without it under the flags.
three = lambda ss: ss._replace(C=jnp.concatenate([jnp.zeros_like(ss.C[:1]), ss.C]))  # noqa: E731
_build = api.build
api.build = lambda *a: three(_build(*a))
d = np.load(sys.argv[1])
sites, active, xs = (jnp.asarray(d[k]) for k in ("sites", "active", "xs"))
cold = np.asarray(membership(sites, active, xs))
warm, info = membership_trajectory(sites, active, xs)
tracking.recover = lambda ss, st, x, start=None: st  # the solver as it was: no second chance


@jax.jit
def raw(sites, active, xs):
    ss = three(delaunay.build(sites, active, delaunay.DEFAULT_OUT_OF_HULL))
    mu, _, info = tracking.track(ss, delaunay.solve_primal(ss, xs[0]), xs)
    return mu, info.converged


mu, conv = raw(sites, active, xs)
print(json.dumps({"diff": float(np.abs(np.asarray(warm) - cold).max()), "converged": bool(np.all(info.converged)),
                  "raw_finite": bool(np.isfinite(np.asarray(mu[-1])).all()), "raw_converged": bool(conv[-1])}))
"""


@pytest.mark.slow
def test_a_warm_solve_that_fails_is_redone_cold():
    """An evolved Khepera controller (19 sites in 6-D) and 7 noisy closed-loop inputs on which,
    without rfvjax's XLA flags, a float32 dual pivot passes through a nearly singular basis: the
    warm solve ends unconverged with NaN weights. recover() redoes it cold, so warm == cold.
    (It runs in a process of its own: this suite's XLA flags round the case differently.)"""
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", _WARM_NAN_SCRIPT, str(WARM_NAN_CASE)], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert not got["raw_finite"] and not got["raw_converged"]  # the case really needs the fallback
    assert got["converged"] and got["diff"] < 2e-5
