"""The ``evolve`` driver: generations inside ``lax.scan`` in chunks, batched runs, sharding,
progress between chunks and atomic checkpoints at chunk boundaries (bit-identical resume)."""

from __future__ import annotations

import functools
import time
from pathlib import Path
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax import delaunay
from rfvjax.controller import Controller
from rfvjax.evolution import checkpoint as ckpt
from rfvjax.evolution.finetune import FinetuneConfig, finetune
from rfvjax.delaunay.compaction import flagged_first, take
from rfvjax.evolution.ga import GAConfig, GAParams, ask_with_sources, default_params, init, revise, tell
from rfvjax.evolution.schedule import MutationSchedule
from rfvjax.ordered import first, twice

# fold_in(tell key, EVAL_STREAM): a keyed fitness's key for the generation. Folded rather than
# split off, so the GA's keys (and every run without a keyed fitness) stay what they were.
EVAL_STREAM = 0xE7A1

__all__ = ["evolve", "make_chunk", "make_refine", "per_device", "shard_runs"]


def _key(key):
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        raise TypeError("key must be an int seed or a typed key from jax.random.key")
    return key


def _runs_mesh(devices: int):
    return jax.sharding.Mesh(np.array(jax.devices()[:devices]), ("runs",))


def per_device(fn, devices: int):
    """``fn`` on each device's block of the leading axis of its arguments and results
    (``shard_map`` over the first ``devices`` devices, no collective); ``fn`` itself when there
    is one device. The leading axis (runs, or individuals) must divide by ``devices``; put the
    arguments there with :func:`shard_runs`."""
    if devices < 2:
        return fn
    spec = jax.sharding.PartitionSpec("runs")
    # check_vma=False: task functions are written for one device and start loops from
    # constants, which the varying-axes type check would reject.
    return jax.shard_map(fn, mesh=_runs_mesh(devices), in_specs=spec, out_specs=spec, check_vma=False)


# eval_batch="auto" (see make_chunk): a device's batch in EVAL_BLOCKS blocks, if they hold at
# least EVAL_MIN lanes each (else in one). Measured on the 2-core CPU (benchmarks/RESULTS.md,
# 2026-12-24): the plant's GA 1.13x faster with 157 of its 1,250 lanes per device, Khepera's
# 1.18x with 32 of its 250; blocks of 64 of Khepera's 250 (four blocks, no copy left out) 0.97x.
EVAL_BLOCKS = 8
EVAL_MIN = 32


def block_size(eval_batch, B: int) -> int | None:
    """Lanes per fitness call for a batch of B under ``eval_batch`` (None: the whole batch)."""
    M = -(-B // EVAL_BLOCKS) if eval_batch == "auto" else eval_batch
    if eval_batch == "auto" and M < EVAL_MIN:
        # Small batches: blocks would cost more in loop overhead than the copies they leave out.
        return None
    return None if M is None or M >= B else M


def _same_bits(a, b):
    """(B,) whether each lane of ``a`` is bit for bit that of ``b`` (every leaf; -0.0 is not
    0.0, and a NaN is equal to the same NaN)."""

    def leaf(x, y):
        if jnp.issubdtype(x.dtype, jnp.floating):
            x, y = (jax.lax.bitcast_convert_type(v, jnp.dtype(f"int{8 * x.dtype.itemsize}")) for v in (x, y))
        return jnp.all((x == y).reshape(x.shape[0], -1), axis=1)

    return functools.reduce(jnp.logical_and, jax.tree.leaves(jax.tree.map(leaf, a, b)))


def _in_blocks(evaluate, keys, pop, todo, known, M: int):
    """The fitness of B individuals: ``known`` where ``todo`` is False, and ``evaluate`` on the
    ``todo`` ones, gathered (in order) into blocks of M lanes, as many as they need, in a
    ``while_loop``. Each lane's fitness is the same bits in any batch of two or more
    (rfvjax.ordered), so blocking changes no number; lanes that only fill a block are evaluated
    and thrown away."""
    B = todo.shape[0]
    Bp = -(-B // M) * M
    # A permutation of Bp slots: the lanes to evaluate first, then the others, then padding
    # slots past the end (evaluated on lane B - 1's genome and thrown away).
    order = jnp.concatenate([flagged_first(todo, B), jnp.arange(B, Bp, dtype=jnp.int32)])
    live = jnp.concatenate([todo, jnp.zeros((Bp - B,), bool)])
    count = jnp.sum(todo, dtype=jnp.int32)

    def block(carry):
        i, fit = carry
        slots = jax.lax.dynamic_slice(order, (i * M,), (M,))
        lanes = jnp.minimum(slots, B - 1)
        f = evaluate(keys[lanes], take(pop, lanes))
        return i + 1, fit.at[slots].set(jnp.where(live[slots], f, fit[slots]), unique_indices=True)

    fit0 = jnp.concatenate([known, jnp.zeros((Bp - B,), known.dtype)])
    return jax.lax.while_loop(lambda c: c[0] * M < count, block, (jnp.int32(0), fit0))[1][:B]


def _check_eval_batch(eval_batch):
    # A block of one lane would be squeezed away and compiled to other bits (rfvjax.ordered).
    ok = eval_batch is None or eval_batch == "auto" or (
        isinstance(eval_batch, (int, np.integer)) and not isinstance(eval_batch, bool) and eval_batch >= 2)
    if not ok:
        raise ValueError(f"eval_batch must be None, 'auto' or an int >= 2, got {eval_batch!r}")


@functools.lru_cache(maxsize=64)
def make_chunk(fitness_fn: Callable, config: GAConfig, length: int, runs: bool, devices: int = 1,
               keyed: bool = False, eval_batch: int | str | None = "auto"):
    """A jitted function advancing the carry (state, params, key) by ``length`` generations.

    With ``runs`` the carry has a leading runs axis: ``ask`` and ``tell`` are vmapped over it,
    but the fitness function sees the populations of all runs (on a device) flattened into one
    batch of R * P individuals. Vmapping the evaluation over runs instead would batch its
    gathers and while loops once more, which costs ~3x on XLA:CPU for closed-loop tasks. With
    ``devices > 1`` the runs axis is split over devices with ``shard_map``, each device
    advancing its own runs through the whole chunk.

    With ``keyed`` the fitness function is called as ``fitness_fn(keys, population)``: ``keys``
    holds one typed key per individual, the same for every individual of a run (common random
    numbers within a generation) and new every generation. It is folded from the generation's
    ``tell`` key, so the GA's own stream, and every unkeyed run, stays what it was.

    With ``eval_batch`` M (an int >= 2, less than the batch; "auto": a device's batch in about 8
    blocks of at least 32 lanes) a generation's individuals are evaluated M at a time, and those
    that are a copy of their source in the last population
    (:func:`~rfvjax.evolution.ga.ask_with_sources`: the same bits, so the same fitness) are not
    evaluated again, unless ``keyed``. The fitness values are the same bits as evaluating
    everything at once, since a lane's fitness does not depend on the batch around it (what
    :mod:`rfvjax.ordered` is for, and a task's fitness must honour); the work is not. On the
    plant task's closed loop, 1,250 lanes cost more per lane in one batch than in blocks of
    ~150 (their working set outgrows the CPU's caches), and ~13% of a generation are copies.
    None evaluates the whole batch in one call, and so does a block as large as the batch.

    Cached on its (hashable) arguments, so repeated ``evolve`` calls with the same fitness
    function and configuration compile nothing new.
    """
    _check_eval_batch(eval_batch)

    def eval_keys(k_tell, P):
        return jnp.broadcast_to(jax.random.fold_in(k_tell, EVAL_STREAM), (P,))

    def evaluate(keys, pop):
        return fitness_fn(keys, pop) if keyed else fitness_fn(pop)

    def known_fitness(state, pop, sources):
        """(P,) whether each slot is a copy of its source, and the source's fitness."""
        copy = _same_bits(pop, take(state.population, sources)) & (state.generation > 0) & (not keyed)
        return copy, state.fitness[sources]

    def fitness(keys, pop, known):
        """``known()`` gives (copy, known fitness), computed only when blocks can use it."""
        M = block_size(eval_batch, keys.shape[0])
        if M is None:
            return evaluate(keys, pop)
        copy, fit = known()
        return _in_blocks(evaluate, keys, pop, ~copy, fit, M)

    def flat_fitness(k_tell, pop, real, known):
        # Only the first ``real`` runs are evaluated: the others are copies (see chunk).
        flat = lambda a: a[:real].reshape((-1,) + a.shape[2:])  # noqa: E731
        keys = jax.vmap(lambda k: eval_keys(k, pop.sites.shape[1]))(k_tell[:real]).reshape(-1)
        fit = fitness(keys, jax.tree.map(flat, pop), lambda: jax.tree.map(flat, known())).reshape(real, -1)
        R = pop.sites.shape[0]
        return fit if R == real else jnp.concatenate([fit] * (R // real))

    def one_gen(carry, _, real=None):
        state, params, key = carry
        if not runs:
            key, k_ask, k_tell = jax.random.split(key, 3)
            pop, state, sources = ask_with_sources(k_ask, state, params, config)
            fit = fitness(eval_keys(k_tell, config.pop_size), pop, lambda: known_fitness(state, pop, sources))
            state, metrics = tell(k_tell, pop, fit, state, params, config)
            return (state, params, key), metrics
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(key)
        pop, state, sources = jax.vmap(lambda k, s, p: ask_with_sources(k, s, p, config))(keys[:, 1], state, params)
        fit = flat_fitness(keys[:, 2], pop, real or key.shape[0],
                           lambda: jax.vmap(known_fitness)(state, pop, sources))
        state, metrics = jax.vmap(lambda k, pp, f, s, p: tell(k, pp, f, s, p, config))(keys[:, 2], pop, fit, state,
                                                                                        params)
        return (state, params, keys[:, 0]), metrics

    def chunk(carry):
        if runs and carry[0].fitness.shape[0] == 1:
            # One run on a device: XLA would squeeze the runs axis away and compile ask/tell with
            # other fusions (fused multiply-adds round differently) than for a block of several
            # runs. The run goes through as two identical ones, evaluated once, so results do not
            # depend on the device count.
            two, metrics = jax.lax.scan(functools.partial(one_gen, real=1), twice(carry), None, length=length)
            return first((two, jax.tree.map(lambda m: jnp.moveaxis(m, 0, -1), metrics)))
        carry, metrics = jax.lax.scan(one_gen, carry, None, length=length)
        return carry, jax.tree.map(lambda m: jnp.moveaxis(m, 0, -1), metrics) if runs else metrics

    if runs:
        # Runs are independent, so each device advances its own block of runs through the whole
        # chunk: no collective anywhere. Leaving ask/tell to the auto-partitioner (only the
        # fitness under shard_map) deadlocked XLA:CPU on the Khepera task (10 runs, 2 devices).
        chunk = per_device(chunk, devices)
    return jax.jit(chunk)


@functools.lru_cache(maxsize=16)
def make_refine(fitness_fn: Callable, config: GAConfig, ft: FinetuneConfig, runs: bool, devices: int = 1):
    """A jitted function applying :func:`~rfvjax.evolution.finetune.finetune` to the carry's
    populations (per run, sharded like :func:`make_chunk`); returns (carry, gain per run)."""

    def runs_block(state):
        pop, fit, gain = finetune(fitness_fn, state.population, state.fitness, ft, config.maximize)
        return jax.vmap(lambda s, p, f: revise(s, p, f, config))(state, pop, fit), gain

    def local(state):
        if state.fitness.shape[0] == 1:  # one run on a device: as two, like make_chunk's
            return first(runs_block(twice(state)))
        return runs_block(state)

    if runs:
        local = per_device(local, devices)

    def refine(carry):
        state, params, key = carry
        if not runs:
            state, gain = local(jax.tree.map(lambda a: a[None], state))
            return (jax.tree.map(lambda a: a[0], state), params, key), gain[0]
        state, gain = local(state)
        return (state, params, key), gain

    return jax.jit(refine)


def _devices(runs, shard):
    """How many devices the runs axis is split over (all of them when they divide it)."""
    n = len(jax.devices())
    return n if shard and runs and n > 1 and runs % n == 0 else 1


def shard_runs(carry, devices: int):
    """Shards the leading axis of every array of ``carry`` over the first ``devices`` devices,
    as :func:`per_device` expects (``carry`` itself when there is one device)."""
    if devices < 2:
        return carry
    sh = jax.sharding.NamedSharding(_runs_mesh(devices), jax.sharding.PartitionSpec("runs"))
    return jax.device_put(carry, sh)


def evolve(key, fitness_fn: Callable[[Controller], jax.Array], config: GAConfig, params: GAParams | None = None,
           generations: int = 100, *, runs: int | None = None, chunk: int = 10, apriori: Controller | None = None,
           checkpoint: str | Path | None = None, resume: bool = False, progress: bool = True, shard: bool = True,
           finetune: FinetuneConfig | None = None, task: dict | None = None,
           schedule: MutationSchedule | None = None, keyed: bool = False, eval_batch: int | str | None = "auto"):
    """Runs the GA.

    Args:
      key: int seed or typed key. Each run gets its own key (split from this one).
      fitness_fn: population (batched Controller, B individuals) -> (B,) fitness; jittable. With
        ``runs`` it gets all runs' populations (of one device) at once, B = R * P, so it must
        treat individuals independently.
      config, params: static configuration and dynamic hyper-parameters (paper defaults).
      generations: number of evaluated generations (the first evaluates the initial population).
      runs: None for one run, or the number of independent runs batched on a leading axis.
      chunk: generations per compiled ``lax.scan`` call; progress and checkpoints between chunks.
      apriori: frozen a-priori rules seeded into every individual.
      checkpoint: file written atomically after every chunk; with ``resume`` an existing one is
        continued, bit-identically to an uninterrupted run with the same arguments. Its meta's
        ``elapsed_s`` (:func:`rfvjax.evolution.checkpoint.read_meta`) is the time spent in
        evolve over all sessions of the run (None if an older rfvjax wrote part of it).
      shard: shard the runs axis over the devices when there are several.
      finetune: Lamarckian gradient fine-tuning of the best consequents, optionally sites (see
        :mod:`rfvjax.evolution.finetune`) every ``finetune.every`` generations and after the
        last; ``fitness_fn`` must then be differentiable in what moves. The history
        gets ``finetune_gain``: the per-run improvement of the best fitness, at the generations
        where it ran (0 elsewhere).
      task: JSON-able settings of the task behind ``fitness_fn`` (its training references, say),
        recorded in the checkpoint: a resume with other settings is refused.
      schedule: mutation scales that shrink over the run (a tuned GA, see
        :mod:`rfvjax.evolution.schedule`), applied to ``params`` at the start of every chunk;
        None keeps them fixed, as the paper does.
      keyed: call ``fitness_fn(keys, population)`` with a fresh key every generation (one per
        individual, the same within a run: see :func:`make_chunk`), for a fitness that draws
        noise anew each generation. Elites are re-evaluated under each generation's draw, but
        ``best_fitness`` is the best single noisy evaluation ever seen, biased upwards: score
        the returned best anew under fresh keys. Bit-identical on resume like any run; not
        with ``finetune``, whose gradients need a fixed fitness.
      eval_batch: individuals per fitness call: "auto" (a device's batch in about 8 blocks of
        at least 32), an int >= 2, or None (the whole batch at once); in blocks, copies of
        evaluated individuals are not evaluated again (see :func:`make_chunk`).
        It changes the cost, not the results (no number moves); it is not part of a checkpoint.

    Returns:
      (final carry state, history): ``state`` is a :class:`GAState` (with a leading runs axis
      when ``runs`` is set); history maps each metric to an array (generations,) or
      (runs, generations).
    """
    if generations < 1 or chunk < 1:
        raise ValueError("generations and chunk must be >= 1")
    if runs is not None and runs < 1:
        raise ValueError("runs must be >= 1")
    _check_eval_batch(eval_batch)
    if keyed and finetune is not None:
        raise ValueError("finetune needs a fixed fitness; a keyed (noisy) fitness_fn changes every generation")
    session_start = time.perf_counter()
    params = default_params() if params is None else params
    key = _key(key)
    k_init, k_run = jax.random.split(key)

    def per_run(p):  # the carry's params: one copy per run when runs are batched
        return p if runs is None else jax.tree.map(lambda a: jnp.broadcast_to(a, (runs,) + a.shape), p)

    if runs is None:
        carry = (init(k_init, config, params, apriori), params, k_run)
    else:
        states = jax.vmap(lambda k: init(k, config, params, apriori))(jax.random.split(k_init, runs))
        carry = (states, per_run(params), jax.random.split(k_run, runs))
    done, history, elapsed_before = 0, {}, 0.0
    ft_meta = None if finetune is None else finetune.meta()
    sched_meta = None if schedule is None else schedule.meta()
    meta = {"generations": generations, "runs": runs, "chunk": chunk, "pop_size": config.pop_size, "finetune": ft_meta,
            "out_of_hull": config.spec.out_of_hull, "task": task, "schedule": sched_meta, "keyed": keyed,
            "frozen_consequents": config.frozen_consequents}
    if checkpoint is not None and resume and Path(checkpoint).exists():
        # Every setting but the length must match: a resume may run a finished run on.
        expect = {k: v for k, v in meta.items() if k != "generations"}
        # Checkpoints written before the out-of-hull option existed used the one rule there was,
        # those written before task settings or schedules existed had none, and those written
        # before a-priori consequents could evolve kept them frozen.
        carry, done, history, saved = ckpt.load(checkpoint, carry, expect=expect,
                                                missing={"out_of_hull": delaunay.LEGACY_OUT_OF_HULL, "task": None,
                                                         "schedule": None, "keyed": False, "elapsed_s": None,
                                                         "frozen_consequents": True})
        elapsed_before = saved["elapsed_s"]
        history = {k: list(np.moveaxis(v, -1, 0)) for k, v in history.items()}
    # Seconds spent in evolve over every session of this run, so that a resumed run can report
    # its whole cost (None when a session before this one did not record it: older files).
    meta["elapsed_s"] = elapsed_before
    devices = _devices(runs, shard)
    carry = shard_runs(carry, devices)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=generations, initial=done, desc="generations", unit="gen")
    first_chunk = True
    while done < generations:
        n = min(chunk, generations - done)
        if finetune is not None:  # chunks end where a fine-tuning is due
            n = min(n, finetune.every - done % finetune.every)
        if schedule is not None:  # this chunk's scales, from the given params and its first generation
            p = per_run(jax.tree.map(jnp.asarray, schedule.apply(params, done, generations)))
            carry = shard_runs((carry[0], p, carry[2]), devices)
        compiled = make_chunk.cache_info().misses
        step = make_chunk(fitness_fn, config, n, runs is not None, devices, keyed, eval_batch)
        clock = None
        if bar is not None and first_chunk and make_chunk.cache_info().misses > compiled:
            # A new chunk compiles before its first generation (minutes for closed-loop tasks):
            # say so rather than leave the bar at 0 % with no word.
            from rfvjax.xla import compile_clock

            bar.write("compiling (first chunk)...")
            clock = compile_clock()
        carry, metrics = step(carry)
        if clock is not None:
            bar.write(f"compiled the first chunk in {clock():.0f} s")
        first_chunk = False
        if finetune is not None:
            ft_gain = np.zeros(np.shape(metrics["best"]))
            if (done + n) % finetune.every == 0 or done + n == generations:
                carry, gain = make_refine(fitness_fn, config, finetune, runs is not None, devices)(carry)
                ft_gain[..., -1] = np.asarray(gain)
            metrics = {**metrics, "finetune_gain": ft_gain}
        for k, v in metrics.items():
            v = np.asarray(v)
            v = np.moveaxis(v, -1, 0) if runs is not None else v  # (gens, [runs])
            # A metric added after a resumed checkpoint was written is NaN before the resume.
            history.setdefault(k, [np.full(v.shape[1:], np.nan, v.dtype)] * done)
            history[k].extend(list(v))
        done += n
        if checkpoint is not None:
            hist = {k: np.moveaxis(np.stack(v), 0, -1) for k, v in history.items()}
            if elapsed_before is not None:
                meta["elapsed_s"] = elapsed_before + time.perf_counter() - session_start
            ckpt.save(checkpoint, carry, done, hist, meta)
        if bar is not None:
            best = np.asarray(carry[0].best_fitness)
            bar.set_postfix(best=f"{(best.max() if config.maximize else best.min()):.4g}")
            bar.update(n)
    if bar is not None:
        bar.close()
    hist = {k: np.moveaxis(np.stack(v), 0, -1) for k, v in history.items()}
    return carry[0], hist
