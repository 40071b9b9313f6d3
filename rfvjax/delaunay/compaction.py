"""Batch compaction: under vmap a ``while_loop`` runs until its slowest lane is done, so the
batched solvers gather their unfinished lanes into smaller batches and scatter them back."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["take", "compact_round", "finish_lanes"]

def take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def compact_round(tree, todo, M: int, run):
    """``run(lanes, idx)`` on a batch of M lanes, the unfinished (``todo``) ones first, scattered
    back. Lanes pulled in only to fill the batch are finished, so ``run`` leaves them as they are
    (a resumable solver's loop does not start for them)."""
    idx = jnp.argsort(~todo)[:M]  # stable: unfinished lanes in order
    return jax.tree.map(lambda a, b: a.at[idx].set(b), tree, run(take(tree, idx), idx))


def finish_lanes(tree, todo, M: int, many: int, run):
    """Runs every unfinished lane (``todo(tree)``) to the end, M lanes per round; when more than
    ``many`` rounds would be needed, all lanes at once (``run(tree, None)``): finishing them M at
    a time would serialise the batch. Each lane's result is the same either way."""

    def rounds():
        return jax.lax.while_loop(lambda t: jnp.any(todo(t)), lambda t: compact_round(t, todo(t), M, run), tree)

    return jax.lax.cond(jnp.sum(todo(tree)) > many * M, lambda: run(tree, None), rounds)
