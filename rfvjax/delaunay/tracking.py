"""Warm-started memberships along a known trajectory of queries, a block of steps at a time."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfvjax.delaunay.basis import refactor
from rfvjax.delaunay.lp import Info, LPState, SiteSet, rhs, tolerances
from rfvjax.delaunay.readout import basis_memberships
from rfvjax.delaunay.simplex import recover, solve_dual, virtual_start
from rfvjax.ordered import matvec

__all__ = ["track"]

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
    feas_tol = tolerances(ss.A.dtype)[0]
    steps = jnp.arange(R)
    start = virtual_start(ss)  # the cold fallback's start, once: under vmap it runs at every basis change

    def one_block(st, xb):
        st = refactor(ss, st.basis, xb[0])
        b_all = jax.vmap(rhs)(xb)  # (R, n+1)

        def cond(c):
            return c[1] < R

        def body(c):
            st, t0, bases, Binvs, conv, piv = c
            xB_all = matvec(st.Binv[None], b_all)  # (R, n+1)
            bad = jnp.any(xB_all < -feas_tol, axis=1) & (steps >= t0)
            t_bad = jnp.where(jnp.any(bad), jnp.argmax(bad), R).astype(jnp.int32)  # int64 under jax_enable_x64
            keep = (steps >= t0) & (steps < t_bad)
            bases = jnp.where(keep[:, None], st.basis, bases)
            Binvs = jnp.where(keep[:, None, None], st.Binv, Binvs)
            tb = jnp.minimum(t_bad, R - 1)
            new = recover(ss, solve_dual(ss, st, xb[tb]), xb[tb], start)  # cold where the warm solve failed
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
        mu = jax.vmap(lambda bs, Bi, x: basis_memberships(ss, bs, Bi, x))(bases, Binvs, xb)
        return st, (mu, conv, piv)

    st, (mu, conv, piv) = jax.lax.scan(one_block, st, xs_p.reshape((-1, R, n)))
    K = ss.rep.shape[0]
    mu, conv, piv = mu.reshape((-1, K))[:T], conv.reshape(-1)[:T], piv.reshape(-1)[:T]
    return mu, st, Info(conv, piv)
