"""Cold queries: a dual simplex from the basis of the nearest solved *anchor*, pivoting cheaply
on a tableau, then verified with exact prices (careful solvers as the fallback)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from rfvjax.delaunay.basis import clean_prices, dual_feasible, inverse, is_basic, lex_argmin, lex_clamp, refactor
from rfvjax.delaunay.compaction import finish_lanes
from rfvjax.delaunay.lp import MAX_DUAL_PIVOTS, LPState, SiteSet, rhs, tolerances
from rfvjax.delaunay.simplex import recover, recover_batch, solve_dual, solve_primal
from rfvjax.ordered import fsum, matmul, matvec, vecmat

__all__ = ["Anchors", "build_anchors", "solve_from_anchors", "solve_chunk"]

class Anchors(NamedTuple):
    """Solved anchor queries of one site set: warm starts for batched cold queries."""

    points: jax.Array  # (K, n)
    valid: jax.Array  # (K,) bool
    states: LPState  # batched over K
    tableaux: jax.Array  # (K, n+1, N) Binv A of each anchor basis


def build_anchors(ss: SiteSet, sites: jax.Array, active: jax.Array) -> Anchors:
    """One anchor per active site, pulled slightly towards the sites' centroid, solved cold."""
    active = active.astype(bool)
    w = active.astype(sites.dtype)
    centroid = vecmat(w, sites) / jnp.maximum(fsum(w), 1.0)
    # Inside the hull (a convex combination), off every face generically, close to its site.
    points = 0.93 * sites + 0.07 * centroid
    solved = jax.vmap(lambda p: solve_primal(ss, p))(points)
    states = jax.vmap(lambda bs, p: refactor(ss, bs, p))(solved.basis, points)  # exact prices
    tableaux = jax.vmap(lambda Bi: matmul(Bi, ss.A))(states.Binv)
    return Anchors(points=points, valid=active & solved.converged, states=states, tableaux=tableaux)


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


def _tableau_start(ss: SiteSet, anchors: Anchors, x) -> tuple[_Tableau, LPState]:
    d = fsum((anchors.points - x) ** 2, 1)
    i = jnp.argmin(jnp.where(anchors.valid, d, jnp.inf))
    start = jax.tree.map(lambda a: a[i], anchors.states)
    T = anchors.tableaux[i]
    m = start.basis.shape[0]
    xB = matvec(matmul(T[:, -m:], _virtual_inverse(ss)), rhs(x))
    z = jnp.zeros((), jnp.int32)
    return _Tableau(start.basis, T, xB, start.D, z, z, jnp.zeros((), bool)), start


def _tableau_run(ss: SiteSet, tab: _Tableau, cap: int) -> _Tableau:
    """Dual simplex pivots with rank-1 tableau updates only, until feasible or ``cap`` pivots.

    No inverse refresh and no price recompute: cheap, but it may drift in float32, so
    :func:`_tableau_finish` verifies the result with exact prices.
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


def _tableau_finish(ss: SiteSet, tab: _Tableau, start: LPState, x) -> LPState:
    """Re-prices the tableau's basis exactly; lanes that are not optimal are redone carefully."""
    m = tab.basis.shape[0]
    feas_tol, _, tols = tolerances(ss.A.dtype, ss.C.shape[0])
    b = rhs(x)
    Binv = matmul(tab.T[:, -m:], _virtual_inverse(ss))
    B = ss.A[:, tab.basis]
    Binv = matmul(Binv, 2.0 * jnp.eye(m, dtype=B.dtype) - matmul(B, Binv))
    D = clean_prices(ss, tab.basis, ss.C - matmul(matmul(ss.C[:, tab.basis], Binv), ss.A))
    xB = matvec(Binv, b)
    dual_ok = dual_feasible(ss, D, tols)
    optimal = jnp.all(xB >= -feas_tol) & dual_ok & (tab.pivots < MAX_DUAL_PIVOTS)
    fast = LPState(tab.basis, Binv, xB, D, jnp.ones((), bool), tab.pivots)
    retry = jax.tree.map(lambda f, a: jnp.where(optimal, f, a), fast, start)
    st = solve_dual(ss, retry, x)  # no pivot at all for lanes already optimal
    return st._replace(pivots=jnp.where(optimal, tab.pivots, tab.pivots + st.pivots))


def solve_from_anchors(ss: SiteSet, anchors: Anchors, x: jax.Array) -> LPState:
    """Cold solve of one query: dual simplex from the nearest anchor's basis.

    A cheap tableau pass does the pivots; its basis is then re-priced exactly (fresh inverse,
    fresh reduced costs) and accepted only if it is optimal by the same tests as
    :func:`solve_dual`. Lanes that fail (drift, iteration cap) are solved again from the anchor
    with the careful method, so results are those of :func:`solve_dual` either way.
    """
    tab, start = _tableau_start(ss, anchors, x)
    st = _tableau_finish(ss, _tableau_run(ss, tab, MAX_DUAL_PIVOTS), start, x)
    st = recover(ss, st, x)
    # Without a valid anchor (fewer than n + 1 sites, say) fall back to the primal method.
    return jax.lax.cond(jnp.any(anchors.valid), lambda: st, lambda: solve_primal(ss, x))


def solve_chunk(ss: SiteSet, anchors: Anchors, qs: jax.Array, first_cap: int = 5) -> LPState:
    """:func:`solve_from_anchors` for a chunk of queries, without lock-step waste.

    Under vmap every lane runs until the slowest is done (up to ~12 pivots where the mean is
    ~3). So all lanes get ``first_cap`` pivots, then the unfinished ones are gathered into
    quarter-size batches that run to the end, and scattered back (all at once when more than
    two such batches would be needed). :func:`_tableau_run` resumes a lane exactly, so every
    query gets the result it would get alone, whatever the chunk around it.
    """
    Q = qs.shape[0]
    tab, start = jax.vmap(lambda q: _tableau_start(ss, anchors, q))(qs)
    tab = jax.vmap(lambda t: _tableau_run(ss, t, first_cap))(tab)
    feas_tol = tolerances(ss.A.dtype)[0]

    def todo(tab):
        return jnp.any(tab.xB < -feas_tol, axis=1) & (tab.pivots < MAX_DUAL_PIVOTS)

    run = lambda tab, idx: jax.vmap(lambda t: _tableau_run(ss, t, MAX_DUAL_PIVOTS))(tab)  # noqa: E731
    tab = finish_lanes(tab, todo, max(1, Q // 4), 2, run)
    st = jax.vmap(lambda t, s0, q: _tableau_finish(ss, t, s0, q))(tab, start, qs)
    # The fallback's set-up only where needed; one batch size: a rare fallback is not worth the
    # compile time of gathered ones in a one-off call.
    st = recover_batch(ss, st, qs, shared_sites=True, levels=1)
    primal = lambda: jax.vmap(lambda q: solve_primal(ss, q))(qs)  # noqa: E731
    return jax.lax.cond(jnp.any(anchors.valid), lambda: st, primal)
