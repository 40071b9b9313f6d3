"""Membership throughput: rfvjax (jitted JAX) vs the SciPy path, side by side in one run.

(a) cold: 10,000 queries of one site set (K=32, n=6), inside its hull, under the least-virtual rule
(scipy's Delaunay(sites) is its oracle);
(b) warm: 50 site sets x 2,000 sequential queries along a smooth random trajectory each;
(c) prepared: the site set of (a) made ready once (``delaunay.prepare``: the LP data and the
whole triangulation with its adjacency; scipy: its Delaunay build), then the queries of (a)
(``delaunay.query``, walking that triangulation; scipy: find_simplex + barycentric coordinates
on the prebuilt triangulation), timed apart; (c0) the same queries prepared without a
triangulation (``capacity=0``: every query an LP solve, as before); (c') vmap over one-query
``query`` calls;
(a') the queries of (a) as ``jax.vmap`` over one-query calls, against scipy's cold figure;
(d) cube-wide: queries uniform over the unit cube under the default "large-simplex" rule,
against scipy's Delaunay of the sites plus the large simplex's vertices (the paper's "very
large triangle", renormalised: the same rule, so the error column is a check);
(d') the queries of (d) on a prepared rule base, against scipy's prebuilt triangulation of the
sites with the large simplex's vertices (find_simplex + barycentric + renormalising);
(e) how the cold batch of (a) scales: n = 2 and n = 3 (the plant) at K = 32, and K = 64 at n = 6;
(e') the same for prepared queries (preparation times in the note).
SciPy path: Delaunay build per site set + find_simplex + barycentric coordinates in NumPy.
Runs under rfvjax.xla.configure() (RFVJAX_XLA_DEFAULTS=1: jax's defaults). Compile time is
reported apart; times are medians of repeats. Appends the table to benchmarks/RESULTS.md unless
--no-record.
"""

from __future__ import annotations

try:  # run as a module or as a script from benchmarks/ (neither imports jax: no backend yet)
    from benchmarks._record import configure_xla, report, table
except ImportError:  # pragma: no cover
    from _record import configure_xla, report, table

# The commands' settings (rfvjax.xla.configure(), which the README tells library users to call
# first), as in bench_plant and bench_khepera; RFVJAX_XLA_DEFAULTS=1 measures jax's defaults. It
# matters here: without the determinism flags rfvjax's fixed-order products are formed whole
# (benchmarks/RESULTS.md, 2026-12-24: prepared queries 1.1-3x slower, compiles ~1.3x longer).
configure_xla()

from rfvjax import xla  # noqa: E402

import argparse  # noqa: E402
import functools  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfvjax.delaunay import membership, membership_trajectory, prepare, query, query_info  # noqa: E402
from rfvjax.testing import scipy_large_simplex_membership, scipy_membership, scipy_query  # noqa: E402



def smooth_trajectories(rng, sites: np.ndarray, T: int) -> np.ndarray:
    """Random smooth paths inside the hull: slowly varying convex weights over the sites."""
    P, K, _ = sites.shape
    knots = rng.dirichlet(np.ones(K), size=(P, T // 100 + 2))  # (P, knots, K)
    t = np.linspace(0, knots.shape[1] - 1, T)
    i = np.floor(t).astype(int).clip(max=knots.shape[1] - 2)
    f = (t - i)[None, :, None]
    w = (1 - f) * knots[:, i] + f * knots[:, i + 1]  # (P, T, K), convex weights
    return np.einsum("ptk,pkn->ptn", w, sites)


def _time(fn, repeats, warmup=3):
    # Untimed calls first: the first few calls after a compile run 2-3x slower (24, 14, 13 ms,
    # then ~7.5 ms for 10,000 prepared queries), and a median of 5 would still hold them.
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _compiled(fn, *args):
    """``fn`` called once (compiling it) and the seconds that took."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def _large_simplex(n, margin=2.0):
    # The bounding simplex of rfvjax.testing.scipy_large_simplex_membership, restated.
    side = n * (1.0 + margin) + margin
    v0 = -margin * np.ones(n)
    return np.vstack([v0, v0 + side * np.eye(n)])


def _scipy_large_simplex_query(tri, K, x):
    """scipy_large_simplex_membership on a prebuilt triangulation of the sites and vertices."""
    n = x.shape[1]
    s = tri.find_simplex(x)
    T = tri.transform[s]
    b = np.einsum("qij,qj->qi", T[:, :n, :], x - T[:, n, :])
    full = np.zeros((len(x), tri.points.shape[0]))
    np.put_along_axis(full, tri.simplices[s], np.c_[b, 1.0 - b.sum(1)], 1)
    mu = np.maximum(full[:, :K], 0.0)
    return mu / mu.sum(1, keepdims=True)


def _prepared(sites, xq, repeats):
    """In-hull queries ``xq`` on a prepared rule base (least-virtual rule) and on scipy's prebuilt
    Delaunay(sites): preparation and queries timed apart, compile time apart."""
    from scipy.spatial import Delaunay

    s_j, a_j, x_j = jnp.asarray(sites, jnp.float32), jnp.ones(len(sites), bool), jnp.asarray(xq, jnp.float32)
    prep = functools.partial(prepare, out_of_hull="least-virtual")
    t0 = time.perf_counter()
    rb = jax.block_until_ready(prep(s_j, a_j))
    jax.block_until_ready(query(rb, x_j))
    r = dict(rb=rb, compile=time.perf_counter() - t0)
    r["prep"] = _time(lambda: prep(s_j, a_j), repeats)
    r["prep_sp"] = _time(lambda: Delaunay(sites), repeats)
    r["query"] = _time(lambda: query(rb, x_j), repeats)
    tri = Delaunay(sites)
    r["query_sp"] = _time(lambda: scipy_query(tri, xq), repeats)
    r["err"] = float(np.nanmax(np.abs(np.asarray(query(rb, x_j)) - scipy_query(tri, xq)[0])))
    r["steps"] = float(np.mean(np.asarray(query_info(rb, x_j)[1].pivots)))
    r["cells"] = "LP only: over capacity" if rb.tri is None else f"{int(rb.tri.count):,} cells"
    return r


def _prepared_row(name, rng, K, n, Q, repeats):
    """(c)'s prepared queries for another K and n, scipy in the same run."""
    sites = rng.random((K, n))
    r = _prepared(sites, rng.dirichlet(np.ones(K) * 0.5, Q) @ sites, repeats)
    return [name, f"{Q:,} queries", f"{Q / r['query']:,.0f}", f"{Q / r['query_sp']:,.0f}",
            f"{r['query_sp'] / r['query']:.2f}x", f"{r['compile']:.1f}",
            f"max |err| {r['err']:.1e}; preparation {r['prep'] * 1e3:.1f} ms (scipy {r['prep_sp'] * 1e3:.1f} ms); "
            f"{r['steps']:.2f} walk steps/query; {r['cells']}"]


def _cold_row(name, rng, K, n, Q, repeats):
    """(a)'s cold batch for another K and n, scipy in the same run."""
    sites = rng.random((K, n))
    xq = rng.dirichlet(np.ones(K) * 0.5, Q) @ sites
    s_j, a_j, x_j = jnp.asarray(sites, jnp.float32), jnp.ones(K, bool), jnp.asarray(xq, jnp.float32)
    cold = jax.jit(functools.partial(membership, out_of_hull="least-virtual"))
    compile_s = _compiled(cold, s_j, a_j, x_j)
    t = _time(lambda: cold(s_j, a_j, x_j), repeats)
    t_sp = _time(lambda: scipy_membership(sites, xq), repeats)
    err = float(np.nanmax(np.abs(np.asarray(cold(s_j, a_j, x_j)) - scipy_membership(sites, xq))))
    return [name, f"{Q:,} queries", f"{Q / t:,.0f}", f"{Q / t_sp:,.0f}", f"{t_sp / t:.2f}x", f"{compile_s:.1f}",
            f"max |err| {err:.1e}"]


def run(K=32, n=6, Q=10_000, P=50, T=2_000, repeats=5, seed=0, scales=((32, 2), (32, 3), (64, 6))):
    rng = np.random.default_rng(seed)
    sites = rng.random((K, n))
    xq = rng.dirichlet(np.ones(K) * 0.5, Q) @ sites
    dtype = jnp.float32
    s_j, a_j, x_j = jnp.asarray(sites, dtype), jnp.ones(K, bool), jnp.asarray(xq, dtype)

    # The least-virtual rule: scipy's Delaunay(sites) is its oracle, so the error column means something.
    cold = jax.jit(functools.partial(membership, out_of_hull="least-virtual"))
    t0 = time.perf_counter()
    jax.block_until_ready(cold(s_j, a_j, x_j))
    cold_compile = time.perf_counter() - t0
    t_cold = _time(lambda: cold(s_j, a_j, x_j), repeats)
    t_cold_sp = _time(lambda: scipy_membership(sites, xq), repeats)
    err = float(np.nanmax(np.abs(np.asarray(cold(s_j, a_j, x_j)) - scipy_membership(sites, xq))))

    # (c) Prepared once, queried many times; both sides timed apart.
    from scipy.spatial import Delaunay

    c = _prepared(sites, xq, repeats)
    rb, prep_compile, t_prep, t_prep_sp = c["rb"], c["compile"], c["prep"], c["prep_sp"]
    t_query, t_query_sp, err_q, steps_q = c["query"], c["query_sp"], c["err"], c["steps"]
    rb0 = prepare(s_j, a_j, out_of_hull="least-virtual", capacity=0)
    lp_compile = _compiled(lambda: query(rb0, x_j))
    t_query_lp = _time(lambda: query(rb0, x_j), repeats)
    walk_one = jax.jit(jax.vmap(lambda q: query(rb, q)))
    walk_one_compile = _compiled(walk_one, x_j)
    t_walk_one = _time(lambda: walk_one(x_j), repeats)

    # (a') What a JAX user writes first: vmap over one-query calls.
    per_query = jax.jit(jax.vmap(lambda q: membership(s_j, a_j, q, out_of_hull="least-virtual")))
    vmap_compile = _compiled(per_query, x_j)
    t_vmap = _time(lambda: per_query(x_j), repeats)
    err_v = float(np.nanmax(np.abs(np.asarray(per_query(x_j)) - scipy_membership(sites, xq))))

    # (d) Cube-wide queries under the default rule; scipy with the large simplex's vertices.
    xu = rng.random((Q, n))
    xu_j = jnp.asarray(xu, dtype)
    wide = jax.jit(membership)
    wide_compile = _compiled(wide, s_j, a_j, xu_j)
    t_wide = _time(lambda: wide(s_j, a_j, xu_j), repeats)
    t_wide_sp = _time(lambda: scipy_large_simplex_membership(sites, xu), repeats)
    err_w = float(np.nanmax(np.abs(np.asarray(wide(s_j, a_j, xu_j)) - scipy_large_simplex_membership(sites, xu))))
    # (d') The same queries on a prepared rule base; scipy's large-simplex triangulation prebuilt.
    t0 = time.perf_counter()
    rbw = jax.block_until_ready(prepare(s_j, a_j))
    jax.block_until_ready(query(rbw, xu_j))
    wide_prep_compile = time.perf_counter() - t0
    t_wide_prep = _time(lambda: prepare(s_j, a_j), repeats)
    big = np.vstack([sites, _large_simplex(n)])
    t_wide_prep_sp = _time(lambda: Delaunay(big), repeats)
    t_wide_q = _time(lambda: query(rbw, xu_j), repeats)
    tri_big = Delaunay(big)
    t_wide_q_sp = _time(lambda: _scipy_large_simplex_query(tri_big, K, xu), repeats)
    err_wq = float(np.nanmax(np.abs(np.asarray(query(rbw, xu_j)) - _scipy_large_simplex_query(tri_big, K, xu))))
    steps_w = float(np.mean(np.asarray(query_info(rbw, xu_j)[1].pivots)))

    pop = rng.random((P, K, n))
    xs = smooth_trajectories(rng, pop, T)
    p_j, xs_j = jnp.asarray(pop, dtype), jnp.asarray(xs, dtype)
    act = jnp.ones((P, K), bool)
    warm = jax.jit(jax.vmap(lambda s, a, x: membership_trajectory(s, a, x, out_of_hull="least-virtual")))
    t0 = time.perf_counter()
    mu_w, info = jax.block_until_ready(warm(p_j, act, xs_j))
    warm_compile = time.perf_counter() - t0
    t_warm = _time(lambda: warm(p_j, act, xs_j), repeats)

    def warm_sp():
        return [scipy_membership(pop[p], xs[p]) for p in range(P)]

    t_warm_sp = _time(warm_sp, max(1, repeats // 2), warmup=0)  # a Python loop of ~1 s: nothing to warm
    pivots = float(np.mean(np.asarray(info.pivots)))
    rows = [
        ["(a) cold, 1 site set", f"{Q:,} queries", f"{Q / t_cold:,.0f}", f"{Q / t_cold_sp:,.0f}",
         f"{t_cold_sp / t_cold:.2f}x", f"{cold_compile:.1f}", f"max |err| {err:.1e}"],
        ["(b) warm rollouts", f"{P} sets x {T:,} steps", f"{P * T / t_warm:,.0f}", f"{P * T / t_warm_sp:,.0f}",
         f"{t_warm_sp / t_warm:.2f}x", f"{warm_compile:.1f}", f"{pivots:.2f} pivots/step"],
        ["(c) prepared: preparation", "1 site set", f"{t_prep * 1e3:.1f} ms", f"{t_prep_sp * 1e3:.1f} ms",
         f"{t_prep_sp / t_prep:.2f}x", f"{prep_compile:.1f}", "times, not rates; compile covers (c)"],
        ["(c) prepared: queries", f"{Q:,} queries", f"{Q / t_query:,.0f}", f"{Q / t_query_sp:,.0f}",
         f"{t_query_sp / t_query:.2f}x", "", f"max |err| {err_q:.1e}; {steps_q:.2f} walk steps/query; "
         f"{c['cells']}"],
        ["(c0) prepared without triangulation: queries", f"{Q:,} queries", f"{Q / t_query_lp:,.0f}",
         f"{Q / t_query_sp:,.0f}", f"{t_query_sp / t_query_lp:.2f}x", f"{lp_compile:.1f}", "every query an LP solve"],
        ["(c') prepared, vmap over single queries", f"{Q:,} queries", f"{Q / t_walk_one:,.0f}",
         f"{Q / t_query_sp:,.0f}", f"{t_query_sp / t_walk_one:.2f}x", f"{walk_one_compile:.1f}", "scipy as in (c)"],
        ["(a') cold, vmap over single queries", f"{Q:,} queries", f"{Q / t_vmap:,.0f}", f"{Q / t_cold_sp:,.0f}",
         f"{t_cold_sp / t_vmap:.2f}x", f"{vmap_compile:.1f}", f"max |err| {err_v:.1e}; scipy as in (a)"],
        ["(d) cube-wide, large-simplex rule", f"{Q:,} queries", f"{Q / t_wide:,.0f}", f"{Q / t_wide_sp:,.0f}",
         f"{t_wide_sp / t_wide:.2f}x", f"{wide_compile:.1f}", f"max |diff| {err_w:.1e}"],
        ["(d') cube-wide, prepared: preparation", "1 site set", f"{t_wide_prep * 1e3:.1f} ms",
         f"{t_wide_prep_sp * 1e3:.1f} ms", f"{t_wide_prep_sp / t_wide_prep:.2f}x", f"{wide_prep_compile:.1f}",
         "times, not rates; compile covers (d')"],
        ["(d') cube-wide, prepared: queries", f"{Q:,} queries", f"{Q / t_wide_q:,.0f}", f"{Q / t_wide_q_sp:,.0f}",
         f"{t_wide_q_sp / t_wide_q:.2f}x", "", f"max |diff| {err_wq:.1e}; {steps_w:.2f} walk steps/query; "
         f"{int(rbw.tri.count):,} cells"],
    ]
    rows += [_cold_row(f"(e) cold, K={k} n={d}", rng, k, d, Q, repeats) for k, d in scales]
    rows += [_prepared_row(f"(e') prepared, K={k} n={d}", rng, k, d, Q, repeats) for k, d in scales]
    header = ["case", "size", "rfvjax memberships/s", "scipy memberships/s", "speed-up", "compile s", "note"]
    settings = "rfvjax.xla.configure()" if xla.is_deterministic() else "jax defaults"
    return header, rows, dict(K=K, n=n, dtype="float32", repeats=repeats, xla=settings)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--population", type=int, default=50)
    ap.add_argument("--steps", type=int, default=2_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-record", action="store_true", help="print only; do not append to RESULTS.md")
    args = ap.parse_args(argv)
    header, rows, meta = run(Q=args.queries, P=args.population, T=args.steps, repeats=args.repeats)
    report("Membership throughput (`benchmarks/bench_membership.py`)", table(header, rows), meta,
           save=not args.no_record)


if __name__ == "__main__":
    main()
