"""A site set's whole triangulation, discovered once and cached, and point location by walking it.

Why. A cold query's dual simplex prices every column at every pivot, and a pivot costs ~0.7 us
per lane on XLA:CPU; scipy answers a prepared query with a walk across its triangulation's
facets. The optimal bases of the lifted programme (:mod:`~rfvjax.delaunay.lp`), over every query
of the bounding simplex, are the cells of one regular triangulation: the sites' Delaunay
triangulation (with the bounding vertices, or its least-virtual extension outside the hull), tie
broken by the same symbolic perturbation. A dual pivot that drops row r of an optimal basis and
enters the ratio test's column is the step into the cell across the facet opposite row r. So:

* :func:`discover` finds every cell by that pivot, breadth first from one solved cell, and keeps
  each cell's basis, its exact inverse (fresh, not updated) and its neighbour across each facet,
  in tables of a fixed capacity (shapes never depend on the site set);
* :func:`locate` walks from the cell of the query's grid box: ``lam = Binv b``; if some weight
  is below the feasibility tolerance, step across the facet of the most negative one (the dual
  simplex's own choice of row, so the walk is the dual simplex with its pricing looked up). A
  walk on a regular triangulation that steps towards a violated facet ends (the dual objective
  rises at every step), and the cell it ends in is primal and dual feasible by the solver's own
  tests: the same simplex as the LP's (at a facet, within tolerance, either side).

What it changes: the simplex is the LP's; the weights come from the cell's fresh inverse instead
of the one the pivots updated, so they agree with :func:`~rfvjax.delaunay.membership`'s to
rounding (~1e-6 in float32), not bit for bit. A triangulation that outgrows its capacity (or
meets a hash collision) is marked incomplete, and a walk that fails for any reason (no known
neighbour, step cap) reports it: its query is solved by the LP instead
(:mod:`~rfvjax.delaunay.api`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.delaunay.basis import dual_feasible, is_basic, lex_argmin, lex_clamp, refactor
from rfvjax.delaunay.compaction import sized_rounds
from rfvjax.delaunay.lp import SiteSet, rhs, tolerances
from rfvjax.delaunay.simplex import solve_primal
from rfvjax.ordered import matmul, matvec

__all__ = ["Triangulation", "default_capacity", "discover", "locate", "MAX_WALK"]

# Steps of one walk before it gives up (its query then goes to the LP).
MAX_WALK = 256
# A batch's walks: steps every walk gets, then more steps per round for the unfinished ones.
WALK_FIRST_CAP = 3
WALK_CAPS = (3, 6)
# Cells of the start grid: g^n <= this, g boxes per axis.
_GRID_CELLS = 4096
# Cells expanded together by one round of discovery.
_ROUND = 128
# Cells per column (site or bounding vertex) measured for random sites with the bounding
# simplex (scipy, K = 64; fewer at smaller K), by dimension; the default capacity doubles it.
_CELLS_PER_POINT = {1: 1, 2: 2, 3: 6, 4: 18, 5: 60, 6: 190, 7: 610, 8: 1900}
_NO_CELL = -1  # neighbour not (yet) known
_BOUNDARY = -2  # facet on the bounding simplex's boundary: nothing beyond
_MAX_HASH = np.uint32(2**32 - 1)  # empty table rows sort last


class Triangulation(NamedTuple):
    """Every optimal basis of one site set and their adjacency, in fixed-capacity tables."""

    basis: jax.Array  # (S, n+1) int32 columns of each cell
    Binv: jax.Array  # (S, n+1, n+1) its inverse, computed fresh
    nbr: jax.Array  # (S, n+1) int32 cell across the facet opposite each row
    optimal: jax.Array  # (S,) bool its exact prices pass the solver's dual feasibility test
    count: jax.Array  # () int32 cells found
    complete: jax.Array  # () bool every cell and facet found within capacity
    grid: jax.Array  # (g^n,) int32 a cell holding each grid box's centre


def default_capacity(K: int, n: int) -> int:
    """Table rows for K sites in n dimensions: twice the cells measured for random sites, as a
    power of two (clustered sites make more cells; an overflow only costs speed)."""
    per = _CELLS_PER_POINT.get(n, 1900 * 3 ** (n - 8))
    return int(min(2**18, 2 ** int(np.ceil(np.log2(max(16, 2 * per * (K + n + 1)))))))


def _grid_size(n: int) -> int:
    return max(1, int(np.floor(_GRID_CELLS ** (1.0 / n) + 1e-9)))


def _hash_table(N: int) -> np.ndarray:
    # A fixed random word per column; a cell's hash is their wrapping sum (order-free).
    return np.random.default_rng(20051).integers(0, 2**32, size=N, dtype=np.uint64).astype(np.uint32)


def _neighbours(ss: SiteSet, basis, Binv, D):
    """The cell across each facet of cell ``basis`` (exact prices ``D``): (n+1, n+1) bases and
    (n+1,) found flags."""
    N = ss.A.shape[1]
    m = basis.shape[0]
    _, piv_tol, tols = tolerances(ss.A.dtype, ss.C.shape[0])
    T = matmul(Binv, ss.A)
    D = lex_clamp(D, tols)
    free = ss.allowed & ~is_basic(basis, N)

    def across(r):
        alpha = T[r]
        elig = free & (alpha < -piv_tol)
        q = lex_argmin(D / jnp.where(elig, -alpha, 1.0), elig, tols, jnp.zeros((), bool))
        return jnp.where(jnp.arange(m) == r, q, basis).astype(jnp.int32), jnp.any(elig)

    return jax.vmap(across)(jnp.arange(m))


def discover(ss: SiteSet, capacity: int) -> Triangulation:
    """Every cell of the site set's triangulation, breadth first from the cell of the cube's
    centre, ``_ROUND`` cells expanded per round; then the start grid."""
    m, N = ss.A.shape
    n = m - 1
    S = capacity
    R = min(_ROUND, S)
    prefixes = sorted({min(S, 2**k) for k in range(9, max(10, int(np.ceil(np.log2(S))) + 1))})
    H = jnp.asarray(_hash_table(N))
    dtype = ss.A.dtype
    centre = jnp.full((n,), 0.5, dtype)
    seed = solve_primal(ss, centre)
    seed_basis = seed.basis.astype(jnp.int32)

    def key(bs):
        return jnp.sum(H[bs], axis=-1, dtype=jnp.uint32), jnp.sort(bs, axis=-1)

    h0, k0 = key(seed_basis)
    tols = tolerances(dtype, ss.C.shape[0])[2]

    tab = dict(
        basis=jnp.zeros((S, m), jnp.int32).at[0].set(seed_basis),
        Binv=jnp.zeros((S, m, m), dtype),
        nbr=jnp.full((S, m), _NO_CELL, jnp.int32),
        optimal=jnp.zeros((S,), bool),
        hash=jnp.full((S,), _MAX_HASH, jnp.uint32).at[0].set(h0),
        sorted=jnp.full((S, m), -1, jnp.int32).at[0].set(k0),
    )
    carry0 = (tab, jnp.ones((), jnp.int32), jnp.zeros((), jnp.int32), seed.converged)

    def cond(c):
        _, count, head, ok = c
        return ok & (head < count)

    def body(c):
        tab, count, head, ok = c
        rows = head + jnp.arange(R, dtype=jnp.int32)
        live = rows < count
        rows_c = jnp.minimum(rows, S - 1)
        # A cell's inverse and dual test are computed when it is expanded (once), not when it
        # is found (once per facet: up to n + 1 times).
        basis_rows = tab["basis"][rows_c]
        st = jax.vmap(lambda bs: refactor(ss, bs, centre))(basis_rows)  # its weights go unused
        Binv_rows = st.Binv
        optimal_rows = jax.vmap(lambda D: dual_feasible(ss, D, tols))(st.D)
        cand, found = jax.vmap(lambda bs, Bi, D: _neighbours(ss, bs, Bi, D))(basis_rows, Binv_rows, st.D)
        cand = cand.reshape(R * m, m)
        # A cell whose exact prices fail the dual test is not a cell of the triangulation (a ratio
        # test decided by rounding, or a dual-degenerate tie): it is kept as a dead end, never
        # expanded, so a walk that enters it goes to the LP instead of wandering on.
        grow = live & optimal_rows
        want = (grow[:, None] & found).reshape(-1)
        hc, kc = key(cand)
        # Already in the table? Each hash is held at most once (a collision stops discovery).
        # The table fills from row 0, so only its smallest power-of-two prefix holding every
        # cell is sorted: early rounds sort a few hundred rows, not the whole capacity.
        def lookup(P):
            def run():
                order = jnp.argsort(tab["hash"][:P])
                hs = tab["hash"][:P][order]
                return order[jnp.clip(jnp.searchsorted(hs, hc), 0, P - 1)].astype(jnp.int32)
            return run

        at = jax.lax.switch(jnp.searchsorted(jnp.asarray(prefixes, jnp.int32), count), [lookup(P) for P in prefixes])
        same_hash = (tab["hash"][at] == hc) & (at < count)
        same = same_hash & jnp.all(tab["sorted"][at] == kc, axis=1)
        clash = jnp.any(want & same_hash & ~same)
        # New ones, deduplicated among themselves: sorted by hash, the first of each run is new.
        new = want & ~same
        hn = jnp.where(new, hc, _MAX_HASH)
        o = jnp.argsort(hn)
        hso, kso, nso = hn[o], kc[o], new[o]
        prev_h = jnp.concatenate([jnp.array([False]), hso[1:] == hso[:-1]])
        prev_k = jnp.concatenate([jnp.array([False]), jnp.all(kso[1:] == kso[:-1], axis=1)])
        clash = clash | jnp.any(nso & prev_h & ~prev_k)
        lead = nso & ~prev_h
        ids_sorted = count + jnp.cumsum(lead, dtype=jnp.int32) - 1  # the id of the latest run's leader
        ids = jnp.zeros_like(ids_sorted).at[o].set(ids_sorted)
        cell = jnp.where(same, at, jnp.where(new, ids, _NO_CELL))
        added = jnp.sum(lead, dtype=jnp.int32)
        fits = count + added <= S
        lead_rows = jnp.zeros_like(lead).at[o].set(lead)
        dest = jnp.where(lead_rows & fits, ids, S)  # S: dropped
        mine = jnp.where(live, rows, S)
        nbr_rows = jnp.where(grow[:, None], jnp.where(found.reshape(R, m), cell.reshape(R, m), _BOUNDARY), _NO_CELL)
        tab = dict(
            basis=tab["basis"].at[dest].set(cand, mode="drop"),
            Binv=tab["Binv"].at[mine].set(Binv_rows, mode="drop"),
            optimal=tab["optimal"].at[mine].set(optimal_rows, mode="drop"),
            nbr=tab["nbr"].at[mine].set(nbr_rows, mode="drop"),
            hash=tab["hash"].at[dest].set(hc, mode="drop"),
            sorted=tab["sorted"].at[dest].set(kc, mode="drop"),
        )
        ok = ok & fits & ~clash
        # Rows head .. count - 1 were expanded (those found now wait for the next round).
        return tab, jnp.where(fits, count + added, count), jnp.minimum(head + R, count), ok

    tab, count, head, ok = jax.lax.while_loop(cond, body, carry0)
    tri = Triangulation(tab["basis"], tab["Binv"], tab["nbr"], tab["optimal"], count, ok & (head >= count),
                        jnp.zeros((_grid_size(n) ** n,), jnp.int32))
    g = _grid_size(n)
    axes = (jnp.arange(g, dtype=dtype) + 0.5) / g
    centres = jnp.stack(jnp.meshgrid(*([axes] * n), indexing="ij"), axis=-1).reshape(-1, n)
    cells, walked = _walk_batch(ss, tri, jnp.zeros((centres.shape[0],), jnp.int32), centres)[:2]
    return tri._replace(grid=jnp.where(walked, cells, 0).astype(jnp.int32))


class _Walk(NamedTuple):
    """One walk's state between rounds: resumed exactly, so its bits do not depend on the round."""

    b: jax.Array  # (n+1,) the query's right-hand side
    s: jax.Array  # () int32 current cell (< 0: stepped off the known cells)
    steps: jax.Array  # () int32
    r: jax.Array  # () int32 row of the most negative weight
    out: jax.Array  # () bool that weight is below the feasibility tolerance


def _weights(ss: SiteSet, tri: Triangulation, s, b):
    lam = matvec(tri.Binv[s], b)
    r = jnp.argmin(lam)
    return r, lam[r] < -tolerances(ss.A.dtype)[0]


def _walk_start(ss: SiteSet, tri: Triangulation, start, x) -> _Walk:
    b = rhs(x)
    r, out = _weights(ss, tri, start, b)
    return _Walk(b, start, jnp.zeros((), jnp.int32), r, out)


def _walking(w: _Walk, limit=MAX_WALK):
    return w.out & (w.s >= 0) & (w.steps < limit)


def _walk_run(ss: SiteSet, tri: Triangulation, w: _Walk, limit) -> _Walk:
    """Steps of walk ``w`` until it ends or has taken ``limit`` steps in all."""

    def body(w):
        s = tri.nbr[w.s, w.r]
        r, out = _weights(ss, tri, jnp.maximum(s, 0), w.b)
        return w._replace(s=s, steps=w.steps + 1, r=r, out=out)

    return jax.lax.while_loop(lambda w: _walking(w, limit), body, w)


def _walk_end(tri: Triangulation, w: _Walk):
    # Accepted by the LP's own tests: primal feasible (above) and dual feasible (exact prices);
    # a walk that stepped off the known cells (s < 0) is not, whatever cell 0 says.
    s = jnp.maximum(w.s, 0)
    return s, (w.s >= 0) & (w.steps < MAX_WALK) & ~w.out & tri.optimal[s], w.steps


def _walk(ss: SiteSet, tri: Triangulation, start, x):
    """(cell, found, steps) of query x from cell ``start``."""
    return _walk_end(tri, _walk_run(ss, tri, _walk_start(ss, tri, start, x), MAX_WALK))


def _walk_batch(ss: SiteSet, tri: Triangulation, start, x, first_cap: int = WALK_FIRST_CAP,
                caps: tuple = WALK_CAPS):
    """:func:`_walk` for a batch of queries (leading axis of ``start``, ``x``) without lock-step
    waste.

    Why: under vmap a ``while_loop`` runs until its slowest lane is done, and walks are short on
    average but long for a few: from the grid box's cell, 10,000 queries of 32 random sites in
    6-D take 3.9 steps on average, their chunks of 1,024 take 17-28 (the slowest lane's), so a
    lock-step chunk spends ~6x the steps it needs. So every walk gets ``first_cap`` steps, then
    the unfinished ones go on in rounds of ``caps[r]`` more steps (the last round up to
    ``MAX_WALK``), gathered into halving batches
    (:func:`~rfvjax.delaunay.compaction.sized_rounds`). Each walk is resumed exactly, so its
    result is :func:`_walk`'s for that query alone, bit for bit. Under a vmap over rule bases
    the rounds' branch is batched too, so every branch runs and this is no faster than lock
    step there (the same bits; ``jax.vmap(prepare)`` then ``query`` is not a hot path).
    """

    def run(w, idx, cap):
        return jax.vmap(lambda w: _walk_run(ss, tri, w, jnp.minimum(w.steps + cap, MAX_WALK)))(w)

    w = jax.vmap(lambda s, q: _walk_start(ss, tri, s, q))(start, x)
    w = run(w, None, first_cap)
    w = sized_rounds(w, jax.vmap(_walking), run, tuple(caps) + (MAX_WALK,))
    return jax.vmap(lambda w: _walk_end(tri, w))(w)


def locate(ss: SiteSet, tri: Triangulation, x):
    """(basis, Binv, found, steps) of queries x (Q, n), Q >= 2 (a lone query comes as two, see
    :mod:`~rfvjax.delaunay.api`): the cell holding each, walked from its grid box's cell
    (:func:`_walk_batch`)."""
    n = x.shape[-1]
    g = _grid_size(n)
    box = jnp.clip(jnp.floor(jnp.clip(x, 0.0, 1.0) * g).astype(jnp.int32), 0, g - 1)
    flat = jnp.zeros(x.shape[:-1], jnp.int32)
    for i in range(n):
        flat = flat * g + box[..., i]
    s, found, steps = _walk_batch(ss, tri, tri.grid[flat], x)
    return tri.basis[s], tri.Binv[s], found & tri.complete, steps
