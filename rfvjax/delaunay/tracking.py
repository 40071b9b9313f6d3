"""Warm-started memberships along a known trajectory of queries, a block of steps at a time."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from rfvjax.delaunay.basis import refactor
from rfvjax.delaunay.compaction import compact_round, take, where_lanes
from rfvjax.delaunay.lp import Info, LPState, SiteSet, rhs, tolerances
from rfvjax.delaunay.readout import basis_memberships
from rfvjax.delaunay.simplex import recover, solve_dual, virtual_start
from rfvjax.ordered import matvec

__all__ = ["track"]


class _Path(NamedTuple):
    """A trajectory's optimal bases, step by step, and the state after its last step."""

    basis: jax.Array  # (T, n+1) int32
    Binv: jax.Array  # (T, n+1, n+1)
    converged: jax.Array  # (T,) bool
    pivots: jax.Array  # (T,) int32
    last: LPState


def track(ss: SiteSet, st: LPState, xs: jax.Array, block: int = 32):
    """Warm-started memberships along a known sequence of queries xs (T, n), one site set.

    Consecutive queries of a smooth trajectory mostly share their Delaunay simplex, so rather
    than stepping one query at a time we test a whole block of queries against the current
    basis at once, keep it for the leading run of feasible queries and dual-pivot only at the
    first query that leaves the simplex. A block then costs (basis changes + 1) sequential
    iterations instead of ``block``. The basis inverse is rebuilt from scratch at every block
    start so rounding cannot drift over long trajectories.

    Under ``jax.vmap`` (a population of site sets, each with its trajectory) the search has a
    batching rule of its own (:func:`_search_lanes`): every lane goes through its blocks at its
    own pace instead of all lanes waiting, block by block, for the one with the most basis
    changes. Each lane gets the bits it gets alone.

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
    # The search has no gradient (a basis and a held-fixed inverse): its inputs are cut from
    # autodiff, which its batching rule (custom_vmap) does not support in reverse mode, and
    # the memberships' gradients come from the readout.
    path = _searcher(R)(*jax.lax.stop_gradient((ss, st, xs_p)))
    mu = jax.vmap(lambda bs, Bi, x: basis_memberships(ss, bs, Bi, x))(path.basis, path.Binv, xs_p)
    return mu[:T], path.last, Info(path.converged[:T], path.pivots[:T])


def _searcher(R: int):
    # A new custom_vmap per call, not a cached one: callers (and a test) may swap this module's
    # solver functions between traces, and the rule must see the ones current at trace time.
    @jax.custom_batching.custom_vmap
    def search(ss, st, xs):
        return _search(ss, st, xs, R)

    @search.def_vmap
    def rule(axis_size, in_batched, ss, st, xs):
        args = jax.tree.map(lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape), (ss, st, xs),
                            tuple(in_batched))
        if axis_size == 1:  # a batch of one is compiled as no batch: run the lone search
            path = jax.vmap(lambda s, t, x: _search(s, t, x, R))(*args)
        else:
            path = _search_lanes(*args, R)
        return path, jax.tree.map(lambda _: True, path)

    return search


def _start_block(ss, st, xb):
    return refactor(ss, st.basis, xb[0])


def _next_change(ss, st, xb, t0, start):
    """One iteration of a block: the first step at or after t0 that leaves the basis ``st``
    (R if none), and the basis solved there (warm, redone cold if that failed)."""
    R = xb.shape[0]
    feas_tol = tolerances(ss.A.dtype)[0]
    steps = jnp.arange(R)
    xB_all = matvec(st.Binv[None], jax.vmap(rhs)(xb))  # (R, n+1)
    bad = jnp.any(xB_all < -feas_tol, axis=1) & (steps >= t0)
    t_bad = jnp.where(jnp.any(bad), jnp.argmax(bad), R).astype(jnp.int32)  # int64 under jax_enable_x64
    tb = jnp.minimum(t_bad, R - 1)
    return t_bad, recover(ss, solve_dual(ss, st, xb[tb]), xb[tb], start)


def _search(ss, st, xs, R) -> _Path:
    """One trajectory, block after block (a ``scan``), each block a ``while_loop`` over its
    basis changes."""
    n = xs.shape[1]
    steps = jnp.arange(R)
    start = virtual_start(ss)  # the cold fallback's start, once: under vmap it runs at every basis change

    def one_block(st, xb):
        st = _start_block(ss, st, xb)

        def body(c):
            st, t0, bases, Binvs, conv, piv = c
            t_bad, new = _next_change(ss, st, xb, t0, start)
            keep = (steps >= t0) & (steps < t_bad)
            bases = jnp.where(keep[:, None], st.basis, bases)
            Binvs = jnp.where(keep[:, None, None], st.Binv, Binvs)
            hit = (steps == jnp.minimum(t_bad, R - 1)) & (t_bad < R)
            bases = jnp.where(hit[:, None], new.basis, bases)
            Binvs = jnp.where(hit[:, None, None], new.Binv, Binvs)
            conv = jnp.where(hit, new.converged, conv)
            piv = jnp.where(hit, new.pivots, piv)
            st = jax.tree.map(lambda a, o: jnp.where(t_bad < R, a, o), new, st)
            return st, t_bad + 1, bases, Binvs, conv, piv

        m = st.basis.shape[0]
        init = (st, jnp.zeros((), jnp.int32), jnp.zeros((R, m), jnp.int32), jnp.zeros((R, m, m), st.Binv.dtype),
                jnp.ones((R,), bool), jnp.zeros((R,), jnp.int32))
        st, _, bases, Binvs, conv, piv = jax.lax.while_loop(lambda c: c[1] < R, body, init)
        return st, (bases, Binvs, conv, piv)

    last, (bases, Binvs, conv, piv) = jax.lax.scan(one_block, st, xs.reshape((-1, R, n)))
    m = bases.shape[-1]
    return _Path(bases.reshape((-1, m)), Binvs.reshape((-1, m, m)), conv.reshape(-1), piv.reshape(-1), last)


class _Lanes(NamedTuple):
    st: LPState  # each lane's current basis
    blk: jax.Array  # (P,) the block each lane is in (nb: done)
    t0: jax.Array  # (P,) the first step of that block not yet placed
    fresh: jax.Array  # (P,) the block has not started (its inverse is not yet rebuilt)
    dirty: jax.Array  # (P,) the basis changed since its inverse was last rebuilt
    n_ev: jax.Array  # (P,) events recorded
    ev_step: jax.Array  # (P, E) the step from which each event's basis holds (Tp: unused)
    ev_basis: jax.Array  # (P, E, n+1)
    ev_Binv: jax.Array  # (P, E, n+1, n+1)
    conv: jax.Array  # (P, Tp)
    piv: jax.Array  # (P, Tp)


def _search_lanes(ss, st, xs, R) -> _Path:
    """:func:`_search` for P lanes (the leading axis of every argument), without lock step.

    Under a plain vmap of :func:`_search` every block runs until the lane with the most basis
    changes in it is done (5.4 iterations a block where a lane needs 2.0 on average, 50 site
    sets x 2,000 steps, K = 32, n = 6). Here one ``while_loop`` runs every lane through all its
    blocks: an iteration starts a lane's next block where it finished one, so the loop runs as
    long as the lane with the most iterations in all (161 against 341 there). A lane's
    iterations are :func:`_search`'s, in its order, on the same values, so each lane gets the
    bits it gets alone.

    A lane's bases are recorded as events (a block's start, a basis change) written into
    fixed-capacity tables in place, one slot a lane and event: carrying every step's basis
    through a vmapped loop would copy it all at every iteration. Each step then reads the last
    event at or before it. Block starts rebuild only the lanes whose basis changed since their
    last rebuild, half the lanes at a time: the others' inverse and prices already are a
    rebuild's. Alternated against the plain vmap in one process, 1.18-1.23x on the shape above
    (``benchmarks/RESULTS.md``): an iteration costs more than a lock-step one (its gathers and
    writes), and the loop is still bound by XLA:CPU's per-kernel overhead, not arithmetic.
    """
    P, Tp, n = xs.shape
    nb = Tp // R
    E = nb + Tp  # a start per block, at most one change per step
    m = st.basis.shape[-1]
    blocks = xs.reshape((P, nb, R, n))
    start = jax.vmap(virtual_start)(ss)
    lanes = jnp.arange(P)
    i32 = lambda a: jnp.asarray(a, jnp.int32)  # noqa: E731  (int64 under jax_enable_x64 otherwise)

    M = max(2, P // 2)  # lanes rebuilt together; never a gathered batch of one (see compaction)

    def rebuild(st, xb, need):
        """The block start's fresh inverse for the lanes that ``need`` it, M at a time; returns
        the new states and the lanes that got one."""
        if M >= P:
            return where_lanes(need, jax.vmap(_start_block)(ss, st, xb), st), need
        def run(sub, idx):  # lanes pulled in only to fill the batch keep their state
            fresh_st = jax.vmap(_start_block)(take(ss, idx), sub, xb[idx])
            return where_lanes(need[idx], fresh_st, sub)

        # The gathered lanes are the first M that need it (compaction.flagged_first).
        return compact_round(st, need, M, run), need & (jnp.cumsum(need) <= M)

    def body(c: _Lanes) -> _Lanes:
        xb = jax.vmap(lambda b, k: b[jnp.minimum(k, nb - 1)])(blocks, c.blk)  # (P, R, n)
        begin = (c.blk < nb) & c.fresh
        # A block start rebuilds the inverse from scratch. Where no basis changed since the last
        # rebuild, the inverse and prices are that rebuild's, bit for bit (the same basis, the
        # same arithmetic): only the weights are new. The other lanes are rebuilt M at a time;
        # lanes left over wait one iteration.
        st = c.st._replace(xB=where_lanes(begin, matvec(c.st.Binv, jax.vmap(rhs)(xb[:, 0])), c.st.xB))
        st, rebuilt = rebuild(st, xb, begin & c.dirty)
        on = (c.blk < nb) & ~(begin & c.dirty & ~rebuilt)
        t_bad, new = jax.vmap(_next_change)(ss, st, xb, c.t0, start)
        first = c.blk * R
        began = on & c.fresh
        e = jnp.where(began, c.n_ev, E)  # E is out of range: the write is dropped
        ev_step = c.ev_step.at[lanes, e].set(first, mode="drop")
        ev_basis = c.ev_basis.at[lanes, e].set(st.basis, mode="drop")
        ev_Binv = c.ev_Binv.at[lanes, e].set(st.Binv, mode="drop")
        n_ev = c.n_ev + began
        changed = on & (t_bad < R)
        e = jnp.where(changed, n_ev, E)
        ev_step = ev_step.at[lanes, e].set(first + t_bad, mode="drop")
        ev_basis = ev_basis.at[lanes, e].set(new.basis, mode="drop")
        ev_Binv = ev_Binv.at[lanes, e].set(new.Binv, mode="drop")
        s = jnp.where(changed, first + t_bad, Tp)
        conv = c.conv.at[lanes, s].set(new.converged, mode="drop")
        piv = c.piv.at[lanes, s].set(new.pivots, mode="drop")
        st = where_lanes(on, where_lanes(changed, new, st), c.st)
        t0 = jnp.where(changed, t_bad + 1, R)
        done = t0 >= R
        return _Lanes(st, i32(jnp.where(on & done, c.blk + 1, c.blk)), i32(jnp.where(on, jnp.where(done, 0, t0), c.t0)),
                      jnp.where(on, done, c.fresh), jnp.where(on, (c.dirty & ~c.fresh) | changed, c.dirty),
                      i32(n_ev + changed), ev_step, ev_basis, ev_Binv, conv, piv)

    none = jnp.zeros((P,), jnp.int32)
    init = _Lanes(st, none, none, jnp.ones((P,), bool), jnp.ones((P,), bool), none, jnp.full((P, E), Tp, jnp.int32),
                  jnp.zeros((P, E, m), jnp.int32), jnp.zeros((P, E, m, m), st.Binv.dtype), jnp.ones((P, Tp), bool),
                  jnp.zeros((P, Tp), jnp.int32))
    c = jax.lax.while_loop(lambda c: jnp.any(c.blk < nb), body, init)
    # Step t's basis is the last event at or before t (a block's start, then its changes).
    which = jax.vmap(lambda ev: jnp.searchsorted(ev, jnp.arange(Tp, dtype=jnp.int32), side="right") - 1)(c.ev_step)
    at_steps = lambda a: jnp.take_along_axis(a, which.reshape(which.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
    return _Path(at_steps(c.ev_basis), at_steps(c.ev_Binv), c.conv, c.piv, c.st)
