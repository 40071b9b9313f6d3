"""rfvjax.prng's keys give jax's threefry2x32 numbers bit for bit, for every sampler rfvjax uses."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from rfvjax import prng

_SAMPLERS = {
    "bits32": lambda k, s: jax.random.bits(k, s),
    "bits8": lambda k, s: jax.random.bits(k, s, jnp.uint8),
    "bits16": lambda k, s: jax.random.bits(k, s, jnp.uint16),
    "uniform": lambda k, s: jax.random.uniform(k, s),
    "uniform_bf16": lambda k, s: jax.random.uniform(k, s, jnp.bfloat16, -2.0, 3.0),
    "normal": lambda k, s: jax.random.normal(k, s),
    "randint": lambda k, s: jax.random.randint(k, s, 0, 50),
    "bernoulli": lambda k, s: jax.random.bernoulli(k, 0.3, s),
    "split": lambda k, s: jax.random.key_data(jax.random.split(k, s)),
    "fold_in": lambda k, s: jax.random.key_data(jax.random.fold_in(k, 12345)),
    "split_then_normal": lambda k, s: jax.random.normal(jax.random.split(k, 3)[2], s),
}


@functools.cache
def _pair(name, shape):
    # One compile per (sampler, shape), shared by the examples.
    draw = _SAMPLERS[name]
    return jax.jit(lambda k: draw(k, shape)), jax.jit(lambda k: draw(prng.fast(k), shape))


def _same(a, b):
    # Stricter than conftest's assert_same_bits (array equality): dtype and bytes, so +0 / -0 and
    # NaN payloads count.
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(sorted(_SAMPLERS)),
       shape=st.lists(st.integers(0, 9), max_size=3).map(tuple))
def test_every_sampler_gives_jaxs_threefry_bits(seed, name, shape):
    key = jax.random.key(seed)
    theirs, ours = _pair(name, shape)
    assert _same(theirs(key), ours(key))


def test_the_same_bits_under_vmap_and_in_float64():
    keys = jax.random.split(jax.random.key(3), 7)
    draw = lambda k: jax.random.normal(jax.random.split(k, 4)[1], (5, 3))  # noqa: E731
    assert _same(jax.vmap(draw)(keys), jax.vmap(lambda k: draw(prng.fast(k)))(keys))
    with jax.enable_x64(True):
        key = jax.random.key(11)
        for fn in (lambda k: jax.random.uniform(k, (6, 4), jnp.float64),
                   lambda k: jax.random.bits(k, (9,), jnp.uint64)):
            assert _same(fn(key), fn(prng.fast(key)))


def test_the_original_counter_scheme_is_deferred_to_jax():
    key = jax.random.key(5)
    with jax.threefry_partitionable(False):
        assert _same(jax.random.uniform(key, (17,)), jax.random.uniform(prng.fast(key), (17,)))
        assert _same(jax.random.key_data(jax.random.split(key, 3)),
                     jax.random.key_data(jax.random.split(prng.fast(key), 3)))


def test_the_held_division_is_exact_for_every_half_word():
    # Each 16-bit half rides in a float's mantissa: all 65,536 patterns of each half, including
    # those whose raw bits would be float NaNs or subnormals.
    v = np.arange(2**16, dtype=np.uint32)
    words = np.concatenate([v, v << 16, v | (v << 16), v | ((v ^ 0xFFFF) << 16)])
    one = prng._runtime_one(jnp.asarray([7, 9], jnp.uint32))
    held = jax.jit(prng._held)(jnp.asarray(words), one)
    assert _same(held, words)


def test_fast_converts_only_threefry_keys():
    typed = jax.random.key(1)
    assert str(jax.random.key_impl(prng.fast(typed))) != "threefry2x32"
    assert _same(jax.random.key_data(prng.fast(typed)), jax.random.key_data(typed))
    raw = jax.random.PRNGKey(1)  # a legacy uint32 key
    assert _same(jax.random.uniform(prng.fast(raw), (4,)), jax.random.uniform(raw, (4,)))
    rbg = jax.random.key(1, impl="rbg")
    assert prng.fast(rbg) is rbg
    once = prng.fast(typed)
    assert prng.fast(once) is once
