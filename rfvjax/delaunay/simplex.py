"""The careful solvers: primal simplex from the all-virtual basis, dual simplex from any optimal
basis of the same site set, and the dual simplex for a batch with compaction."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from rfvjax.delaunay.basis import dual_feasible, is_basic, lex_argmin, lex_clamp, lex_negative, pivot, refactor
from rfvjax.delaunay.compaction import batch_sizes, in_smallest_batch, sized_rounds, take
from rfvjax.delaunay.lp import MAX_DUAL_PIVOTS, LPState, SiteSet, rhs, tolerances
from rfvjax.ordered import matvec, vecmat

__all__ = ["virtual_start", "solve_primal", "solve_dual", "solve_dual_batch", "primal_fallback", "recover",
           "recover_batch"]

def _basic_mask(st: LPState, N: int):
    return is_basic(st.basis, N)


def virtual_start(ss: SiteSet) -> LPState:
    """The all-virtual basis, refactored: where :func:`solve_primal` starts for every query.

    Its inverse and prices do not depend on the query (only its weights do), so a loop that
    may fall back to a cold solve at every step computes this once, outside the loop, and
    passes it as ``start``: under vmap the fallback is a select, and refactoring the start
    was most of its cost at every step. The weights ``xB`` here are the origin's.
    """
    return refactor(ss, _virtual_basis(ss), jnp.zeros((ss.A.shape[0] - 1,), ss.A.dtype))


def _virtual_basis(ss: SiteSet):
    n, K = ss.A.shape[0] - 1, ss.rep.shape[0]
    return jnp.arange(K, K + n + 1, dtype=jnp.int32)


def solve_primal(ss: SiteSet, x: jax.Array, max_pivots: int = 200, enabled=True,
                 start: LPState | None = None) -> LPState:
    """Cold solve from the all-virtual basis (always primal feasible for x in the cube).

    ``enabled=False`` (a traced bool is fine) returns the starting basis without pivoting: under
    vmap this makes the solver a fallback that costs nothing on lanes that do not need it.
    ``start``, :func:`virtual_start` of ``ss`` computed once, saves refactoring it: the result
    is the same, bit for bit (the same inverse and prices; the weights are ``refactor``'s own
    product).
    """
    N = ss.A.shape[1]
    feas_tol, piv_tol, tols = tolerances(ss.A.dtype, ss.C.shape[0])
    b = rhs(x)
    st0 = refactor(ss, _virtual_basis(ss), x) if start is None else start._replace(xB=matvec(start.Binv, b))

    def entering(st, bland):
        ok = ss.allowed & ~_basic_mask(st, N)
        by_level = lex_negative(st.D, ok, tols)
        neg = by_level[-1]
        # Dantzig: the most negative price at the first level where some price is negative.
        level_any = [jnp.any(m) for m in by_level]
        q = jnp.argmin(jnp.where(neg, st.D[-1], jnp.inf))
        for lvl in reversed(range(st.D.shape[0] - 1)):
            q = jnp.where(level_any[lvl], jnp.argmin(jnp.where(neg, st.D[lvl], jnp.inf)), q)
        return jnp.where(bland, jnp.argmax(neg), q), jnp.any(neg)

    # The entering column is carried: the test that decides whether to go on already found it.
    def cond(c):
        st, _, _, _, go = c
        return go & (st.pivots < max_pivots)

    def body(c):
        st, degen, bland, q, _ = c
        col = matvec(st.Binv, ss.A[:, q])
        pos = col > piv_tol
        ratio = jnp.where(pos, jnp.maximum(st.xB, 0.0) / jnp.where(pos, col, 1.0), jnp.inf)
        rmin = jnp.min(ratio)
        # Ties in the ratio test: Bland takes the smallest basic index, else the first row.
        tie = pos & (ratio <= rmin + feas_tol)
        r_bland = jnp.argmin(jnp.where(tie, st.basis, jnp.iinfo(jnp.int32).max))
        r = jnp.where(bland, r_bland, jnp.argmax(tie))
        st = pivot(ss, st, r, q, col, b)
        degen = jnp.where(rmin <= feas_tol, degen + 1, 0)
        bland = bland | (degen >= 2)
        return (st, degen, bland) + entering(st, bland)

    q0, go0 = entering(st0, jnp.zeros((), bool))
    init = (st0, jnp.zeros((), jnp.int32), jnp.zeros((), bool), q0, go0 & enabled)
    st, _, _, _, go = jax.lax.while_loop(cond, body, init)
    return st._replace(converged=~go)


class _DualCarry(NamedTuple):
    """Everything the dual simplex loop carries: a stopped solve resumes exactly where it was.

    ``st.converged`` carries, during the loop, whether the prices are still lexicographically
    non-negative after the last pivot (no extra leaf: the batched solver gathers and scatters
    every leaf in each round). The dual simplex keeps them so only up to the tolerances of its
    ratio test (a price within a level's tolerance of 0 counts as 0 there), so a long path,
    e.g. many pivots from a basis with several virtual vertices under "least-virtual", can end
    primal feasible on a simplex that is not Delaunay's: a lifted price of -16, memberships off
    by up to 0.47, once reported converged (benchmarks/RESULTS.md). Such a lane is now
    unconverged, and recover() solves it cold. Tested after each pivot only (prices are exact
    there, see basis.pivot): a lane that does not pivot keeps its start's prices, dual feasible
    by the solver's precondition, so the common closed-loop step (no pivot) does not pay for it.
    """

    st: LPState
    degen: jax.Array  # () int32 consecutive non-improving pivots
    bland: jax.Array  # () bool: Bland's rule is on (after two non-improving pivots)
    go: jax.Array  # () bool: infeasible and a column could enter at the last pivot


def _dual_leaving(st: LPState, bland, feas_tol):
    neg = st.xB < -feas_tol
    r_bland = jnp.argmin(jnp.where(neg, st.basis, jnp.iinfo(jnp.int32).max))
    return jnp.where(bland, r_bland, jnp.argmin(st.xB)), jnp.any(neg)


def _dual_start(ss: SiteSet, st: LPState, x: jax.Array) -> _DualCarry:
    feas_tol = tolerances(ss.A.dtype)[0]
    st = st._replace(xB=matvec(st.Binv, rhs(x)), pivots=jnp.zeros((), jnp.int32), converged=jnp.ones((), bool))
    no = jnp.zeros((), bool)
    return _DualCarry(st, jnp.zeros((), jnp.int32), no, _dual_leaving(st, no, feas_tol)[1])


def _dual_run(ss: SiteSet, c: _DualCarry, x: jax.Array, limit) -> _DualCarry:
    """Dual simplex pivots from carry ``c`` until optimal, stuck, or ``c.st.pivots == limit``.

    Running to ``limit`` a and then on to ``limit`` b gives the same carry, bit for bit, as
    running to b at once: the batched solver relies on it so that a lane's result never depends
    on which stage of compaction it was finished in.
    """
    N = ss.A.shape[1]
    feas_tol, piv_tol, tols = tolerances(ss.A.dtype, ss.C.shape[0])
    b = rhs(x)

    def cond(c):
        return c.go & (c.st.pivots < limit)

    def body(c):
        st, degen, bland, _ = c
        r, _ = _dual_leaving(st, bland, feas_tol)
        alpha = vecmat(st.Binv[r], ss.A)
        elig = ss.allowed & ~_basic_mask(st, N) & (alpha < -piv_tol)
        ratios = lex_clamp(st.D, tols) / jnp.where(elig, -alpha, 1.0)
        q = lex_argmin(ratios, elig, tols, bland)
        ok = jnp.any(elig)  # always true for x in the cube: virtual vertices keep it feasible
        col = matvec(st.Binv, ss.A[:, q])
        new = pivot(ss, st, r, q, col, b)
        new = new._replace(converged=dual_feasible(ss, new.D, tols))
        st = jax.tree.map(lambda a, o: jnp.where(ok, a, o), new, st)
        flat = jnp.all(ratios[:, q] <= jnp.asarray(tols, ratios.dtype))
        degen = jnp.where(flat, degen + 1, 0)
        bland = bland | (degen >= 2)
        return _DualCarry(st, degen, bland, ok & _dual_leaving(st, bland, feas_tol)[1])

    return jax.lax.while_loop(cond, body, c)


def _dual_result(ss: SiteSet, c: _DualCarry) -> LPState:
    # Converged means optimal: primal feasible (a lane can also stop because no column may
    # enter, which exact arithmetic rules out but rounding on flat site sets does not) and still
    # dual feasible (see _DualCarry).
    feas_tol = tolerances(ss.A.dtype)[0]
    return c.st._replace(converged=~c.go & jnp.all(c.st.xB >= -feas_tol) & c.st.converged)


def solve_dual(ss: SiteSet, st: LPState, x: jax.Array, max_pivots: int = MAX_DUAL_PIVOTS) -> LPState:
    """Warm solve for query x from a dual-feasible basis (any optimal basis of this site set)."""
    return _dual_result(ss, _dual_run(ss, _dual_start(ss, st, x), x, max_pivots))


def solve_dual_batch(ss: SiteSet, st: LPState, x: jax.Array, first_cap: int = 0, caps: tuple = (1, 2, 3, 4),
                     levels: int = 6) -> LPState:
    """:func:`solve_dual` for a batch (leading axis B of ss, st, x), without lock-step waste.

    Under vmap a ``while_loop`` runs until its slowest lane is done: in a closed loop a step
    needs ~0.6-2 pivots on average but ~10-30 for the worst of a thousand lanes, and a pivot
    costs ~1 us per lane on XLA:CPU. So every lane gets ``first_cap`` pivots (0: just the
    feasibility test); then the unfinished lanes go on in rounds (:func:`sized_rounds`), round r
    for ``caps[r]`` more pivots (then to the end), gathered into the smallest of B, B/2, ...,
    B/2^(levels-1) lanes (never one lane) that holds them. The rounds follow the pivoting rate,
    which varies with the controllers: evolved plain Khepera controllers pivot at 30% of steps
    (0.6 pivots a step), Table 3's a-priori ones under the simulator's noise at 74% (2.0), because the
    noise jitters their inputs across the thin simplices over the face that Table 3's sites
    span. Fixed stages (halving batches of 1, 2, 3, 4 pivots, then everything left at once)
    fitted the first and cost 2.1x more on the second (``benchmarks/RESULTS.md``).

    Every lane's result is :func:`solve_dual`'s for that lane alone, bit for bit (pivot counts
    included): a round resumes a lane's solver state exactly (:func:`_dual_run`), so which
    round finishes a lane, and hence the batch around it, changes nothing.
    """

    def run(c, idx, cap):
        s, q = (ss, x) if idx is None else (take(ss, idx), x[idx])
        return jax.vmap(_dual_run)(s, c, q, jnp.minimum(c.st.pivots + cap, MAX_DUAL_PIVOTS))

    c = jax.vmap(_dual_start)(ss, st, x)
    c = run(c, None, first_cap)
    c = sized_rounds(c, lambda c: c.go & (c.st.pivots < MAX_DUAL_PIVOTS), run, tuple(caps) + (MAX_DUAL_PIVOTS,),
                     levels)
    return jax.vmap(_dual_result)(ss, c)


def primal_fallback(ss: SiteSet, st: LPState, x, start: LPState | None = None) -> LPState:
    """Last resort for a lane the dual method could not finish: the primal method from scratch
    where ``st`` did not converge (``st`` itself where it did). ``start``: see :func:`solve_primal`."""
    cold = solve_primal(ss, x, enabled=~st.converged, start=start)
    out = jax.tree.map(lambda c, d: jnp.where(st.converged, d, c), cold, st)
    return out._replace(pivots=jnp.where(st.converged, st.pivots, st.pivots + cold.pivots))


def recover(ss: SiteSet, st: LPState, x, start: LPState | None = None) -> LPState:
    """A warm solve's result, redone cold (:func:`primal_fallback`) if it did not converge.

    In float32 a dual pivot can pass through a nearly singular basis (|pivot| near the pivot
    tolerance) and, rarely, leave the inverse non-finite: the solve then stops unconverged with
    NaN weights, and a closed loop would carry that basis on (NaN fitness). Found on an evolved
    Khepera controller under sensor noise without rfvjax's XLA flags
    (tests/data/warm_nan_case.npz); a cold solve of the same query is fine. Converged lanes are
    returned unchanged, bit for bit.
    """
    return jax.lax.cond(st.converged, lambda: st, lambda: primal_fallback(ss, st, x, start))


def recover_batch(ss: SiteSet, st: LPState, x, *, shared_sites: bool = False, levels: int = 3) -> LPState:
    """:func:`recover` for a batch (leading axis of st, x, and of ss unless ``shared_sites``:
    then one site set serves every lane) behind one batch-level branch, so the common case
    (every lane converged) costs a reduction, not a primal set-up per lane.

    The lanes that need it are gathered into the smallest of B, B/4, ..., B/4^(levels-1) (never
    fewer than two) lanes that holds them, and only that batch runs the cold solve: a closed
    loop over a thousand lanes usually has a few to redo, and the vmapped solve costs every lane
    of its batch a primal set-up and every pivot of the slowest lane. Each level is one more
    compiled primal solve, so ``levels=1`` (the whole batch, as before) suits a one-off call
    whose compile time counts more than a rare fallback. Under the
    simulator's noise the a-priori Khepera controllers left a lane unconverged at ~99% of their
    steps, and each such step paid the cold solve for all lanes (``benchmarks/RESULTS.md``). Each lane's
    result is the same bits in any batch of two or more (:mod:`rfvjax.ordered`), and the lanes
    pulled in only to fill the batch are converged, so :func:`primal_fallback` returns them as
    they are.
    """
    fallback = jax.vmap(primal_fallback, in_axes=(None if shared_sites else 0, 0, 0))
    todo = ~st.converged

    def run(lanes, idx):
        if idx is None:
            return fallback(ss, lanes, x)
        return fallback(ss if shared_sites else take(ss, idx), lanes, x[idx])

    # Sizes B, B/4, B/16, ...: each is one more compiled primal solve.
    sizes = batch_sizes(todo.shape[0], levels, shrink=2)
    return jax.lax.cond(jnp.any(todo), lambda: in_smallest_batch(st, todo, sizes, run), lambda: st)
