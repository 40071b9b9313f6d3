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

How the terms are formed changes compile time, not bits. Under :mod:`rfvjax.xla`'s flags (no FMA
instructions: rfvjax's commands, tests, benchmarks and notebooks set them, and MJX needs them
anyway) each term of a small product is an outer product of slices of the inputs and sums of up
to 32 terms slice in place, added in the same pairwise order: the compiler sees no (r, k, c)
intermediate array and no transposes (a closed loop of 200 Khepera-sized controllers compiles in
36 s instead of 46 s). Without the flags LLVM could contract such a fused ``a * b + c`` into a
fused multiply-add in some loop bodies only, so the products are then formed whole first. Both
forms give the same bits where they both run without FMA (checked on the shapes rfvjax uses).

They are slower than XLA's own reductions: in that closed loop an inference step costs ~38 us
per controller against ~14 us with ``jnp.sum`` in the small matrix products of the simplex
pivots. XLA's reductions are not an option even under the flags: a test fitness's ``jnp.mean``
over 2 runs on one device and 1 run per device gives other bits in 2 of 60 values.

The functions take an ``xp`` namespace (``jax.numpy`` or ``numpy``) so that the NumPy
references of the tasks can add in the same order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfvjax import xla

__all__ = ["fsum", "fmean", "matvec", "vecmat", "matmul", "twice", "first"]

# Sums of more terms than this first add whole halves of the array (vectorised) until this many
# are left: one slice per term would make the program grow with the length.
_TERMS = 32


def _pairwise(terms: list):
    """Term i plus term i + n // 2, the odd one carried last, until one is left: the order of
    :func:`fsum`, as adds of separate arrays."""
    while len(terms) > 1:
        h = len(terms) // 2
        terms = [terms[i] + terms[i + h] for i in range(h)] + terms[2 * h:]
    return terms[0]


def _fused(xp) -> bool:
    # Products may fuse into their adds only where no FMA can round them differently.
    return xp is jnp and xla.is_deterministic()


def fsum(x, axis: int = -1, xp=jnp):
    """Sum over ``axis`` in a fixed pairwise order (elementwise adds of slices, no reduction op)."""
    x, fused = xp.asarray(x), _fused(xp)
    if fused and 0 < x.shape[axis] <= _TERMS:
        # Slices in place: moving the axis first would copy a transposed array.
        return _pairwise([jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])])
    x = xp.moveaxis(x, axis, 0)
    n = x.shape[0]
    if n == 0:
        return xp.zeros(x.shape[1:], x.dtype)
    while n > (_TERMS if fused else 1):
        h = n // 2
        s = x[:h] + x[h:2 * h]
        x = xp.concatenate([s, x[2 * h:]]) if n % 2 else s
        n = x.shape[0]
    return _pairwise([x[i] for i in range(n)])


def fmean(x, axis: int = -1, xp=jnp):
    """Mean over ``axis``: :func:`fsum` divided by the count."""
    x = xp.asarray(x)
    return fsum(x, axis, xp) / x.shape[axis]


def matvec(M, v, xp=jnp):
    """``M @ v`` for M (..., r, c) and v (..., c)."""
    if _fused(xp) and v.shape[-1] <= _TERMS:
        return _pairwise([M[..., :, k] * v[..., k:k + 1] for k in range(v.shape[-1])])
    return fsum(M * v[..., None, :], -1, xp)


def vecmat(v, M, xp=jnp):
    """``v @ M`` for v (..., r) and M (..., r, c)."""
    if _fused(xp) and v.shape[-1] <= _TERMS:
        return _pairwise([v[..., k:k + 1] * M[..., k, :] for k in range(v.shape[-1])])
    return fsum(v[..., :, None] * M, -2, xp)


def matmul(A, B, xp=jnp):
    """``A @ B`` for A (r, k) and B (k, c) (leading batch axes allowed on both)."""
    if _fused(xp) and A.shape[-1] <= _TERMS:
        return _pairwise([A[..., :, k:k + 1] * B[..., k:k + 1, :] for k in range(A.shape[-1])])
    return fsum(A[..., :, :, None] * B[..., None, :, :], -2, xp)


def twice(tree):
    """Every leaf's leading axis doubled (the batch followed by itself): a lone lane run as two."""
    return jax.tree.map(lambda a: jnp.concatenate([a, a]), tree)


def first(tree):
    """Every leaf's first entry along the leading axis, kept as a batch of one."""
    return jax.tree.map(lambda a: a[:1], tree)
