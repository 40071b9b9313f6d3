"""Cold queries: a dual simplex from the basis of a solved *anchor* (near a site or a corner of
the cube, the least infeasible at the query), pivoting cheaply on a tableau, then verified with
exact prices (the primal method as the fallback)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.delaunay.basis import clean_prices, dual_feasible, inverse, is_basic, lex_argmin, lex_clamp, refactor
from rfvjax.delaunay.compaction import redo_flagged, sized_rounds
from rfvjax.delaunay.lp import MAX_DUAL_PIVOTS, LPState, SiteSet, rhs, tolerances, virtual_side
from rfvjax.delaunay.simplex import primal_fallback, recover, solve_primal
from rfvjax.ordered import fsum, matmul, matvec, vecmat

__all__ = ["Anchors", "build_anchors", "solve_from_anchors", "solve_chunk"]

class Anchors(NamedTuple):
    """Solved anchor queries of one site set: warm starts for batched cold queries."""

    points: jax.Array  # (A, n): K near the sites, then the cube's corners (see build_anchors)
    valid: jax.Array  # (A,) bool
    states: LPState  # batched over A
    tableaux: jax.Array  # (A, n+1, N) Binv A of each anchor basis


# Out-of-hull anchors: every corner of the cube up to this dimension (64 at n = 6); above it, one
# corner per site (2^n solves would outgrow the K the rest of the work scales with).
ALL_CORNERS_UP_TO = 6
# Corner anchors sit this far inside the cube, so that no anchor lies on the cube's faces, where
# rhs() clips queries.
_CORNER_INSET = 0.05
# The batch of cold queries solved again by the primal method together (see solve_chunk).
_FALLBACK_LANES = 16


def _corners(sites: jax.Array, active: jax.Array, centroid: jax.Array):
    K, n = sites.shape
    if n <= ALL_CORNERS_UP_TO:
        bits = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1
        return jnp.asarray(bits, sites.dtype), jnp.ones((2 ** n,), bool)
    # The corner behind each site as seen from the sites' centroid: the region of the cube the
    # site's hull facets face.
    return (sites > centroid).astype(sites.dtype), active


def build_anchors(ss: SiteSet, sites: jax.Array, active: jax.Array) -> Anchors:
    """Anchor queries, solved cold: one per active site, pulled slightly towards the sites'
    centroid, then points near the cube's corners (:data:`ALL_CORNERS_UP_TO`).

    Why corners: most of the cube lies outside the sites' hull in a few dimensions (the plant's
    evolved controllers spend 189 of 250 steps there), and an out-of-hull query's basis holds
    virtual vertices, which no anchor inside the hull has. From the nearest in-hull anchor such a
    query took 10.6 dual pivots on average (10,000 queries over the cube, K = 32, n = 6); with
    the corners and :func:`_tableau_start`'s choice, 4.6.
    """
    active = active.astype(bool)
    w = active.astype(sites.dtype)
    centroid = vecmat(w, sites) / jnp.maximum(fsum(w), 1.0)
    # Inside the hull (a convex combination), off every face generically, close to its site.
    inner = 0.93 * sites + 0.07 * centroid
    corners, corners_on = _corners(sites, active, centroid)
    points = jnp.concatenate([inner, _CORNER_INSET + (1.0 - 2.0 * _CORNER_INSET) * corners])
    solved = jax.vmap(lambda p: solve_primal(ss, p))(points)
    states = jax.vmap(lambda bs, p: refactor(ss, bs, p))(solved.basis, points)  # exact prices
    tableaux = jax.vmap(lambda Bi: matmul(Bi, ss.A))(states.Binv)
    valid = jnp.concatenate([active, corners_on & jnp.any(active)]) & solved.converged
    return Anchors(points=points, valid=valid, states=states, tableaux=tableaux)


class _Tableau(NamedTuple):
    """Carry of the fast dual simplex on the tableau ``T = Binv A`` (see :func:`solve_from_anchors`)."""

    basis: jax.Array  # (n+1,) int32
    T: jax.Array  # (n+1, N)
    xB: jax.Array  # (n+1,)
    D: jax.Array  # (L, N), L cost levels (lp.SiteSet.C)
    pivots: jax.Array  # () int32; set to the cap when a lane gets stuck
    degen: jax.Array  # () int32 consecutive non-improving pivots
    bland: jax.Array  # () bool


def _virtual_inverse(ss: SiteSet):
    # The virtual vertices' columns of the tableau are Binv V, so Binv = (Binv V) V^-1.
    m = ss.A.shape[0]
    return inverse(ss.A[:, -m:])


def _infeasibility(ss: SiteSet, states: LPState, valid, b):
    """How far each of a batch of anchor bases is from feasible at ``b = rhs(x)``: the sum of its
    negative weights, a virtual vertex's weight counted :func:`~rfvjax.delaunay.lp.virtual_side`
    times (barycentric weights measure a distance in units of their simplex's size, and the
    bounding simplex is that much larger than the cube). Invalid anchors score infinity."""
    K = ss.rep.shape[0]
    xB = matvec(states.Binv, b)  # (A, n+1)
    scale = jnp.where(states.basis >= K, virtual_side(b.shape[0] - 1), 1.0).astype(xB.dtype)
    return jnp.where(valid, -fsum(jnp.minimum(xB, 0.0) * scale, 1), jnp.inf)


def _tableau_start(ss: SiteSet, anchors: Anchors, x) -> _Tableau:
    """The start of query x: the least infeasible (:func:`_infeasibility`) of the site anchors
    and, up to :data:`ALL_CORNERS_UP_TO` dimensions, the anchor at the corner of x's orthant of
    the cube (above it every anchor is scored).

    Measured on 10,000 queries, K = 32, n = 6 (``benchmarks/RESULTS.md``): the nearest site
    anchor by distance, the earlier choice, took 2.8 dual pivots a query in the hull and 10.6
    over the whole cube; this choice 1.4 and 4.6. Scoring every corner too gave 1.4 and 2.7,
    but cost more than it saved: 64 more small solves a query, each about a pivot's work.
    Without the virtual vertices' factor corner bases looked nearly feasible to in-hull queries
    (6.6 pivots). The choice reads only x and the anchors, and ties go to the first anchor, so
    a query's start, hence its bits, does not depend on its batch.
    """
    K, n = ss.rep.shape[0], x.shape[0]
    b = rhs(x)
    scored = K if n <= ALL_CORNERS_UP_TO else anchors.valid.shape[0]
    part = jax.tree.map(lambda a: a[:scored], anchors.states)
    score = _infeasibility(ss, part, anchors.valid[:scored], b)
    i = jnp.argmin(score).astype(jnp.int32)
    if n <= ALL_CORNERS_UP_TO:
        corner = (K + jnp.sum(jnp.where(x > 0.5, 2 ** jnp.arange(n), 0))).astype(jnp.int32)
        one = jax.tree.map(lambda a: a[corner][None], anchors.states)
        i = jnp.where(_infeasibility(ss, one, anchors.valid[corner][None], b)[0] < score[i], corner, i)
    T = anchors.tableaux[i]
    xB = matvec(matmul(T[:, -(n + 1):], _virtual_inverse(ss)), b)
    z = jnp.zeros((), jnp.int32)
    return _Tableau(anchors.states.basis[i], T, xB, anchors.states.D[i], z, z, jnp.zeros((), bool))


def _tableau_run(ss: SiteSet, tab: _Tableau, cap: int) -> _Tableau:
    """Dual simplex pivots with rank-1 tableau updates only, until feasible or ``cap`` pivots.

    No inverse refresh and no price recompute: cheap, but it may drift in float32, so
    :func:`_tableau_verify` checks the result with exact prices.
    """
    N = ss.A.shape[1]
    m = tab.basis.shape[0]
    feas_tol, piv_tol, tols = tolerances(ss.A.dtype, ss.C.shape[0])
    eye = jnp.eye(m, dtype=tab.T.dtype)

    def cond(t):
        return jnp.any(t.xB < -feas_tol) & (t.pivots < cap)

    def body(t):
        neg = t.xB < -feas_tol
        r = jnp.where(t.bland, jnp.argmin(jnp.where(neg, t.basis, jnp.iinfo(jnp.int32).max)), jnp.argmin(t.xB))
        alpha = t.T[r]
        elig = ss.allowed & ~is_basic(t.basis, N) & (alpha < -piv_tol)
        ratios = lex_clamp(t.D, tols) / jnp.where(elig, -alpha, 1.0)
        q = lex_argmin(ratios, elig, tols, t.bland)
        col = t.T[:, q]
        ok = jnp.any(elig)
        # A lane with no eligible column is stuck: it stops at the cap and the verifier redoes it
        # (its tableau may then hold garbage; the verifier never trusts it).
        p = jnp.where(ok, col[r], 1.0)
        u = (col - eye[r]) / p
        flat = jnp.all(ratios[:, q] <= jnp.asarray(tols, ratios.dtype))
        degen = jnp.where(flat, t.degen + 1, 0)
        new = _Tableau(
            basis=jnp.where(jnp.arange(m) == r, q, t.basis).astype(jnp.int32),
            T=t.T - u[:, None] * alpha[None, :],
            xB=t.xB - u * t.xB[r],
            D=t.D - (t.D[:, q] / p)[:, None] * alpha[None, :],
            pivots=jnp.where(ok, t.pivots + 1, MAX_DUAL_PIVOTS),
            degen=degen,
            bland=t.bland | (degen >= 2),
        )
        return new

    return jax.lax.while_loop(cond, body, tab)


def _tableau_verify(ss: SiteSet, tab: _Tableau, x) -> LPState:
    """The tableau's basis re-priced exactly (fresh inverse, fresh reduced costs), converged
    where it is optimal by :func:`solve_dual`'s tests."""
    m = tab.basis.shape[0]
    feas_tol, _, tols = tolerances(ss.A.dtype, ss.C.shape[0])
    b = rhs(x)
    Binv = matmul(tab.T[:, -m:], _virtual_inverse(ss))
    B = ss.A[:, tab.basis]
    Binv = matmul(Binv, 2.0 * jnp.eye(m, dtype=B.dtype) - matmul(B, Binv))
    D = clean_prices(ss, tab.basis, ss.C - matmul(matmul(ss.C[:, tab.basis], Binv), ss.A))
    xB = matvec(Binv, b)
    optimal = jnp.all(xB >= -feas_tol) & dual_feasible(ss, D, tols) & (tab.pivots < MAX_DUAL_PIVOTS)
    return LPState(tab.basis, Binv, xB, D, optimal, tab.pivots)


def solve_from_anchors(ss: SiteSet, anchors: Anchors, x: jax.Array) -> LPState:
    """Cold solve of one query: dual simplex from an anchor's basis (:func:`_tableau_start`).

    A cheap tableau pass does the pivots; its basis is then re-priced exactly and accepted only
    if it is optimal by the same tests as :func:`solve_dual`. A query that fails (drift, the
    iteration cap; a few in 10,000 over the cube, none in the hull) is solved by the primal
    method from scratch (:func:`recover`): the same optimal basis, the lexicographic tie-break
    making it unique.
    """
    st = recover(ss, _tableau_verify(ss, _tableau_run(ss, _tableau_start(ss, anchors, x), MAX_DUAL_PIVOTS), x), x)
    # Without a valid anchor (no active site, say) fall back to the primal method.
    return jax.lax.cond(jnp.any(anchors.valid), lambda: st, lambda: solve_primal(ss, x))


def solve_chunk(ss: SiteSet, anchors: Anchors, qs: jax.Array, first_cap: int = 3) -> LPState:
    """:func:`solve_from_anchors` for a chunk of queries, without lock-step waste.

    Under vmap every lane runs until the slowest is done (up to ~15 pivots where the mean is
    ~1.4 in the hull and ~4.6 over the cube, K = 32, n = 6). So the pivots run in rounds
    (:func:`~rfvjax.delaunay.compaction.sized_rounds`): ``first_cap`` pivots, ``first_cap``
    more, then to the end, each round's unfinished lanes gathered into the smallest of Q, Q/2
    and Q/4 lanes that holds them. Lanes that fail verification (or have no valid anchor) are
    then solved by the primal method, 16 at a time. :func:`_tableau_run` resumes a lane
    exactly, and each lane's arithmetic is its own (:mod:`rfvjax.ordered`), so every query gets
    the result it would get alone, whatever the chunk around it.
    """
    Q = qs.shape[0]
    tab = jax.vmap(lambda q: _tableau_start(ss, anchors, q))(qs)
    feas_tol = tolerances(ss.A.dtype)[0]

    def todo(tab):
        return jnp.any(tab.xB < -feas_tol, axis=1) & (tab.pivots < MAX_DUAL_PIVOTS)

    def run(tab, idx, cap):
        return jax.vmap(lambda t: _tableau_run(ss, t, jnp.minimum(t.pivots + cap, MAX_DUAL_PIVOTS)))(tab)

    tab = sized_rounds(tab, todo, run, (first_cap, first_cap, MAX_DUAL_PIVOTS), levels=3)
    st = jax.vmap(lambda t, q: _tableau_verify(ss, t, q))(tab, qs)
    # Every query without a valid anchor (no active site, say) and the few that fail
    # verification are solved by the primal method, _FALLBACK_LANES at a time.
    st = st._replace(converged=st.converged & jnp.any(anchors.valid))
    fallback = jax.vmap(lambda s0, q: primal_fallback(ss, s0, q))
    return redo_flagged((st, qs), ~st.converged, min(_FALLBACK_LANES, Q), lambda t: (fallback(*t), t[1]))[0]
