"""Delaunay-simplex membership of the Recurrent Fuzzy Voronoi model, in jitted JAX.

Kavka, Schoenauer and Roggero, "Evolution of Voronoi based Fuzzy Recurrent Controllers",
GECCO 2005, eq. 7 and Fig. 3: the membership of input ``x`` in rule ``k`` is the barycentric
coordinate of ``x`` with respect to site ``P_k`` in the Delaunay simplex that contains ``x``,
and 0 when ``P_k`` is not a vertex of that simplex.

How it is computed. The Delaunay simplex containing ``x`` is the optimal basis of the linear
programme (paraboloid lifting)

    min  sum_i lam_i c(p_i)   s.t.  sum_i lam_i p_i = x,  sum_i lam_i = 1,  lam >= 0,

with ``c(p) = |p|^2`` and the optimal ``lam`` are the barycentric coordinates. We solve it with
a small revised simplex method on a fixed-capacity tableau, so shapes never depend on how many
sites are active:

* ``n + 1`` *virtual vertices* of a bounding simplex around the unit cube make the problem
  feasible for every query in the cube. A lexicographic cost first minimises the total weight on
  virtual vertices and only then the lifted cost, so inside the convex hull of the real sites the
  answer is exactly their Delaunay triangulation, whatever the size of the bounding simplex.
* Outside the hull some weight stays on virtual vertices; we renormalise the real-site weights.
  The result is continuous, non-negative and sums to 1 over the real sites (see
  :func:`membership`).
* Degenerate site sets are normal here (a-priori rules on unit-cube corners are co-spherical), so
  the lifting gets a *symbolic* perturbation: a third cost level ``q(p) = p^T Q p`` with a fixed
  generic ``Q``, consulted only where the lifted costs tie within tolerance. It depends only on a
  site's coordinates, so every query sees one consistent triangulation: memberships stay
  continuous and padded and compacted site sets give identical results, while sites in general
  position keep exactly their Delaunay triangulation. Dantzig pricing
  switches to Bland's rule after two non-improving pivots to rule out cycling. Duplicate sites
  are solved once and share their weight equally.
* Only the right-hand side depends on ``x``, so an optimal basis for one query is dual feasible
  for every query of the same site set. Batched cold queries start a dual simplex from the basis
  of the nearest *anchor* (one per site), pivoting cheaply on a tableau and then re-pricing the
  final basis exactly to verify it (:func:`solve_from_anchors`); rollouts start from the
  previous step's basis (:func:`solve_dual`), which typically needs no pivot at all.

* A query's result does not depend on the batch it is solved in, bit for bit: sums and small
  products add in a fixed order (:mod:`rfvjax.ordered`), a lone query is solved as two, and the
  compacted batch solvers resume a lane's pivots exactly, so every lane follows the pivot path
  it would follow alone.

Everything here is pure and traceable; jit and vmap are the caller's.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.ordered import first, fsum, matmul, matvec, twice, vecmat

__all__ = [
    "SiteSet",
    "LPState",
    "Anchors",
    "Info",
    "build",
    "build_anchors",
    "solve_primal",
    "solve_dual",
    "solve_from_anchors",
    "refactor",
    "weights",
    "basic_weights",
    "grouped",
    "solve_dual_batch",
    "membership",
    "membership_info",
    "membership_trajectory",
    "track",
]

# Bounding simplex {z >= -MARGIN, sum(z + MARGIN) <= n (1 + MARGIN) + MARGIN} around [0, 1]^n.
# Moderate on purpose: its vertices enter the basis outside the hull and huge coordinates would
# cost precision in float32.
_MARGIN = 2.0

# Pivot cap of every dual simplex solve (a lane that reaches it reports converged=False).
_MAX_DUAL_PIVOTS = 100


def _tols(dtype):
    """Tolerances: feasibility, pivot size, and one per cost level (virtual, lifted, tie-break).

    The lifted level's tolerance is the crux in float32: it must exceed the rounding noise of
    the reduced costs (so exact ties on co-spherical sites are seen as ties and go to the
    tie-break level the same way for every query) yet stay below the gaps of sites in general
    position (so the triangulation is still Delaunay's).
    """
    if jnp.dtype(dtype) == jnp.float64:
        return 1e-11, 1e-9, (1e-12, 1e-11, 1e-11)
    return 2e-6, 1e-5, (1e-6, 1e-5, 1e-5)


def _perturbation_matrix(n: int) -> np.ndarray:
    # A fixed, "generic" symmetric matrix: off-diagonal terms break the ties of grids and cube
    # corners (a separable tie-break would not), irrational-looking entries avoid new ties.
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    q = np.sin(1.0 + 1.7 * i + 2.3 * j + 0.9 * i * j) + np.cos(0.5 + 1.3 * (i + j))
    return 0.5 * (q + q.T)


class SiteSet(NamedTuple):
    """One site set prepared for the LP. Columns: K real sites, then n + 1 virtual vertices."""

    A: jax.Array  # (n+1, N) float: columns [p - 1/2; 1], N = K + n + 1
    C: jax.Array  # (3, N) float: lexicographic costs: virtual weight, lifting, tie-break
    allowed: jax.Array  # (N,) bool: may enter the basis (active, not a later duplicate)
    rep: jax.Array  # (K,) int32: index of the first identical active site
    share: jax.Array  # (K,) float: 1 / size of the duplicate group (0 if inactive)


class LPState(NamedTuple):
    """A simplex basis and what the solver needs to continue from it."""

    basis: jax.Array  # (n+1,) int32 column indices
    Binv: jax.Array  # (n+1, n+1) float
    xB: jax.Array  # (n+1,) float basic weights
    D: jax.Array  # (3, N) float reduced costs, one row per cost level
    converged: jax.Array  # () bool: optimal within the iteration cap
    pivots: jax.Array  # () int32: pivots of the last solve


class Anchors(NamedTuple):
    """Solved anchor queries of one site set: warm starts for batched cold queries."""

    points: jax.Array  # (K, n)
    valid: jax.Array  # (K,) bool
    states: LPState  # batched over K
    tableaux: jax.Array  # (K, n+1, N) Binv A of each anchor basis


class Info(NamedTuple):
    converged: jax.Array  # bool, same batch shape as the queries
    pivots: jax.Array  # int32, same batch shape as the queries


# Small products as fixed-order multiply-and-add (rfvjax.ordered): under vmap XLA:CPU turns
# jnp.dot on 7x7 blocks into batched GEMM calls with a large fixed cost each, and a reduction's
# order of addition would depend on the batch; these fuse into plain loops and give every lane
# the same bits in any batch.
_mv, _vm, _mm = matvec, vecmat, matmul


def _virtual_vertices(n: int, dtype) -> jax.Array:
    side = n * (1.0 + _MARGIN) + _MARGIN
    v0 = -_MARGIN * np.ones(n)
    return jnp.asarray(np.vstack([v0, v0 + side * np.eye(n)]), dtype)


def build(sites: jax.Array, active: jax.Array) -> SiteSet:
    """Prepares a site set (K, n) with mask (K,) for :func:`solve_primal` / :func:`solve_dual`."""
    K, n = sites.shape
    dtype = sites.dtype
    active = active.astype(bool)
    pts = jnp.concatenate([sites, _virtual_vertices(n, dtype)], axis=0)  # (N, n)
    # Coordinates centred on the cube's centre: the LP is the same, but the basis matrices are
    # far better conditioned (the all-ones row is then nearly orthogonal to the others), which
    # is what float32 accuracy hinges on for flat simplices.
    A = jnp.concatenate([pts.T - 0.5, jnp.ones((1, K + n + 1), dtype)], axis=0)
    # Lifting centred on the cube's centre: no reduced cost changes (the difference is affine)
    # but magnitudes, hence float32 rounding, stay small. The third level is a symbolic
    # perturbation of the lifting: it only decides exact (within tolerance) ties, so it never
    # moves a triangulation of sites in general position.
    u = sites - 0.5
    Q = jnp.asarray(_perturbation_matrix(n), dtype)
    zeros = jnp.zeros((n + 1,), dtype)
    C = jnp.stack(
        [
            jnp.concatenate([jnp.zeros((K,), dtype), jnp.ones((n + 1,), dtype)]),
            jnp.concatenate([fsum(u * u, 1), zeros]),
            jnp.concatenate([fsum(vecmat(u, Q) * u, 1), zeros]),
        ]
    )
    same = jnp.all(sites[:, None, :] == sites[None, :, :], axis=-1) & active[:, None] & active[None, :]
    rep = jnp.argmax(same, axis=1).astype(jnp.int32)  # first identical active site
    count = jnp.sum(same, axis=1)
    share = jnp.where(active, 1.0 / jnp.maximum(count, 1), 0.0).astype(dtype)
    is_rep = active & (rep == jnp.arange(K))
    allowed = jnp.concatenate([is_rep, jnp.ones((n + 1,), bool)])
    return SiteSet(A=A, C=C, allowed=allowed, rep=rep, share=share)


def _rhs(x: jax.Array) -> jax.Array:
    x = jnp.clip(x, 0.0, 1.0)  # the domain is the unit cube; sites live in it too
    return jnp.concatenate([x - 0.5, jnp.ones((1,), x.dtype)])


def _clean(ss: SiteSet, basis, D):
    # Basic columns have zero reduced cost by definition; pin them against drift. And once no
    # virtual vertex is basic the first-level prices are exactly the first-level costs: rounding
    # would otherwise leave tiny values that confuse the lexicographic tests in float32.
    K = ss.rep.shape[0]
    D = jnp.concatenate([jnp.where(jnp.all(basis < K), ss.C[0], D[0])[None], D[1:]])
    is_basic = _is_basic(basis, D.shape[1])
    return jnp.where(is_basic, 0.0, D)


def _inv(B: jax.Array) -> jax.Array:
    """Inverse of a small square matrix: Gauss-Jordan elimination with partial pivoting.

    Not ``jnp.linalg.inv``: on XLA:CPU that is a LAPACK custom call, which splits a large
    vmapped batch over the intra-op thread pool and blocks until it is done. A program sharded
    over several host devices runs each device's part on that same pool, so two such calls can
    wait on each other forever (seen with 1000 robots per device). Bases are (n+1) x (n+1),
    so the loop is short and unrolled.
    """
    m = B.shape[-1]
    M = jnp.concatenate([B, jnp.eye(m, dtype=B.dtype)], axis=-1)
    rows = jnp.arange(m)
    for k in range(m):
        # Partial pivoting: the largest entry of column k at or below row k.
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
        perm = jnp.where(rows == k, p, jnp.where(rows == p, k, rows))
        M = M[perm]
        M = M.at[k].set(M[k] / M[k, k])
        M = M - jnp.where((rows != k)[:, None], M[:, k:k + 1] * M[k][None, :], 0.0)
    return M[:, m:]


def refactor(ss: SiteSet, basis: jax.Array, x: jax.Array) -> LPState:
    """Recomputes inverse, weights and reduced costs of ``basis`` from scratch (no drift)."""
    Binv = _inv(ss.A[:, basis])
    D = ss.C - _mm(_mm(ss.C[:, basis], Binv), ss.A)
    return LPState(
        basis=basis.astype(jnp.int32),
        Binv=Binv,
        xB=_mv(Binv, _rhs(x)),
        D=_clean(ss, basis, D),
        converged=jnp.ones((), bool),
        pivots=jnp.zeros((), jnp.int32),
    )


def _pivot(ss: SiteSet, st: LPState, r, q, col, b) -> LPState:
    """Basis change: column q enters in row r; col = Binv @ A[:, q]."""
    piv = col[r]
    row_r = st.Binv[r]
    Binv = st.Binv - jnp.outer(col - jax.nn.one_hot(r, col.shape[0], dtype=col.dtype), row_r) / piv
    basis = jnp.where(jnp.arange(st.basis.shape[0]) == r, q, st.basis).astype(jnp.int32)
    # One Newton-Schulz step keeps the updated inverse at working precision, and prices are
    # recomputed from it rather than updated: in float32 accumulated update errors exceed the
    # tie tolerance and different queries would then break co-spherical ties differently.
    B = ss.A[:, basis]
    Binv = _mm(Binv, 2.0 * jnp.eye(B.shape[0], dtype=B.dtype) - _mm(B, Binv))
    D = ss.C - _mm(_mm(ss.C[:, basis], Binv), ss.A)
    return st._replace(basis=basis, Binv=Binv, xB=_mv(Binv, b), D=_clean(ss, basis, D), pivots=st.pivots + 1)


def _lex_argmin(V, mask, tols, bland):
    """Index minimising the rows of V (L, N) lexicographically over mask, with tolerances.

    Among ties at every level the smallest index wins under Bland's rule, else the smallest
    last-level value.
    """
    cand = mask
    for lvl in range(V.shape[0]):
        m = jnp.min(jnp.where(cand, V[lvl], jnp.inf))
        last = cand
        cand = cand & (V[lvl] <= m + tols[lvl])
    return jnp.where(bland, jnp.argmax(cand), jnp.argmin(jnp.where(last, V[-1], jnp.inf)))


def _lex_negative(D, mask, tols):
    """Columns with a lexicographically negative reduced cost, as a running mask per level.

    Entry ``l`` marks the columns already known to be negative after looking at levels 0..l;
    the last entry is the full answer.
    """
    neg, tie, by_level = jnp.zeros(D.shape[1:], bool), mask, []
    for lvl in range(D.shape[0]):
        neg = neg | (tie & (D[lvl] < -tols[lvl]))
        tie = tie & (jnp.abs(D[lvl]) <= tols[lvl])
        by_level.append(neg)
    return by_level


def _lex_clamp(D, tols):
    """Removes rounding noise that makes a lexicographically non-negative price look negative.

    A level is clamped at 0 only where all earlier levels are zero: a column with a positive
    lifted price may well have a negative tie-break price, and the ratio test needs its value.
    """
    rows, tie = [], jnp.ones(D.shape[1:], bool)
    for lvl in range(D.shape[0]):
        rows.append(jnp.where(tie, jnp.maximum(D[lvl], 0.0), D[lvl]))
        tie = tie & (jnp.abs(D[lvl]) <= tols[lvl])
    return jnp.stack(rows)


def _is_basic(basis, N: int):
    return jnp.any(jnp.arange(N)[:, None] == basis[None, :], axis=1)


def _basic_mask(st: LPState, N: int):
    return _is_basic(st.basis, N)


def solve_primal(ss: SiteSet, x: jax.Array, max_pivots: int = 200, enabled=True) -> LPState:
    """Cold solve from the all-virtual basis (always primal feasible for x in the cube).

    ``enabled=False`` (a traced bool is fine) returns the starting basis without pivoting: under
    vmap this makes the solver a fallback that costs nothing on lanes that do not need it.
    """
    n = ss.A.shape[0] - 1
    K = ss.rep.shape[0]
    N = ss.A.shape[1]
    feas_tol, piv_tol, tols = _tols(ss.A.dtype)
    b = _rhs(x)
    st0 = refactor(ss, jnp.arange(K, K + n + 1, dtype=jnp.int32), x)

    def entering(st, bland):
        ok = ss.allowed & ~_basic_mask(st, N)
        by_level = _lex_negative(st.D, ok, tols)
        neg = by_level[-1]
        # Dantzig: the most negative price at the first level where some price is negative.
        level_any = [jnp.any(m) for m in by_level]
        q = jnp.argmin(jnp.where(neg, st.D[-1], jnp.inf))
        for lvl in reversed(range(st.D.shape[0] - 1)):
            q = jnp.where(level_any[lvl], jnp.argmin(jnp.where(neg, st.D[lvl], jnp.inf)), q)
        return jnp.where(bland, jnp.argmax(neg), q), jnp.any(neg)

    def cond(c):
        st, _, _, go = c
        return go & (st.pivots < max_pivots)

    def body(c):
        st, degen, bland, _ = c
        q, _ = entering(st, bland)
        col = _mv(st.Binv, ss.A[:, q])
        pos = col > piv_tol
        ratio = jnp.where(pos, jnp.maximum(st.xB, 0.0) / jnp.where(pos, col, 1.0), jnp.inf)
        rmin = jnp.min(ratio)
        # Ties in the ratio test: Bland takes the smallest basic index, else the first row.
        tie = pos & (ratio <= rmin + feas_tol)
        r_bland = jnp.argmin(jnp.where(tie, st.basis, jnp.iinfo(jnp.int32).max))
        r = jnp.where(bland, r_bland, jnp.argmax(tie))
        st = _pivot(ss, st, r, q, col, b)
        degen = jnp.where(rmin <= feas_tol, degen + 1, 0)
        bland = bland | (degen >= 2)
        return st, degen, bland, entering(st, bland)[1]

    go0 = entering(st0, jnp.zeros((), bool))[1] & enabled
    init = (st0, jnp.zeros((), jnp.int32), jnp.zeros((), bool), go0)
    st, _, _, go = jax.lax.while_loop(cond, body, init)
    return st._replace(converged=~go)


class _DualCarry(NamedTuple):
    """Everything the dual simplex loop carries: a stopped solve resumes exactly where it was."""

    st: LPState
    degen: jax.Array  # () int32 consecutive non-improving pivots
    bland: jax.Array  # () bool: Bland's rule is on (after two non-improving pivots)
    go: jax.Array  # () bool: infeasible and a column could enter at the last pivot


def _dual_leaving(st: LPState, bland, feas_tol):
    neg = st.xB < -feas_tol
    r_bland = jnp.argmin(jnp.where(neg, st.basis, jnp.iinfo(jnp.int32).max))
    return jnp.where(bland, r_bland, jnp.argmin(st.xB)), jnp.any(neg)


def _dual_start(ss: SiteSet, st: LPState, x: jax.Array) -> _DualCarry:
    feas_tol = _tols(ss.A.dtype)[0]
    st = st._replace(xB=_mv(st.Binv, _rhs(x)), pivots=jnp.zeros((), jnp.int32))
    no = jnp.zeros((), bool)
    return _DualCarry(st, jnp.zeros((), jnp.int32), no, _dual_leaving(st, no, feas_tol)[1])


def _dual_run(ss: SiteSet, c: _DualCarry, x: jax.Array, limit) -> _DualCarry:
    """Dual simplex pivots from carry ``c`` until optimal, stuck, or ``c.st.pivots == limit``.

    Running to ``limit`` a and then on to ``limit`` b gives the same carry, bit for bit, as
    running to b at once: the batched solver relies on it so that a lane's result never depends
    on which stage of compaction it was finished in.
    """
    N = ss.A.shape[1]
    feas_tol, piv_tol, tols = _tols(ss.A.dtype)
    b = _rhs(x)

    def cond(c):
        return c.go & (c.st.pivots < limit)

    def body(c):
        st, degen, bland, _ = c
        r, _ = _dual_leaving(st, bland, feas_tol)
        alpha = _vm(st.Binv[r], ss.A)
        elig = ss.allowed & ~_basic_mask(st, N) & (alpha < -piv_tol)
        ratios = _lex_clamp(st.D, tols) / jnp.where(elig, -alpha, 1.0)
        q = _lex_argmin(ratios, elig, tols, bland)
        ok = jnp.any(elig)  # always true for x in the cube: virtual vertices keep it feasible
        col = _mv(st.Binv, ss.A[:, q])
        new = _pivot(ss, st, r, q, col, b)
        st = jax.tree.map(lambda a, o: jnp.where(ok, a, o), new, st)
        flat = jnp.all(ratios[:, q] <= jnp.asarray(tols, ratios.dtype))
        degen = jnp.where(flat, degen + 1, 0)
        bland = bland | (degen >= 2)
        return _DualCarry(st, degen, bland, ok & _dual_leaving(st, bland, feas_tol)[1])

    return jax.lax.while_loop(cond, body, c)


def _dual_result(ss: SiteSet, c: _DualCarry) -> LPState:
    # Converged means primal feasible: a lane can also stop because no column may enter, which
    # exact arithmetic rules out but rounding on flat site sets does not.
    feas_tol = _tols(ss.A.dtype)[0]
    return c.st._replace(converged=~c.go & jnp.all(c.st.xB >= -feas_tol))


def solve_dual(ss: SiteSet, st: LPState, x: jax.Array, max_pivots: int = _MAX_DUAL_PIVOTS) -> LPState:
    """Warm solve for query x from a dual-feasible basis (any optimal basis of this site set)."""
    return _dual_result(ss, _dual_run(ss, _dual_start(ss, st, x), x, max_pivots))


def weights(ss: SiteSet, st: LPState, x: jax.Array) -> jax.Array:
    """Memberships (K,) of query x from its optimal basis: real weights, renormalised, duplicates
    shared equally. Differentiable in x (the basis is held fixed)."""
    return _weights(ss, st.basis, st.Binv, x)


def _weights(ss: SiteSet, basis, Binv, x):
    K = ss.rep.shape[0]
    b = _rhs(x)
    Binv = jax.lax.stop_gradient(Binv)
    # One step of iterative refinement: cheap, and it removes the drift of the updated inverse.
    xB = _mv(Binv, b)
    xB = xB + _mv(Binv, b - _mv(ss.A[:, basis], xB))
    w = jnp.where(basis < K, jnp.maximum(xB, 0.0), 0.0)
    # One-hot sums rather than a scatter: scatters are slow under vmap on XLA:CPU.
    mu = fsum(jnp.where(basis[None, :] == jnp.arange(K)[:, None], w[None, :], 0.0), 1)
    mu = mu / jnp.maximum(fsum(mu), jnp.finfo(w.dtype).tiny)
    return mu[ss.rep] * ss.share


def basic_weights(ss: SiteSet, st: LPState, x: jax.Array) -> jax.Array:
    """The weights (n+1,) of the basis columns ``st.basis`` for query x: what :func:`weights`
    scatters onto the sites, before the scatter (0 on virtual vertices). Differentiable in x.

    Paired with :func:`grouped` coefficients this gives a rule base's output from n + 1 rows
    instead of K, the cheap path of closed-loop rollouts.
    """
    K = ss.rep.shape[0]
    b = _rhs(x)
    Binv = jax.lax.stop_gradient(st.Binv)
    xB = _mv(Binv, b)
    xB = xB + _mv(Binv, b - _mv(ss.A[:, st.basis], xB))  # one refinement step, as in weights
    w = jnp.where(st.basis < K, jnp.maximum(xB, 0.0), 0.0)
    return w / jnp.maximum(fsum(w), jnp.finfo(w.dtype).tiny)


def grouped(ss: SiteSet, values: jax.Array) -> jax.Array:
    """Per-site values (K, ...) averaged over each duplicate group onto its representative
    site (the one the basis can hold), so ``basic_weights @ grouped[basis]`` equals
    ``weights @ values``."""
    K = ss.rep.shape[0]
    to_rep = jnp.where(ss.rep[None, :] == jnp.arange(K)[:, None], ss.share[None, :], 0.0)  # (rep, site)
    to_rep = to_rep.astype(values.dtype).reshape(to_rep.shape + (1,) * (values.ndim - 1))
    return fsum(to_rep * values[None], 1)


def _take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def _compact_round(tree, todo, M: int, run):
    """``run(lanes, idx)`` on a batch of M lanes, the unfinished (``todo``) ones first, scattered
    back. Lanes pulled in only to fill the batch are finished, so ``run`` leaves them as they are
    (a resumable solver's loop does not start for them)."""
    idx = jnp.argsort(~todo)[:M]  # stable: unfinished lanes in order
    return jax.tree.map(lambda a, b: a.at[idx].set(b), tree, run(_take(tree, idx), idx))


def _finish_lanes(tree, todo, M: int, many: int, run):
    """Runs every unfinished lane (``todo(tree)``) to the end, M lanes per round; when more than
    ``many`` rounds would be needed, all lanes at once (``run(tree, None)``): finishing them M at
    a time would serialise the batch. Each lane's result is the same either way."""

    def rounds():
        return jax.lax.while_loop(lambda t: jnp.any(todo(t)), lambda t: _compact_round(t, todo(t), M, run), tree)

    return jax.lax.cond(jnp.sum(todo(tree)) > many * M, lambda: run(tree, None), rounds)


def solve_dual_batch(ss: SiteSet, st: LPState, x: jax.Array, first_cap: int = 0,
                     stages: tuple = ((2, 1), (4, 2), (8, 3), (16, 4)), last: int = 32) -> LPState:
    """:func:`solve_dual` for a batch (leading axis B of ss, st, x), without lock-step waste.

    Under vmap a ``while_loop`` runs until its slowest lane is done: in a closed loop a step
    needs ~0.7 pivots on average but ~8-12 for the worst of a few thousand lanes, and a pivot
    costs ~1 us per lane on XLA:CPU. So every lane gets ``first_cap`` pivots (0: just the
    feasibility test, enough for ~70% of closed-loop steps); then, for each ``(div, cap)`` of
    ``stages``, the unfinished lanes (gathered first) continue in a batch of ``B // div`` for
    ``cap`` more pivots; whatever is left is finished ``B // last`` lanes at a time until no
    lane is left (or all at once when more than four such rounds would be needed). The default
    stages fit the pivot counts of closed loops with evolved plant controllers (28% of steps
    pivot, 8% more than twice, 2% more than seven times, 0.5% more than nine): 3.1 us per
    lane-step there against 5.5 for stages ((2, 1), (4, 2), (16, 4)) and last 64, and 10 for a
    plain vmap (random controllers).

    Every lane's result is :func:`solve_dual`'s for that lane alone, bit for bit (pivot counts
    included): a stage resumes a lane's solver state exactly (:func:`_dual_run`), so which
    stage finishes a lane, and hence the batch around it, changes nothing.
    """
    B = x.shape[0]

    def todo(c):
        return c.go & (c.st.pivots < _MAX_DUAL_PIVOTS)

    def run_for(cap):
        def run(c, idx):
            s, q = (ss, x) if idx is None else (_take(ss, idx), x[idx])
            return jax.vmap(_dual_run)(s, c, q, jnp.minimum(c.st.pivots + cap, _MAX_DUAL_PIVOTS))

        return run

    c = jax.vmap(_dual_start)(ss, st, x)
    c = run_for(first_cap)(c, None)
    for div, cap in stages:
        c = _compact_round(c, todo(c), max(1, B // div), run_for(cap))
    # Wild batches (diverging loops, random initial populations) can leave far more than
    # B // last lanes: beyond four rounds' worth, all go at once.
    c = _finish_lanes(c, todo, max(1, B // last), 4, run_for(_MAX_DUAL_PIVOTS))
    return jax.vmap(_dual_result)(ss, c)


def build_anchors(ss: SiteSet, sites: jax.Array, active: jax.Array) -> Anchors:
    """One anchor per active site, pulled slightly towards the sites' centroid, solved cold."""
    active = active.astype(bool)
    w = active.astype(sites.dtype)
    centroid = vecmat(w, sites) / jnp.maximum(fsum(w), 1.0)
    # Inside the hull (a convex combination), off every face generically, close to its site.
    points = 0.93 * sites + 0.07 * centroid
    solved = jax.vmap(lambda p: solve_primal(ss, p))(points)
    states = jax.vmap(lambda bs, p: refactor(ss, bs, p))(solved.basis, points)  # exact prices
    tableaux = jax.vmap(lambda Bi: _mm(Bi, ss.A))(states.Binv)
    return Anchors(points=points, valid=active & solved.converged, states=states, tableaux=tableaux)


class _Tableau(NamedTuple):
    """Carry of the fast dual simplex on the tableau ``T = Binv A`` (see :func:`solve_from_anchors`)."""

    basis: jax.Array  # (n+1,) int32
    T: jax.Array  # (n+1, N)
    xB: jax.Array  # (n+1,)
    D: jax.Array  # (3, N)
    pivots: jax.Array  # () int32; set to the cap when a lane gets stuck
    degen: jax.Array  # () int32 consecutive non-improving pivots
    bland: jax.Array  # () bool


def _virtual_inverse(ss: SiteSet):
    # The virtual vertices' columns of the tableau are Binv V, so Binv = (Binv V) V^-1.
    m = ss.A.shape[0]
    return _inv(ss.A[:, -m:])


def _tableau_start(ss: SiteSet, anchors: Anchors, x) -> tuple[_Tableau, LPState]:
    d = fsum((anchors.points - x) ** 2, 1)
    i = jnp.argmin(jnp.where(anchors.valid, d, jnp.inf))
    start = jax.tree.map(lambda a: a[i], anchors.states)
    T = anchors.tableaux[i]
    m = start.basis.shape[0]
    xB = _mv(_mm(T[:, -m:], _virtual_inverse(ss)), _rhs(x))
    z = jnp.zeros((), jnp.int32)
    return _Tableau(start.basis, T, xB, start.D, z, z, jnp.zeros((), bool)), start


def _tableau_run(ss: SiteSet, tab: _Tableau, cap: int) -> _Tableau:
    """Dual simplex pivots with rank-1 tableau updates only, until feasible or ``cap`` pivots.

    No inverse refresh and no price recompute: cheap, but it may drift in float32, so
    :func:`_tableau_finish` verifies the result with exact prices.
    """
    N = ss.A.shape[1]
    m = tab.basis.shape[0]
    feas_tol, piv_tol, tols = _tols(ss.A.dtype)
    eye = jnp.eye(m, dtype=tab.T.dtype)

    def cond(t):
        return jnp.any(t.xB < -feas_tol) & (t.pivots < cap)

    def body(t):
        neg = t.xB < -feas_tol
        r = jnp.where(t.bland, jnp.argmin(jnp.where(neg, t.basis, jnp.iinfo(jnp.int32).max)), jnp.argmin(t.xB))
        alpha = t.T[r]
        elig = ss.allowed & ~_is_basic(t.basis, N) & (alpha < -piv_tol)
        ratios = _lex_clamp(t.D, tols) / jnp.where(elig, -alpha, 1.0)
        q = _lex_argmin(ratios, elig, tols, t.bland)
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
            pivots=jnp.where(ok, t.pivots + 1, _MAX_DUAL_PIVOTS),
            degen=degen,
            bland=t.bland | (degen >= 2),
        )
        return new

    return jax.lax.while_loop(cond, body, tab)


def _tableau_finish(ss: SiteSet, tab: _Tableau, start: LPState, x) -> LPState:
    """Re-prices the tableau's basis exactly; lanes that are not optimal are redone carefully."""
    N = ss.A.shape[1]
    m = tab.basis.shape[0]
    feas_tol, _, tols = _tols(ss.A.dtype)
    b = _rhs(x)
    Binv = _mm(tab.T[:, -m:], _virtual_inverse(ss))
    B = ss.A[:, tab.basis]
    Binv = _mm(Binv, 2.0 * jnp.eye(m, dtype=B.dtype) - _mm(B, Binv))
    D = _clean(ss, tab.basis, ss.C - _mm(_mm(ss.C[:, tab.basis], Binv), ss.A))
    xB = _mv(Binv, b)
    dual_ok = ~jnp.any(_lex_negative(D, ss.allowed & ~_is_basic(tab.basis, N), tols)[-1])
    optimal = jnp.all(xB >= -feas_tol) & dual_ok & (tab.pivots < _MAX_DUAL_PIVOTS)
    fast = LPState(tab.basis, Binv, xB, D, jnp.ones((), bool), tab.pivots)
    retry = jax.tree.map(lambda f, a: jnp.where(optimal, f, a), fast, start)
    st = solve_dual(ss, retry, x)  # no pivot at all for lanes already optimal
    return st._replace(pivots=jnp.where(optimal, tab.pivots, tab.pivots + st.pivots))


def _primal_fallback(ss: SiteSet, st: LPState, x) -> LPState:
    """Last resort for a lane the dual method could not finish: the primal method from scratch."""
    cold = solve_primal(ss, x, enabled=~st.converged)
    out = jax.tree.map(lambda c, d: jnp.where(st.converged, d, c), cold, st)
    return out._replace(pivots=jnp.where(st.converged, st.pivots, st.pivots + cold.pivots))



def solve_from_anchors(ss: SiteSet, anchors: Anchors, x: jax.Array) -> LPState:
    """Cold solve of one query: dual simplex from the nearest anchor's basis.

    A cheap tableau pass does the pivots; its basis is then re-priced exactly (fresh inverse,
    fresh reduced costs) and accepted only if it is optimal by the same tests as
    :func:`solve_dual`. Lanes that fail (drift, iteration cap) are solved again from the anchor
    with the careful method, so results are those of :func:`solve_dual` either way.
    """
    tab, start = _tableau_start(ss, anchors, x)
    st = _tableau_finish(ss, _tableau_run(ss, tab, _MAX_DUAL_PIVOTS), start, x)
    st = jax.lax.cond(st.converged, lambda: st, lambda: _primal_fallback(ss, st, x))
    # Without a valid anchor (fewer than n + 1 sites, say) fall back to the primal method.
    return jax.lax.cond(jnp.any(anchors.valid), lambda: st, lambda: solve_primal(ss, x))


def _solve_chunk(ss: SiteSet, anchors: Anchors, qs: jax.Array, first_cap: int = 5) -> LPState:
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
    feas_tol = _tols(ss.A.dtype)[0]

    def todo(tab):
        return jnp.any(tab.xB < -feas_tol, axis=1) & (tab.pivots < _MAX_DUAL_PIVOTS)

    run = lambda tab, idx: jax.vmap(lambda t: _tableau_run(ss, t, _MAX_DUAL_PIVOTS))(tab)  # noqa: E731
    tab = _finish_lanes(tab, todo, max(1, Q // 4), 2, run)
    st = jax.vmap(lambda t, s0, q: _tableau_finish(ss, t, s0, q))(tab, start, qs)
    # Chunk-level branch: the fallback's set-up is only paid by chunks that need it.
    fallback = jax.vmap(lambda s, q: _primal_fallback(ss, s, q))
    st = jax.lax.cond(jnp.all(st.converged), lambda: st, lambda: fallback(st, qs))
    primal = lambda: jax.vmap(lambda q: solve_primal(ss, q))(qs)  # noqa: E731
    return jax.lax.cond(jnp.any(anchors.valid), lambda: st, primal)


def membership_info(sites, active, x, *, chunk: int = 1024):
    """Like :func:`membership`, also returning :class:`Info` (convergence flag, pivot counts)."""
    if not isinstance(chunk, (int, np.integer)) or chunk < 2:
        raise ValueError(f"chunk must be an int >= 2, got {chunk!r}")
    sites, active, x = _check(sites, active, x)
    return _membership_info(sites, active, x, chunk)


@functools.partial(jax.jit, static_argnums=3)
def _membership_info(sites, active, x, chunk):
    # Jitted here so that eager callers compile once per shape; inside a caller's jit it inlines.
    n = sites.shape[1]
    batch = x.shape[:-1]
    flat = x.reshape((-1, n))

    def solve(qs):
        st = _solve_chunk(ss, anchors, qs)
        return jax.vmap(lambda s, q: weights(ss, s, q))(st, qs), st.converged, st.pivots

    Q = flat.shape[0]
    if Q == 1:
        # A batch of one is squeezed away and compiled with other fusions (fused multiply-adds
        # round differently): a lone query is solved as two, so that it gets the bits it gets
        # in any batch.
        mu, info = first(_membership_info(sites, active, twice(flat), chunk))
        return mu.reshape(batch + mu.shape[1:]), Info(info.converged.reshape(batch), info.pivots.reshape(batch))
    ss = build(sites, active)
    anchors = build_anchors(ss, sites, active)
    if Q > chunk:
        pad = (-Q) % chunk
        padded = jnp.concatenate([flat, jnp.broadcast_to(flat[-1:], (pad, n))]) if pad else flat
        mu, conv, piv = jax.lax.map(solve, padded.reshape((-1, chunk, n)))
        mu, conv, piv = mu.reshape((-1, mu.shape[-1]))[:Q], conv.reshape(-1)[:Q], piv.reshape(-1)[:Q]
    else:
        mu, conv, piv = solve(flat)
    K = sites.shape[0]
    return mu.reshape(batch + (K,)), Info(conv.reshape(batch), piv.reshape(batch))


def membership(sites, active, x, *, chunk: int = 1024):
    """Memberships of queries ``x`` in the rules whose sites are ``sites``.

    Args:
      sites: (K, n) site coordinates in the unit cube ``[0, 1]^n``. K is a capacity.
      active: (K,) bool mask; inactive sites get membership exactly 0.
      x: (..., n) queries. Coordinates are clipped to the unit cube first.
      chunk: queries solved together per step of ``lax.map`` for large batches.

    Returns:
      (..., K) memberships: non-negative, summing to 1, 1 at a site's own position. Inside the
      convex hull of the active sites they are the barycentric coordinates in the Delaunay
      simplex containing the query (ties on co-spherical sites are split as the module
      docstring says). Outside the hull the query is written with the least possible weight on
      the bounding simplex's virtual vertices, and the real-site part of that combination is
      renormalised to sum to 1: a continuous extension that reduces to the hull's own
      memberships on its boundary.

    Example:
      >>> import jax.numpy as jnp
      >>> sites = jnp.array([[0., 0.], [1., 0.], [0., 1.], [1., 1.]])
      >>> mu = membership(sites, jnp.ones(4, bool), jnp.array([0.25, 0.25]))
      >>> float(mu.sum())
      1.0
    """
    return membership_info(sites, active, x, chunk=chunk)[0]


def _check(sites, active, x):
    """Shape, dtype and finiteness checks at the public API (value checks outside jit only)."""
    # Values are checked only for concrete inputs, decided before any jnp call: inside a trace
    # even jnp ops on constants give tracers.
    concrete = {name: not isinstance(v, jax.core.Tracer) for name, v in (("sites", sites), ("x", x))}
    raw = {"sites": sites, "x": x}
    sites = jnp.asarray(sites)
    if not jnp.issubdtype(sites.dtype, jnp.floating):
        sites = sites.astype(jnp.result_type(float))
    x = jnp.asarray(x, sites.dtype)
    active = jnp.asarray(active)
    if sites.ndim != 2:
        raise ValueError(f"sites must have shape (K, n), got {sites.shape}")
    K, n = sites.shape
    if n < 1 or K < 1:
        raise ValueError(f"sites must have shape (K, n) with K, n >= 1, got {sites.shape}")
    if active.shape != (K,):
        raise ValueError(f"active must have shape ({K},) to match sites {sites.shape}, got {active.shape}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"x must have shape (..., {n}) to match sites {sites.shape}, got {x.shape}")
    for name in ("sites", "x"):
        if concrete[name] and not np.all(np.isfinite(np.asarray(raw[name], np.float64))):
            raise ValueError(f"{name} contains NaN or inf")
    if concrete["sites"]:
        s = np.asarray(raw["sites"], np.float64)
        if np.any((s < 0) | (s > 1)):
            raise ValueError("sites must lie in the unit cube [0, 1]^n (normalise inputs first)")
    return sites, active.astype(bool), x


def track(ss: SiteSet, st: LPState, xs: jax.Array, block: int = 32):
    """Warm-started memberships along a known sequence of queries xs (T, n), one site set.

    Consecutive queries of a smooth trajectory mostly share their Delaunay simplex, so rather
    than stepping one query at a time we test a whole block of queries against the current
    basis at once, keep it for the leading run of feasible queries and dual-pivot only at the
    first query that leaves the simplex. A block then costs (basis changes + 1) sequential
    iterations instead of ``block``. The basis inverse is rebuilt from scratch at every block
    start so rounding cannot drift over long trajectories.

    Args:
      ss: prepared site set (:func:`build`).
      st: an optimal basis of this site set, e.g. ``solve_primal(ss, xs[0])``.
      xs: (T, n) queries.
      block: queries tested together.

    Returns:
      (mu (T, K), final LPState, Info with per-step converged/pivots (T,)).
    """
    T, n = xs.shape
    R = max(1, min(block, T))
    pad = (-T) % R
    xs_p = jnp.concatenate([xs, jnp.broadcast_to(xs[-1:], (pad, n))]) if pad else xs
    feas_tol = _tols(ss.A.dtype)[0]
    steps = jnp.arange(R)

    def one_block(st, xb):
        st = refactor(ss, st.basis, xb[0])
        b_all = jax.vmap(_rhs)(xb)  # (R, n+1)

        def cond(c):
            return c[1] < R

        def body(c):
            st, t0, bases, Binvs, conv, piv = c
            xB_all = matvec(st.Binv[None], b_all)  # (R, n+1)
            bad = jnp.any(xB_all < -feas_tol, axis=1) & (steps >= t0)
            t_bad = jnp.where(jnp.any(bad), jnp.argmax(bad), R)
            keep = (steps >= t0) & (steps < t_bad)
            bases = jnp.where(keep[:, None], st.basis, bases)
            Binvs = jnp.where(keep[:, None, None], st.Binv, Binvs)
            tb = jnp.minimum(t_bad, R - 1)
            new = solve_dual(ss, st, xb[tb])
            hit = (steps == tb) & (t_bad < R)
            bases = jnp.where(hit[:, None], new.basis, bases)
            Binvs = jnp.where(hit[:, None, None], new.Binv, Binvs)
            conv = jnp.where(hit, new.converged, conv)
            piv = jnp.where(hit, new.pivots, piv)
            st = jax.tree.map(lambda a, o: jnp.where(t_bad < R, a, o), new, st)
            return st, t_bad + 1, bases, Binvs, conv, piv

        m = st.basis.shape[0]
        init = (st, jnp.zeros((), jnp.int32), jnp.zeros((R, m), jnp.int32), jnp.zeros((R, m, m), st.Binv.dtype),
                jnp.ones((R,), bool), jnp.zeros((R,), jnp.int32))
        st, _, bases, Binvs, conv, piv = jax.lax.while_loop(cond, body, init)
        mu = jax.vmap(lambda bs, Bi, x: _weights(ss, bs, Bi, x))(bases, Binvs, xb)
        return st, (mu, conv, piv)

    st, (mu, conv, piv) = jax.lax.scan(one_block, st, xs_p.reshape((-1, R, n)))
    K = ss.rep.shape[0]
    mu, conv, piv = mu.reshape((-1, K))[:T], conv.reshape(-1)[:T], piv.reshape(-1)[:T]
    return mu, st, Info(conv, piv)


def membership_trajectory(sites, active, xs, *, block: int = 32):
    """Memberships (T, K) along a trajectory xs (T, n), warm-started step to step.

    Gives the same memberships as :func:`membership` on each query, faster on smooth
    trajectories. Returns (mu, Info).
    """
    sites, active, xs = _check(sites, active, xs)
    if xs.ndim != 2:
        raise ValueError(f"xs must have shape (T, n), got {xs.shape}")
    return _membership_trajectory(sites, active, xs, block)


@functools.partial(jax.jit, static_argnums=3)
def _membership_trajectory(sites, active, xs, block):
    ss = build(sites, active)
    mu, _, info = track(ss, solve_primal(ss, xs[0]), xs, block)
    return mu, info
