"""GA engine throughput: generations/s, population 50, K=32 sites in 6-D, trivial fitness.

The whole generation (selection, Voronoi crossover, mutation, add/delete with the tangent-model
initialisation, elitism) runs inside ``lax.scan``; the fitness is a cheap reduction so the
number measures the engine's own overhead. Compile time apart; median of repeats, taken in
rounds that call every case once (see ``interleaved``). Appends to benchmarks/RESULTS.md unless
--no-record.

The baseline in the same run: evosax's SimpleGA (an optional benchmark dependency,
``pip install -e '.[bench]'``) on a flat genome of the same size (32 rules x 27 numbers = 864),
population 50, the same trivial fitness, ask / evaluate / tell inside ``lax.scan``. It is a much
simpler GA (Gaussian mutation of truncation-selected elites, fixed length): the row says what
a generation of a minimal JAX GA costs on this machine, not what rfvjax's operators should.
"""

from __future__ import annotations

try:  # run as a module or as a script from benchmarks/ (neither imports jax: no backend yet)
    from benchmarks._record import configure_xla, report, table
except ImportError:  # pragma: no cover
    from _record import configure_xla, report, table

# The commands' settings (rfvjax.xla), for both engines; RFVJAX_XLA_DEFAULTS=1 measures jax's
# defaults, as every entry before 2026-12-24 did.
_DEFAULTS = configure_xla()

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfvjax import ControllerSpec  # noqa: E402
from rfvjax.evolution import GAConfig, default_params, init, make_chunk  # noqa: E402



def trivial_fitness(pop):
    return jnp.sum(jnp.where(pop.active[..., None, None], pop.coeffs, 0.0) ** 2, axis=(1, 2, 3))


def make(pop_size=50, capacity=32, generations=200, runs=None):
    """rfvjax's compiled chunk of ``generations`` and its carry (one run, or ``runs`` batched)."""
    spec = ControllerSpec(n_inputs=5, n_outputs=2, n_internal=1, capacity=capacity)
    config = GAConfig(spec=spec, pop_size=pop_size, init_rules=(7, 20))
    params = default_params()
    if runs is None:
        carry = (init(jax.random.key(0), config, params), params, jax.random.key(1))
    else:
        st = jax.vmap(lambda k: init(k, config, params))(jax.random.split(jax.random.key(0), runs))
        bp = jax.tree.map(lambda a: jnp.broadcast_to(a, (runs,) + a.shape), params)
        carry = (st, bp, jax.random.split(jax.random.key(1), runs))
    return make_chunk(trivial_fitness, config, generations, runs is not None), carry


def make_evosax(pop_size=50, dims=864, generations=200):
    """evosax SimpleGA's compiled chunk and its carry, or None when evosax is missing."""
    try:
        from evosax.algorithms import SimpleGA
    except ImportError:
        return None
    es = SimpleGA(population_size=pop_size, solution=jnp.zeros(dims))
    params = es.default_params
    pop0 = jax.random.normal(jax.random.key(0), (pop_size, dims))
    state = es.init(jax.random.key(1), pop0, jnp.sum(pop0 ** 2, 1), params)

    def generation(carry, _):
        state, key = carry
        key, k_ask, k_tell = jax.random.split(key, 3)
        pop, state = es.ask(k_ask, state, params)
        state, _ = es.tell(k_tell, pop, jnp.sum(pop ** 2, 1), state, params)
        return (state, key), None

    return jax.jit(lambda c: jax.lax.scan(generation, c, None, generations)[0]), (state, jax.random.key(2))


def interleaved(cases, repeats):
    """Each case's (f, carry): compile seconds (the first call) and the seconds of ``repeats``
    further calls, taken in rounds, one call of every case per round (order alternating).

    Why rounds: this 2-core host's speed drifts by up to ~2x within minutes, and rfvjax's
    many small kernels and evosax's few large ones do not drift alike; a ratio of medians
    taken minutes apart measured the host. Each round's ratio compares calls seconds apart.
    """
    compile_s, times = [], [[] for _ in cases]
    for f, carry in cases:
        t0 = time.perf_counter()
        jax.block_until_ready(f(carry))
        compile_s.append(time.perf_counter() - t0)
    for r in range(repeats):
        order = range(len(cases)) if r % 2 == 0 else reversed(range(len(cases)))
        for i in order:
            f, carry = cases[i]
            t0 = time.perf_counter()
            jax.block_until_ready(f(carry))
            times[i].append(time.perf_counter() - t0)
    return compile_s, [np.asarray(t) for t in times]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generations", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=15, help="rounds of one call per case (median reported)")
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args(argv)
    G, R = a.generations, 10
    cases = [make(generations=G), make(generations=G, runs=R)]
    evo = make_evosax(generations=G)
    compile_s, times = interleaved(cases + ([evo] if evo else []), a.repeats)
    rows = []
    for c, (name, n) in enumerate((("1 run", 1), (f"{R} runs batched", R))):
        gps = G * n / np.median(times[c])
        vs = ""
        if evo:
            # Per round: evosax's seconds per generation over this case's (per run).
            r = (times[-1] / G) / (times[c] / (G * n))
            vs = f"{np.median(r):.2f}x (rounds {r.min():.2f}-{r.max():.2f})"
        rows.append([name, "50", "32 x 6-D", f"{gps:,.0f}", f"{1e3 / gps:.2f}", f"{compile_s[c]:.1f}", vs])
    if evo is None:
        rows.append(["evosax SimpleGA (baseline)", "50", "864 numbers", "not installed: pip install -e '.[bench]'",
                     "", "", ""])
    else:
        from importlib.metadata import version

        gps = G / np.median(times[-1])
        rows.append([f"evosax {version('evosax')} SimpleGA (baseline)", "50", "864 numbers", f"{gps:,.0f}",
                     f"{1e3 / gps:.2f}", f"{compile_s[-1]:.1f}", "1.00x"])
    header = ["case", "population", "capacity x dim", "generations/s (all runs)", "ms/generation", "compile s",
              "vs evosax (median of rounds)"]
    report("GA engine throughput (`benchmarks/bench_ga.py`)", table(header, rows),
           {"fitness": "trivial", "generations per call": G, "rounds": a.repeats,
            "xla": "jax defaults" if _DEFAULTS else "rfvjax.xla.configure()"}, save=not a.no_record)


if __name__ == "__main__":
    main()
