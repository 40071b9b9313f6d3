"""Batch compaction: under vmap a ``while_loop`` runs until its slowest lane is done, so the
batched solvers gather their unfinished lanes into smaller batches and scatter them back."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["take", "where_lanes", "flagged_first", "compact_round", "redo_flagged", "finish_lanes", "batch_sizes",
           "in_smallest_batch", "sized_rounds"]


def take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def where_lanes(flags, new, old):
    """Lane by lane (the leading axis of every leaf): ``new`` where ``flags``, else ``old``."""
    return jax.tree.map(lambda a, b: jnp.where(jnp.reshape(flags, (-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


def flagged_first(flags, M: int):
    """``jnp.argsort(~flags)[:M]``, exactly: the flagged lanes in order, then the others in order,
    the first M of them.

    From ranks and a scatter instead of a sort: XLA:CPU sorts through a comparator callback,
    ~15-20 us for 200 lanes and ~100 us for 1,000, against ~4 and ~11 us this way, and a closed
    loop gathers lanes in every compaction round of every step.
    """
    B = flags.shape[0]
    lanes = jnp.arange(B, dtype=jnp.int32)
    upto = jnp.cumsum(flags, dtype=jnp.int32)  # flagged lanes up to and including each lane
    rank = jnp.where(flags, upto - 1, upto[-1] + lanes - upto)  # a permutation of the lanes
    return jnp.zeros((B,), jnp.int32).at[rank].set(lanes, unique_indices=True)[:M]


def compact_round(tree, todo, M: int, run):
    """``run(lanes, idx)`` on a batch of M lanes, the unfinished (``todo``) ones first, scattered
    back. Lanes pulled in only to fill the batch are finished, so ``run`` leaves them as they are
    (a resumable solver's loop does not start for them)."""
    idx = flagged_first(todo, M)  # unfinished lanes in order
    return jax.tree.map(lambda a, b: a.at[idx].set(b), tree, run(take(tree, idx), idx))


def redo_flagged(tree, flags, M: int, fn):
    """``fn(lanes)`` for the ``flags``-ed lanes of ``tree``, M lanes a round (the flagged ones
    first, :func:`compact_round`) until none is left. Each flagged lane takes ``fn``'s result
    once; lanes pulled in only to fill a batch keep their own, even where ``fn`` would change
    them (a lane whose redo failed already is not redone). ``fn`` returns ``lanes``' structure."""

    def run(t, idx):
        lanes, f = t
        return where_lanes(f, fn(lanes), lanes), jnp.zeros_like(f)

    return jax.lax.while_loop(lambda c: jnp.any(c[1]), lambda c: compact_round(c, c[1], M, run), (tree, flags))[0]


def finish_lanes(tree, todo, M: int, many: int, run):
    """Runs every unfinished lane (``todo(tree)``) to the end, M lanes per round; when more than
    ``many`` rounds would be needed, all lanes at once (``run(tree, None)``): finishing them M at
    a time would serialise the batch. Each lane's result is the same either way."""

    def rounds():
        return jax.lax.while_loop(lambda t: jnp.any(todo(t)), lambda t: compact_round(t, todo(t), M, run), tree)

    return jax.lax.cond(jnp.sum(todo(tree)) > many * M, lambda: run(tree, None), rounds)


def batch_sizes(B: int, levels: int, shrink: int = 1) -> list:
    """The batch sizes B, B/2^shrink, ..., B/2^(shrink (levels-1)), smallest first, never one
    lane unless B is 1.

    No gathered batch of one: XLA squeezes a batch of one away and compiles other fusions, so a
    lane's bits could depend on whether it was gathered alone.
    """
    return sorted({B >> (shrink * j) for j in range(levels) if B >> (shrink * j) >= 2} | {B})


def in_smallest_batch(tree, todo, sizes: list, run):
    """``run(lanes, idx)`` on the flagged (``todo``) lanes, gathered into a batch of the smallest
    of ``sizes`` (from :func:`batch_sizes`) that holds them all, and scattered back; ``idx`` is
    None when that is the whole batch (nothing to gather). Lanes pulled in only to fill the
    batch must come back from ``run`` as they went in (:func:`compact_round`)."""
    B = todo.shape[0]

    def branch(M):
        if M == B:
            return lambda t: run(t, None)
        return lambda t: compact_round(t, todo, M, run)

    j = jnp.searchsorted(jnp.asarray(sizes, jnp.int32), jnp.sum(todo, dtype=jnp.int32))
    return jax.lax.switch(j, [branch(M) for M in sizes], tree)


def sized_rounds(tree, todo, run, caps: tuple, levels: int = 6):
    """Runs every unfinished lane (``todo(tree)``) to the end in rounds sized to what is left.

    Round r runs the unfinished lanes, gathered, for ``caps[r]`` more steps (``caps[-1]`` for
    every later round) in a batch of the smallest of B, B/2, ..., B/2^(levels-1) lanes that
    holds them all, never of one lane unless B is 1 (:func:`in_smallest_batch`):
    ``run(lanes, idx, cap)``, with ``idx`` None for the whole batch. So a round wastes at most
    half its batch on finished lanes, however many lanes are left, where fixed stage sizes fit
    one pivoting rate only. Each lane's result is the same in any round.
    """
    sizes = batch_sizes(todo(tree).shape[0], levels)
    cap_of = jnp.asarray(caps, jnp.int32)

    def body(carry):
        t, r = carry
        cap = cap_of[jnp.minimum(r, len(caps) - 1)]
        return in_smallest_batch(t, todo(t), sizes, lambda u, idx: run(u, idx, cap)), r + 1

    return jax.lax.while_loop(lambda c: jnp.any(todo(c[0])), body, (tree, jnp.zeros((), jnp.int32)))[0]
