"""Membership throughput: rfvjax (jitted JAX) vs the SciPy path, side by side in one run.

(a) cold: 10,000 queries of one site set (K=32, n=6), inside its hull, under the least-virtual rule
(scipy's Delaunay(sites) is its oracle);
(b) warm: 50 site sets x 2,000 sequential queries along a smooth random trajectory each;
(c) prepared: the site set of (a) made ready once (``delaunay.prepare``; scipy: its Delaunay
build), then the queries of (a) (``delaunay.query``; scipy: find_simplex + barycentric
coordinates on the prebuilt triangulation), timed apart.
SciPy path: Delaunay build per site set + find_simplex + barycentric coordinates in NumPy.
Compile time is reported apart; times are medians of repeats. Appends the table to
benchmarks/RESULTS.md unless --no-record.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.delaunay import membership, membership_trajectory, prepare, query
from rfvjax.testing import scipy_membership, scipy_query

try:  # run as a script or as a module
    from benchmarks._record import report, table
except ImportError:  # pragma: no cover
    from _record import report, table


def smooth_trajectories(rng, sites: np.ndarray, T: int) -> np.ndarray:
    """Random smooth paths inside the hull: slowly varying convex weights over the sites."""
    P, K, _ = sites.shape
    knots = rng.dirichlet(np.ones(K), size=(P, T // 100 + 2))  # (P, knots, K)
    t = np.linspace(0, knots.shape[1] - 1, T)
    i = np.floor(t).astype(int).clip(max=knots.shape[1] - 2)
    f = (t - i)[None, :, None]
    w = (1 - f) * knots[:, i] + f * knots[:, i + 1]  # (P, T, K), convex weights
    return np.einsum("ptk,pkn->ptn", w, sites)


def _time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def run(K=32, n=6, Q=10_000, P=50, T=2_000, repeats=5, seed=0):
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

    prep = functools.partial(prepare, out_of_hull="least-virtual")
    t0 = time.perf_counter()
    rb = jax.block_until_ready(prep(s_j, a_j))
    jax.block_until_ready(query(rb, x_j))
    prep_compile = time.perf_counter() - t0
    t_prep = _time(lambda: prep(s_j, a_j), repeats)
    t_prep_sp = _time(lambda: Delaunay(sites), repeats)
    t_query = _time(lambda: query(rb, x_j), repeats)
    tri = Delaunay(sites)
    t_query_sp = _time(lambda: scipy_query(tri, xq), repeats)
    err_q = float(np.nanmax(np.abs(np.asarray(query(rb, x_j)) - scipy_query(tri, xq)[0])))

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

    t_warm_sp = _time(warm_sp, max(1, repeats // 2))
    pivots = float(np.mean(np.asarray(info.pivots)))
    rows = [
        ["(a) cold, 1 site set", f"{Q:,} queries", f"{Q / t_cold:,.0f}", f"{Q / t_cold_sp:,.0f}",
         f"{t_cold_sp / t_cold:.2f}x", f"{cold_compile:.1f}", f"max |err| {err:.1e}"],
        ["(b) warm rollouts", f"{P} sets x {T:,} steps", f"{P * T / t_warm:,.0f}", f"{P * T / t_warm_sp:,.0f}",
         f"{t_warm_sp / t_warm:.2f}x", f"{warm_compile:.1f}", f"{pivots:.2f} pivots/step"],
        ["(c) prepared: preparation", "1 site set", f"{t_prep * 1e3:.1f} ms", f"{t_prep_sp * 1e3:.1f} ms",
         f"{t_prep_sp / t_prep:.2f}x", f"{prep_compile:.1f}", "times, not rates; compile covers (c)"],
        ["(c) prepared: queries", f"{Q:,} queries", f"{Q / t_query:,.0f}", f"{Q / t_query_sp:,.0f}",
         f"{t_query_sp / t_query:.2f}x", "", f"max |err| {err_q:.1e}"],
    ]
    header = ["case", "size", "rfvjax memberships/s", "scipy memberships/s", "speed-up", "compile s", "note"]
    return header, rows, dict(K=K, n=n, dtype="float32", repeats=repeats)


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
