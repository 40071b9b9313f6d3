"""The batched warm solve's schedule: rounds sized to the lanes left against fixed stages.

In a closed loop every robot's membership is a warm dual-simplex solve, batched over all robots
(:func:`rfvjax.delaunay.solve_dual_batch`); the batch must not wait for its slowest lane at
every pivot, so unfinished lanes are gathered into smaller batches. The workload is one
fitness evaluation of the Khepera task (P controllers x 4 training scenarios x 500 steps, the
paper arena) for the GA's own initial populations, plain and seeded with Table 3's a-priori
rules, noise-free and under the simulator's noise (``TaskConfig(simulator_noise=True)``).

* **fixed stages** (the baseline, rfvjax's schedule before this one, kept here): every lane gets
  the feasibility test, then halving batches of B/2, B/4, B/8, B/16 lanes get 1, 2, 3, 4 more
  pivots, then what is left goes B/32 lanes a round, or all at once if more than four rounds'
  worth remain.
* **sized rounds** (rfvjax's): round r gives the unfinished lanes 1, 2, 3, 4, then unlimited
  pivots, in the smallest of B, B/2, ..., B/32 lanes that holds them (``sized_rounds``).

Both give every lane the bits it gets alone; the table checks that the fitnesses are equal.
Both variants are compiled ahead and timed alternately in one process (median of repeats),
compile time apart. Appends to benchmarks/RESULTS.md unless --no-record.
"""

from __future__ import annotations

from rfvjax import xla  # noqa: E402  (no backend yet)

xla.configure()

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfvjax import delaunay, rules  # noqa: E402
from rfvjax.delaunay.compaction import compact_round, finish_lanes, take  # noqa: E402
from rfvjax.delaunay.lp import MAX_DUAL_PIVOTS  # noqa: E402
from rfvjax.delaunay.simplex import _dual_result, _dual_run, _dual_start  # noqa: E402

try:
    from benchmarks._record import report, table
except ImportError:  # run as a script from benchmarks/
    from _record import report, table


def fixed_stages(ss, st, x, first_cap=0, stages=((2, 1), (4, 2), (8, 3), (16, 4)), last=32):
    """The previous schedule of ``solve_dual_batch`` (the baseline)."""
    B = x.shape[0]

    def todo(c):
        return c.go & (c.st.pivots < MAX_DUAL_PIVOTS)

    def run_for(cap):
        def run(c, idx):
            s, q = (ss, x) if idx is None else (take(ss, idx), x[idx])
            return jax.vmap(_dual_run)(s, c, q, jnp.minimum(c.st.pivots + cap, MAX_DUAL_PIVOTS))

        return run

    c = jax.vmap(_dual_start)(ss, st, x)
    c = run_for(first_cap)(c, None)
    for div, cap in stages:
        c = compact_round(c, todo(c), max(1, B // div), run_for(cap))
    c = finish_lanes(c, todo, max(1, B // last), 4, run_for(MAX_DUAL_PIVOTS))
    return jax.vmap(_dual_result)(ss, c)


def population(P, apriori: bool, seed=0):
    from rfvjax.evolution import ga
    from rfvjax.tasks import khepera as K

    spec = K.make_spec()
    seeded = rules.load(K.apriori_path(), spec=spec)[1] if apriori else None
    config = ga.GAConfig(spec=spec, pop_size=P, maximize=True, init_rules=(spec.n_rule_inputs + 1, 16))
    return spec, ga.init(jax.random.key(seed), config, ga.default_params(), apriori=seeded).population


def compiled(fn, solver, *args):
    """``fn`` compiled with ``solver`` as the closed loop's batched solve (looked up at trace time)."""
    default = delaunay.solve_dual_batch
    delaunay.solve_dual_batch = solver
    try:
        t0 = time.perf_counter()
        exe = jax.jit(fn).lower(*args).compile()
        return exe, time.perf_counter() - t0
    finally:
        delaunay.solve_dual_batch = default


def run(P=50, steps=500, repeats=3, cases=("plain", "apriori"), noises=(False, True)):
    from rfvjax.tasks import khepera as K
    from rfvjax.tasks.khepera import sim

    world = sim.make_world(K.family(K.TRAIN, arena="paper"))
    E = world.start.shape[0]
    variants = {"fixed stages": fixed_stages, "sized rounds": delaunay.solve_dual_batch}
    header = ["population", "noise", "robots", "fixed stages (s)", "sized rounds (s)", "speed-up",
              "compile fixed / sized (s)", "fitness bits equal"]
    rows = []
    key = jax.random.key(5)
    for noisy in noises:
        config = sim.TaskConfig(steps=steps, simulator_noise=noisy)
        for case in cases:
            spec, pop = population(P, case == "apriori")

            def fn(pop, key):
                return sim.evaluate(world, spec, pop, config, key).per_scenario

            # A new function object per variant: jax caches traces by function, and the solver
            # is looked up at trace time.
            exes = {v: compiled(lambda p, k: fn(p, k), s, pop, key) for v, s in variants.items()}
            times, outs = {v: [] for v in variants}, {}
            for _ in range(repeats):  # alternated, so drifts of the machine hit both
                for v, (exe, _) in exes.items():
                    t0 = time.perf_counter()
                    outs[v] = np.asarray(exe(pop, key))
                    times[v].append(time.perf_counter() - t0)
            a, b = (float(np.median(times[v])) for v in variants)
            rows.append([f"{case} (GA's initial population)", "the simulator's" if noisy else "none", P * E,
                         f"{a:.2f}", f"{b:.2f}", f"{a / b:.2f}x",
                         " / ".join(f"{exes[v][1]:.0f}" for v in variants),
                         str(np.array_equal(outs["fixed stages"], outs["sized rounds"]))])
            print(" | ".join(map(str, rows[-1])), flush=True)
    return header, rows, {"P": P, "steps": steps, "repeats": repeats}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pop-size", type=int, default=50)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args()
    header, rows, meta = run(P=a.pop_size, steps=a.steps, repeats=a.repeats)
    report("Batched warm solve: sized rounds against fixed stages (Khepera evaluation)", table(header, rows), meta,
           save=not a.no_record)


if __name__ == "__main__":
    main()
