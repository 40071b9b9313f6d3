"""The ``evolve`` driver: generations inside ``lax.scan`` in chunks, batched runs, sharding,
progress between chunks and atomic checkpoints at chunk boundaries (bit-identical resume)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.controller import Controller
from rfvjax.evolution import checkpoint as ckpt
from rfvjax.evolution.ga import GAConfig, GAParams, GAState, ask, default_params, init, tell

__all__ = ["evolve", "make_chunk"]


def _key(key):
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        raise TypeError("key must be an int seed or a typed key from jax.random.key")
    return key


@functools.lru_cache(maxsize=64)
def make_chunk(fitness_fn: Callable, config: GAConfig, length: int, runs: bool):
    """A jitted function advancing the carry (state, params, key) by ``length`` generations.

    Cached on its (hashable) arguments, so repeated ``evolve`` calls with the same fitness
    function and configuration compile nothing new.
    """

    def one_gen(carry, _):
        state, params, key = carry
        key, k_ask, k_tell = jax.random.split(key, 3)
        pop, state = ask(k_ask, state, params, config)
        fit = fitness_fn(pop)
        state, metrics = tell(k_tell, pop, fit, state, params, config)
        return (state, params, key), metrics

    def chunk(carry):
        return jax.lax.scan(one_gen, carry, None, length=length)

    return jax.jit(jax.vmap(chunk) if runs else chunk)


def _shard(carry, runs):
    """Shards the leading runs axis over the available devices when it divides evenly."""
    devs = jax.devices()
    if not runs or len(devs) < 2 or runs % len(devs):
        return carry
    mesh = jax.sharding.Mesh(np.array(devs), ("runs",))
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
    return jax.device_put(carry, sh)


def evolve(key, fitness_fn: Callable[[Controller], jax.Array], config: GAConfig, params: GAParams | None = None,
           generations: int = 100, *, runs: int | None = None, chunk: int = 10, apriori: Controller | None = None,
           checkpoint: str | Path | None = None, resume: bool = False, progress: bool = True, shard: bool = True):
    """Runs the GA.

    Args:
      key: int seed or typed key. Each run gets its own key (split from this one).
      fitness_fn: population (batched Controller, P individuals) -> (P,) fitness; jittable.
      config, params: static configuration and dynamic hyper-parameters (paper defaults).
      generations: number of evaluated generations (the first evaluates the initial population).
      runs: None for one run, or the number of independent runs batched on a leading axis.
      chunk: generations per compiled ``lax.scan`` call; progress and checkpoints between chunks.
      apriori: frozen a-priori rules seeded into every individual.
      checkpoint: file written atomically after every chunk; with ``resume`` an existing one is
        continued, bit-identically to an uninterrupted run with the same arguments.
      shard: shard the runs axis over the devices when there are several.

    Returns:
      (final carry state, history): ``state`` is a :class:`GAState` (with a leading runs axis
      when ``runs`` is set); history maps each metric to an array (generations,) or
      (runs, generations).
    """
    if generations < 1 or chunk < 1:
        raise ValueError("generations and chunk must be >= 1")
    if runs is not None and runs < 1:
        raise ValueError("runs must be >= 1")
    params = default_params() if params is None else params
    key = _key(key)
    k_init, k_run = jax.random.split(key)
    if runs is None:
        carry = (init(k_init, config, params, apriori), params, k_run)
    else:
        states = jax.vmap(lambda k: init(k, config, params, apriori))(jax.random.split(k_init, runs))
        bparams = jax.tree.map(lambda a: jnp.broadcast_to(a, (runs,) + a.shape), params)
        carry = (states, bparams, jax.random.split(k_run, runs))
    done, history = 0, {}
    meta = {"generations": generations, "runs": runs, "chunk": chunk, "pop_size": config.pop_size}
    if checkpoint is not None and resume and Path(checkpoint).exists():
        carry, done, history, saved = ckpt.load(checkpoint, carry)
        if saved.get("chunk") != chunk or saved.get("runs") != runs:
            raise ckpt.CheckpointError(f"{checkpoint}: written with chunk={saved.get('chunk')}, runs={saved.get('runs')}; "
                                       f"resume needs the same (got chunk={chunk}, runs={runs})")
        history = {k: list(np.moveaxis(v, -1, 0)) for k, v in history.items()}
    if shard:
        carry = _shard(carry, runs)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=generations, initial=done, desc="generations", unit="gen")
    while done < generations:
        n = min(chunk, generations - done)
        carry, metrics = make_chunk(fitness_fn, config, n, runs is not None)(carry)
        for k, v in metrics.items():
            v = np.asarray(v)
            v = np.moveaxis(v, -1, 0) if runs is not None else v  # (gens, [runs])
            history.setdefault(k, []).extend(list(v))
        done += n
        if checkpoint is not None:
            hist = {k: np.moveaxis(np.stack(v), 0, -1) for k, v in history.items()}
            ckpt.save(checkpoint, carry, done, hist, meta)
        if bar is not None:
            best = np.asarray(carry[0].best_fitness)
            bar.set_postfix(best=f"{(best.max() if config.maximize else best.min()):.4g}")
            bar.update(n)
    if bar is not None:
        bar.close()
    hist = {k: np.moveaxis(np.stack(v), 0, -1) for k, v in history.items()}
    return carry[0], hist
