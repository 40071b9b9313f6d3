"""A Khepera controller's fitness does not depend on its batch, its slot or the device count.

MJX is batch-invariant only with rfvjax's XLA settings (``rfvjax.xla``; conftest applies them,
as the commands do). Short horizon and a small GA: what is checked is bit equality, and six
compilations of the robot loop (two GA chunks, four batch shapes) are the cost.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_batch_invariant, assert_same_bits, khepera_family
from rfvjax import xla
from rfvjax.evolution import GAConfig, evolve
from rfvjax.tasks.khepera import sim

WORLD = sim.make_world(khepera_family(["LLR", "RRR"]))
SPEC = sim.make_spec(capacity=16)
TASK = sim.TaskConfig(steps=40)
FITNESS = sim.fitness_fn(WORLD, SPEC, TASK)
_fit = jax.jit(FITNESS)


@functools.lru_cache(maxsize=1)
def _evolved():
    cfg = GAConfig(SPEC, pop_size=6, maximize=True, init_rules=(7, 10))
    # Sharded, in blocks of 4 lanes without the copies; unsharded, in one batch (same bits).
    return [evolve(3, FITNESS, cfg, generations=3, chunk=3, runs=2, progress=False, shard=sh, eval_batch=b)
            for sh, b in ((True, 4), (False, None))]


def test_settings_are_in_force():
    assert xla.is_deterministic() and jax.device_count() == 2


@pytest.mark.slow
def test_evolve_sharded_in_blocks_equals_one_device_one_batch_bit_for_bit():
    (s1, h1), (s2, h2) = _evolved()
    assert len(s1.population.sites.sharding.device_set) == 2
    assert_same_bits((s1, h1), (s2, h2))


@pytest.mark.slow
def test_fitness_is_the_same_alone_in_any_slot_and_any_batch():
    (state, _), _ = _evolved()
    flat = jax.tree.map(lambda a: jnp.asarray(a).reshape((-1,) + a.shape[2:]), state.population)  # 12 evolved
    pop = jax.tree.map(lambda a: a[np.random.default_rng(0).permutation(np.arange(32) % 12)], flat)  # 32 slots
    full = assert_batch_invariant(_fit, pop, sizes=(1, 3, 16))
    assert np.unique(full).size > 4


@pytest.mark.slow
def test_noise_follows_the_scenario_not_the_slot():
    (state, _), _ = _evolved()
    pop = jax.tree.map(lambda a: jnp.asarray(a).reshape((-1,) + a.shape[2:]), state.population)
    noisy = sim.TaskConfig(steps=40, sensor_noise=0.05, motor_noise=0.05, simulator_noise=True)
    ev = jax.jit(lambda p, k: sim.evaluate(WORLD, SPEC, p, noisy, k).per_scenario)
    key = jax.random.key(7)
    a = np.asarray(ev(pop, key))
    perm = np.arange(12)[::-1]
    np.testing.assert_array_equal(np.asarray(ev(jax.tree.map(lambda x: x[perm], pop), key)), a[perm])
    # Common random numbers: two copies of one controller in one population score the same.
    twins = jax.tree.map(lambda x: x.at[1].set(x[0]), pop)
    t = np.asarray(ev(twins, key))
    np.testing.assert_array_equal(t[0], t[1])
    assert not np.array_equal(a, np.asarray(ev(pop, jax.random.key(8))))  # the noise is really on
