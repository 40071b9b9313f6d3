"""A generation's evaluation in blocks, copies left out (``evolve(..., eval_batch=...)``).

The experiments' own GA chunks (the plant's 50 runs x 50, or Khepera's 10 runs x 50, sharded over
the host devices as the commands run them), once per ``eval_batch`` setting, all compiled first;
then the chunks run in turn from the same carry, the settings' order alternating, and each
chunk's results are compared bit for bit (they must not differ: blocks change the work, not the
numbers). Prints ms per generation (median over the chunks) and the ratio to the first setting
(median of per-chunk ratios, so a drift of the host's speed cancels), compile time apart. Appends
to benchmarks/RESULTS.md unless --no-record.
"""

from __future__ import annotations

try:  # run as a module or as a script from benchmarks/ (neither imports jax: no backend yet)
    from benchmarks._record import configure_xla, report, table
except ImportError:  # pragma: no cover
    from _record import configure_xla, report, table

_DEFAULTS = configure_xla(2)  # two host devices, as the commands run

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfvjax.evolution import GAConfig, default_params, init, make_chunk  # noqa: E402
from rfvjax.evolution.evolve import block_size, shard_runs  # noqa: E402


def task(name: str, steps: int | None = None):
    """(config, fitness, runs) of an experiment's default protocol."""
    if name == "plant":
        from rfvjax.tasks import plant

        spec = plant.make_spec()
        return GAConfig(spec, pop_size=50, init_rules=(plant.MIN_RULES, 12)), plant.training_fitness(spec, 0), 50
    from rfvjax.tasks.khepera import sim
    from rfvjax.tasks.khepera.maze import TRAIN, family

    spec = sim.make_spec(capacity=32)
    cfg = sim.TaskConfig() if steps is None else sim.TaskConfig(steps=steps)
    fitness = sim.fitness_fn(sim.make_world(family(TRAIN, arena="paper")), spec, cfg)
    return GAConfig(spec, pop_size=50, maximize=True, init_rules=(spec.n_rule_inputs + 1, 16)), fitness, 10


def _leaves(tree):
    return [np.asarray(jax.random.key_data(a) if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key) else a)
            for a in jax.tree.leaves(tree)]


def run(name="plant", settings=(None, "auto"), chunks=6, length=10, steps=None, runs=None):
    """Rows [setting, lanes per block, compile s, ms per generation, ratio to the first setting]
    and the settings; ``runs`` None is the protocol's."""
    config, fitness, protocol_runs = task(name, steps)
    runs = protocol_runs if runs is None else runs
    devices = 2 if len(jax.devices()) >= 2 and runs % 2 == 0 else 1
    params = default_params()
    states = jax.vmap(lambda k: init(k, config, params))(jax.random.split(jax.random.key(0), runs))
    per_run = jax.tree.map(lambda a: jnp.broadcast_to(a, (runs,) + a.shape), params)
    carry = shard_runs((states, per_run, jax.random.split(jax.random.key(1), runs)), devices)
    steps_of, compile_s = {}, {}
    for s in settings:
        t0 = time.perf_counter()
        steps_of[s] = make_chunk(fitness, config, length, True, devices, False, s).lower(carry).compile()
        compile_s[s] = time.perf_counter() - t0
        print(f"eval_batch={s!r}: compiled in {compile_s[s]:.1f} s", flush=True)
    times = {s: [] for s in settings}
    for i in range(chunks):
        out = {}
        for s in settings if i % 2 == 0 else settings[::-1]:
            t0 = time.perf_counter()
            out[s] = jax.block_until_ready(steps_of[s](carry))
            times[s].append(time.perf_counter() - t0)
        ref = _leaves(out[settings[0]])
        for s in settings[1:]:
            if not all(np.array_equal(a, b, equal_nan=True) for a, b in zip(ref, _leaves(out[s]))):
                raise AssertionError(f"eval_batch={s!r} changed a result in chunk {i}")
        carry = out[settings[0]][0]
        print(f"chunk {i + 1}/{chunks}: " + ", ".join(f"{s!r} {times[s][-1] / length * 1e3:.0f} ms/gen"
                                                      for s in settings), flush=True)
    B = runs * config.pop_size // devices
    base = np.asarray(times[settings[0]])
    rows = []
    for s in settings:
        t = np.asarray(times[s])
        M = block_size(s, B)
        rows.append([repr(s), f"{B} (one batch)" if M is None else f"{M} of {B}", f"{compile_s[s]:.1f}",
                     f"{np.median(t) / length * 1e3:.0f}", f"{np.median(base / t):.2f}x"])
    return rows, {"task": name, "runs": runs, "devices": devices, "chunks": chunks, "generations per chunk": length}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=["plant", "khepera"], default="plant")
    ap.add_argument("--settings", default="None,auto",
                    help="comma-separated eval_batch settings, the first the baseline (None, auto or ints)")
    ap.add_argument("--chunks", type=int, default=6)
    ap.add_argument("--length", type=int, default=10, help="generations per chunk")
    ap.add_argument("--steps", type=int, default=None, help="Khepera steps per scenario (default the task's)")
    ap.add_argument("--runs", type=int, default=None, help="runs (default the protocol's: plant 50, Khepera 10)")
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args(argv)
    settings = tuple(None if s == "None" else s if s == "auto" else int(s) for s in a.settings.split(","))
    if len(settings) < 2 or a.chunks < 1 or a.length < 1:
        ap.error("give two or more settings, and --chunks, --length >= 1")
    rows, meta = run(a.task, settings, a.chunks, a.length, a.steps, a.runs)
    header = ["eval_batch", "lanes per block (per device)", "compile s", "ms per generation (median)",
              f"speed vs {settings[0]!r} (median of chunk ratios)"]
    meta["xla"] = "jax defaults" if _DEFAULTS else "rfvjax.xla.configure()"
    report(f"GA generations evaluated in blocks (`benchmarks/bench_evaluation.py`, {a.task})", table(header, rows),
           meta, save=not a.no_record)


if __name__ == "__main__":
    main()
