"""Basis arithmetic shared by every solver: small inverses, refactoring, one pivot, and the
lexicographic pricing tests with their tolerances."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfvjax.delaunay.lp import LPState, SiteSet, rhs
from rfvjax.ordered import matmul, matvec

__all__ = ["inverse", "refactor", "pivot", "clean_prices", "is_basic", "lex_argmin", "lex_negative", "lex_clamp",
           "dual_feasible"]

# Small products as fixed-order multiply-and-add (rfvjax.ordered): under vmap XLA:CPU turns
# jnp.dot on 7x7 blocks into batched GEMM calls with a large fixed cost each, and a reduction's
# order of addition would depend on the batch; these fuse into plain loops and give every lane
# the same bits in any batch.


def clean_prices(ss: SiteSet, basis, D):
    # Basic columns have zero reduced cost by definition; pin them against drift. And once no
    # virtual vertex is basic the virtual level's prices (least-virtual's first level) are
    # exactly its costs: rounding would otherwise leave tiny values that confuse the
    # lexicographic tests in float32.
    K = ss.rep.shape[0]
    if ss.C.shape[0] == 3:
        D = jnp.concatenate([jnp.where(jnp.all(basis < K), ss.C[0], D[0])[None], D[1:]])
    return jnp.where(is_basic(basis, D.shape[1]), 0.0, D)


def inverse(B: jax.Array) -> jax.Array:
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
    Binv = inverse(ss.A[:, basis])
    D = ss.C - matmul(matmul(ss.C[:, basis], Binv), ss.A)
    return LPState(
        basis=basis.astype(jnp.int32),
        Binv=Binv,
        xB=matvec(Binv, rhs(x)),
        D=clean_prices(ss, basis, D),
        converged=jnp.ones((), bool),
        pivots=jnp.zeros((), jnp.int32),
    )


def pivot(ss: SiteSet, st: LPState, r, q, col, b) -> LPState:
    """Basis change: column q enters in row r; col = Binv @ A[:, q]."""
    piv = col[r]
    row_r = st.Binv[r]
    Binv = st.Binv - jnp.outer(col - jax.nn.one_hot(r, col.shape[0], dtype=col.dtype), row_r) / piv
    basis = jnp.where(jnp.arange(st.basis.shape[0]) == r, q, st.basis).astype(jnp.int32)
    # One Newton-Schulz step keeps the updated inverse at working precision, and prices are
    # recomputed from it rather than updated: in float32 accumulated update errors exceed the
    # tie tolerance and different queries would then break co-spherical ties differently.
    B = ss.A[:, basis]
    Binv = matmul(Binv, 2.0 * jnp.eye(B.shape[0], dtype=B.dtype) - matmul(B, Binv))
    D = ss.C - matmul(matmul(ss.C[:, basis], Binv), ss.A)
    return st._replace(basis=basis, Binv=Binv, xB=matvec(Binv, b), D=clean_prices(ss, basis, D), pivots=st.pivots + 1)


def lex_argmin(V, mask, tols, bland):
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


def lex_negative(D, mask, tols):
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


def dual_feasible(ss: SiteSet, D, tols):
    """Whether prices ``D`` from :func:`clean_prices` are lexicographically non-negative on every
    column that may enter. Basic columns need no mask: their prices are pinned to exactly 0."""
    return ~jnp.any(lex_negative(D, ss.allowed, tols)[-1])


def lex_clamp(D, tols):
    """Removes rounding noise that makes a lexicographically non-negative price look negative.

    A level is clamped at 0 only where all earlier levels are zero: a column with a positive
    lifted price may well have a negative tie-break price, and the ratio test needs its value.
    """
    rows, tie = [], jnp.ones(D.shape[1:], bool)
    for lvl in range(D.shape[0]):
        rows.append(jnp.where(tie, jnp.maximum(D[lvl], 0.0), D[lvl]))
        tie = tie & (jnp.abs(D[lvl]) <= tols[lvl])
    return jnp.stack(rows)


def is_basic(basis, N: int):
    return jnp.any(jnp.arange(N)[:, None] == basis[None, :], axis=1)
