"""Fixed-order sums and small products: results that do not depend on the batch around them.

Why this exists. On XLA:CPU a float reduction (``jnp.sum``, ``jnp.mean``, ``jnp.dot``,
``jnp.einsum``, ``@``) is compiled for the *whole* batched array it ends up in, and the order in
which it adds a lane's terms depends on that array's shape:

* reductions are handed to the YNNPACK fusion, which tiles by the total shape: under ``vmap``,
  ``jnp.sum(u, axis=1)`` of one lane's ``u`` (40, 3) gives other bits in a batch of 64 than
  alone or in a batch of 3;
* a batch of one is squeezed away, and a batched ``dot_general`` then becomes a plain one with
  another kernel.

So a controller's fitness would depend on how many others are evaluated with it and on the
device count. Elementwise operations are exact per element whatever the batch, so every sum
here is written as elementwise adds of slices in a fixed pairwise order: one lane's result is
the same bits alone, in any slot of any batch and on any number of devices (on one machine,
instruction set and jax build). The pairwise order also keeps rounding errors ``O(log n)``.

A batch of one is the other trap: XLA squeezes it away and compiles other fusions, so a lone
lane is run as two identical ones (:func:`twice`, then :func:`first`).

The functions take an ``xp`` namespace (``jax.numpy`` or ``numpy``) so that the NumPy
references of the tasks can add in the same order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["fsum", "fmean", "matvec", "vecmat", "matmul", "twice", "first"]


def fsum(x, axis: int = -1, xp=jnp):
    """Sum over ``axis`` in a fixed pairwise order (elementwise adds of slices, no reduction op)."""
    x = xp.moveaxis(xp.asarray(x), axis, 0)
    n = x.shape[0]
    if n == 0:
        return xp.zeros(x.shape[1:], x.dtype)
    while n > 1:
        h = n // 2
        s = x[:h] + x[h:2 * h]
        x = xp.concatenate([s, x[2 * h:]]) if n % 2 else s
        n = x.shape[0]
    return x[0]


def fmean(x, axis: int = -1, xp=jnp):
    """Mean over ``axis``: :func:`fsum` divided by the count."""
    x = xp.asarray(x)
    return fsum(x, axis, xp) / x.shape[axis]


def matvec(M, v, xp=jnp):
    """``M @ v`` for M (..., r, c) and v (..., c)."""
    return fsum(M * v[..., None, :], -1, xp)


def vecmat(v, M, xp=jnp):
    """``v @ M`` for v (..., r) and M (..., r, c)."""
    return fsum(v[..., :, None] * M, -2, xp)


def matmul(A, B, xp=jnp):
    """``A @ B`` for A (r, k) and B (k, c) (leading batch axes allowed on both)."""
    return fsum(A[..., :, :, None] * B[..., None, :, :], -2, xp)


def twice(tree):
    """Every leaf's leading axis doubled (the batch followed by itself): a lone lane run as two."""
    return jax.tree.map(lambda a: jnp.concatenate([a, a]), tree)


def first(tree):
    """Every leaf's first entry along the leading axis, kept as a batch of one."""
    return jax.tree.map(lambda a: a[:1], tree)
