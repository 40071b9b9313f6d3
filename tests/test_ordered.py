"""Fixed-order sums: right values, and the same bits for a lane whatever batch it sits in."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from rfvjax import ordered


@settings(max_examples=40, deadline=None)
@given(x=hnp.arrays(np.float64, hnp.array_shapes(min_dims=1, max_dims=3, max_side=9),
                    elements=st.floats(-1e3, 1e3)), data=st.data())
def test_sums_match_numpy(x, data):
    axis = data.draw(st.integers(-x.ndim, x.ndim - 1))
    np.testing.assert_allclose(ordered.fsum(x, axis, np), x.sum(axis), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(ordered.fmean(x, axis, np), x.mean(axis), rtol=1e-12, atol=1e-9)


def test_products_match_numpy_and_the_order_is_pairwise():
    rng = np.random.default_rng(0)
    A, B, v = rng.normal(size=(5, 7)), rng.normal(size=(7, 3)), rng.normal(size=7)
    with jax.enable_x64(True):
        np.testing.assert_allclose(ordered.matmul(jnp.asarray(A), jnp.asarray(B)), A @ B, rtol=1e-12)
        np.testing.assert_allclose(ordered.matvec(jnp.asarray(A), jnp.asarray(v)), A @ v, rtol=1e-12)
        np.testing.assert_allclose(ordered.vecmat(jnp.asarray(v), jnp.asarray(B)), v @ B, rtol=1e-12)
    assert ordered.fsum(np.zeros((0, 2)), 0, np).shape == (2,)
    # The order is fixed: (x0 + x1) + x2 for three terms, visible in float32 rounding.
    x = np.array([1.0, 1e8, -1e8], np.float32)
    assert float(ordered.fsum(jnp.asarray(x))) == float((x[0] + x[1]) + x[2]) == 0.0


@pytest.mark.parametrize("fused", [True, False], ids=["fused-terms", "whole-products"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
def test_a_lane_gets_the_same_bits_in_any_batch(dtype, fused, monkeypatch):
    # (40, 3) per lane: jnp.sum over the last axis of exactly this shape gives other bits in a
    # batch of 64 than in a batch of 3 on XLA:CPU (YNNPACK reductions), the case that started it.
    # The tests run under rfvjax.xla's flags, which fuse the terms of products; the other form is
    # what a process without the flags runs.
    monkeypatch.setattr(ordered, "_fused", lambda xp: fused and xp is jnp)
    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(1)
        u = jnp.asarray(rng.uniform(-0.5, 0.5, (64, 40, 3)), dtype)
        w = jnp.asarray(rng.normal(size=(64, 3, 5)), dtype)
        f = jax.jit(jax.vmap(lambda a, b: (ordered.fsum(a * a, 1), ordered.matmul(a, b), ordered.fmean(a, 0))))
        full = jax.tree.map(np.asarray, f(u, w))
        for b in (2, 3, 16):
            parts = [jax.tree.map(np.asarray, f(u[i:i + b], w[i:i + b])) for i in range(0, 64 - 64 % b, b)]
            for k, ref in enumerate(full):
                got = np.concatenate([p[k] for p in parts])
                np.testing.assert_array_equal(got, ref[:len(got)])


def test_fused_terms_give_the_bits_of_whole_products(monkeypatch):
    # Same pairwise order either way, and no FMA under the flags: identical bits, not just close.
    rng = np.random.default_rng(2)
    A, B, v = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((6, 3, 7), (6, 7, 39), (6, 7)))
    x = jnp.asarray(rng.normal(size=(6, 33, 5)), jnp.float32)  # 33 terms: one vectorised level first

    def all_of():
        return jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda a, b, w, y: (
            ordered.matmul(a, b), ordered.matvec(b.T, w), ordered.vecmat(w, b), ordered.fsum(y, 0),
            ordered.fsum(y, 1), ordered.fsum(a, -1))))(A, B, v, x))

    assert ordered._fused(jnp)
    fused = all_of()
    monkeypatch.setattr(ordered, "_fused", lambda xp: False)
    for got, ref in zip(fused, all_of()):
        np.testing.assert_array_equal(got, ref)
