"""jax's threefry2x32 random bits, computed by straight-line code that XLA:CPU vectorises.

Why this exists. jax lowers its threefry hash on CPU as a rolled loop of five iterations (to
keep compile times short). Under :mod:`rfvjax.xla`'s loop option every such loop becomes one
scalar function: ~15 ns a random word, against ~3 ns for the same hash written as 20 rounds of
elementwise integer operations, which XLA fuses and vectorises (1,000,000 words: 17.0 ms
against 3.1 ms, float32 AVX, 2026-12-25). The GA draws ~10,000 words a generation in ~20 such
loops, a quarter of its time. Each word then passes an exact float division (:func:`_held`),
so that XLA computes its hash once: a GA generation is 1.1x faster (``benchmarks/RESULTS.md``).

:func:`fast` re-types a threefry key as :data:`IMPL`, a PRNG implementation whose bits, keys
and folds are threefry2x32's **bit for bit**: the same hash (Salmon et al., "Parallel random
numbers: as easy as 1, 2, 3", SC 2011: 20 rounds, rotations 13 15 26 6 / 17 29 16 24, a key
injection every 4 rounds) on the same counters as jax's ``jax_threefry_partitionable`` scheme
(the array's linear index as a 64-bit counter, high word first). Every ``jax.random`` sampler
then gives the numbers it gives for the threefry key. Where that scheme is off, or an array
has 2**32 elements or more, it defers to jax's own functions. ``tests/test_prng.py`` checks
the bits against jax's for many keys, shapes, widths and samplers, under jit and vmap.

The operators and the GA call :func:`fast` on the keys they are given; keys they return are
of the caller's implementation.
"""

from __future__ import annotations

import jax
import jax.extend.random as jxr
import jax.numpy as jnp
import numpy as np

__all__ = ["IMPL", "fast"]

_U32 = np.uint32
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)  # the Threefish key schedule's constant
_THREEFRY = jxr.threefry_prng_impl


def _rotl(v, d):
    return (v << _U32(d)) | (v >> _U32(32 - d))


def _hash(k1, k2, x1, x2):
    """Threefry-2x32, 20 rounds, of counter words (x1, x2) under key (k1, k2); elementwise."""
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = x1 ^ _rotl(x2, r)
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + _U32(i + 1)
    return x1, x2


def _size(shape):
    return int(np.prod(shape, dtype=np.int64))


def _ours(shape):
    # jax's counters are a 64-bit linear index under the partitionable scheme; below 2**32
    # elements its high word is 0.
    return bool(jax.config.jax_threefry_partitionable) and _size(shape) < 2**32


def _words(key, shape):
    counter = jax.lax.iota(_U32, _size(shape)).reshape(shape)
    return _hash(key[0], key[1], jnp.zeros(shape, _U32), counter)


def _runtime_one(key):
    # 1.0, but computed from the key, so that XLA cannot fold it away.
    k = (key[0] | _U32(1)).astype(np.float32)
    return k / k


def _held(w, one):
    """``w`` unchanged, through a float division by ``one`` (exact: each 16-bit half of the word
    rides in the mantissa of a float in [1, 2)).

    Why: XLA fuses cheap elementwise producers into every consumer, duplicating them, and
    integer arithmetic is cheap by its rules, so the hash was recomputed for every element a
    consumer broadcasts it to (a draw of one flag per individual, selected over its whole
    genome: 3x slower generations). A float division is "expensive": XLA computes it, and the
    hash inside its fusion, once, and does not duplicate it into consumers that reuse elements.
    Only the words a caller gets are held (the random bits, a ^ b; a split's two words), once.
    """
    mantissa = _U32(0x3F800000)
    lo = jax.lax.bitcast_convert_type((w & _U32(0xFFFF)) | mantissa, np.float32)
    hi = jax.lax.bitcast_convert_type((w >> _U32(16)) | mantissa, np.float32)
    # The divisor is an array, not a broadcast scalar: XLA rewrites a division by a broadcast
    # into a (cheap) multiplication by its reciprocal. 0 * lo is exactly 0 (lo is finite) and
    # XLA does not fold a float product with 0.
    one = one + 0.0 * lo
    lo, hi = (jax.lax.bitcast_convert_type(v / one, _U32) & _U32(0xFFFF) for v in (lo, hi))
    return (hi << _U32(16)) | lo


def _split(key, shape):
    shape = tuple(shape)
    if not _ours(shape):
        return _THREEFRY.split(key, shape)
    a, b = _words(key, shape)
    one = _runtime_one(key)
    return jnp.stack([_held(a, one), _held(b, one)], axis=a.ndim)


def _random_bits(key, bit_width, shape):
    shape = tuple(shape)
    if not _ours(shape):
        return _THREEFRY.random_bits(key, bit_width, shape)
    a, b = _words(key, shape)
    one = _runtime_one(key)
    if bit_width == 64:
        a, b = _held(a, one), _held(b, one)
        return (a.astype(np.uint64) << np.uint64(32)) | b.astype(np.uint64)
    bits = _held(a ^ b, one)
    return bits if bit_width == 32 else bits.astype({8: np.uint8, 16: np.uint16}[bit_width])


IMPL = jxr.define_prng_impl(key_shape=(2,), seed=_THREEFRY.seed, split=_split, random_bits=_random_bits,
                            fold_in=_THREEFRY.fold_in, name="threefry2x32_straight", tag="fry2")


def fast(key):
    """``key`` as an :data:`IMPL` key when it is a threefry2x32 key (typed, or a legacy raw
    uint32 (..., 2) key while threefry is jax's default); any other key unchanged."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        if str(jax.random.key_impl(key)) != _THREEFRY.name:
            return key
        return jax.random.wrap_key_data(jax.random.key_data(key), impl=IMPL)
    if key.dtype == jnp.uint32 and key.shape[-1:] == (2,) and jax.config.jax_default_prng_impl == "threefry2x32":
        return jax.random.wrap_key_data(key, impl=IMPL)
    return key
