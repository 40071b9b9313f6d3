"""The batched warm solve's schedule: rounds sized to the lanes left against fixed stages.

In a closed loop every robot's membership is a warm dual-simplex solve, batched over all robots
(:func:`rfvjax.delaunay.solve_dual_batch`); the batch must not wait for its slowest lane at
every pivot, so unfinished lanes are gathered into smaller batches. The workload is one
fitness evaluation of the Khepera task (P controllers x 4 training scenarios x 500 steps, the
paper arena) for the GA's own initial populations, plain and seeded with Table 3's a-priori
rules, noise-free and under the simulator's noise (``TaskConfig(simulator_noise=True)``), and,
with ``--checkpoint``, for populations evolved by ``rfvjax khepera`` (the first ``--runs`` runs'
populations of a checkpoint, under the noise that run evolved with). Evolved populations are the
case that matters: their inputs sit on the thin simplices their rules grew, and they pivot more.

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


def evolved_population(path, runs: int):
    """The populations of the first ``runs`` runs of a ``rfvjax khepera`` checkpoint, stacked
    into one, and whether that run evolved under the simulator's noise.

    Read as plain arrays (``allow_pickle=False``) and checked against the task's controller
    shapes, so a wrong file stops with a message instead of a shape error inside jit."""
    from rfvjax import controller as C
    from rfvjax.evolution import checkpoint
    from rfvjax.tasks import khepera as K

    meta = checkpoint.read_meta(path)  # validates format and version
    task = meta.get("task") or {}
    # The run's own membership rule (part of what its controllers compute); files written before
    # the rule was recorded used the legacy one, as resuming assumes.
    spec = K.make_spec(out_of_hull=meta.get("out_of_hull", delaunay.LEGACY_OUT_OF_HULL))
    K_, n, m = spec.capacity, spec.n_rule_inputs, spec.n_rule_outputs
    want = [(K_, n), (K_, m, n + 1), (K_,), (K_,)]
    with np.load(path, allow_pickle=False) as z:
        leaves = [z[f"leaf_{i}"] if f"leaf_{i}" in z.files else None for i in range(4)]
    for i, (a, w) in enumerate(zip(leaves, want)):
        if a is None or a.ndim != len(w) + 2 or a.shape[2:] != w:
            raise SystemExit(f"{path}: array {i} is {None if a is None else a.shape}, expected (runs, P) + {w}: "
                             "not a checkpoint of `rfvjax khepera`'s population")
    runs = min(runs, leaves[0].shape[0])
    pop = C.Controller(*(jnp.asarray(a[:runs].reshape((-1,) + a.shape[2:])) for a in leaves))
    return spec, pop, bool(task.get("simulator_noise", False)), runs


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


def run(P=50, steps=500, repeats=3, cases=("plain", "apriori"), noises=(False, True), checkpoints=(), runs=4):
    from rfvjax.tasks import khepera as K
    from rfvjax.tasks.khepera import sim

    world = sim.make_world(K.family(K.TRAIN, arena="paper"))
    E = world.start.shape[0]
    variants = {"fixed stages": fixed_stages, "sized rounds": delaunay.solve_dual_batch}
    header = ["population", "noise", "robots", "fixed stages (s)", "sized rounds (s)", "speed-up",
              "compile fixed / sized (s)", "fitness bits equal"]
    workloads = [(f"{case} (GA's initial population)", noisy, *population(P, case == "apriori"))
                 for noisy in noises for case in cases]
    for path in checkpoints:
        spec, pop, noisy, n = evolved_population(path, runs)
        workloads.append((f"evolved: {path} ({n} runs' populations)", noisy, spec, pop))
    rows, cache = [], {}
    key = jax.random.key(5)
    for label, noisy, spec, pop in workloads:
        shape = (noisy, spec, pop.sites.shape)
        if shape not in cache:  # one compile per noise, controller spec and population shape
            config = sim.TaskConfig(steps=steps, simulator_noise=noisy)

            def fn(pop, key, config=config):
                return sim.evaluate(world, spec, pop, config, key).per_scenario

            print(f"compiling {len(variants)} variants for {pop.sites.shape[0]} controllers, noise "
                  f"{'on' if noisy else 'off'}...", flush=True)
            # A new function object per variant: jax caches traces by function, and the solver
            # is looked up at trace time.
            cache[shape] = {v: compiled(lambda p, k: fn(p, k), s, pop, key) for v, s in variants.items()}
        exes = cache[shape]
        times, outs = {v: [] for v in variants}, {}
        for _ in range(repeats):  # alternated, so drifts of the machine hit both
            for v, (exe, _) in exes.items():
                t0 = time.perf_counter()
                outs[v] = np.asarray(exe(pop, key))
                times[v].append(time.perf_counter() - t0)
        a, b = (float(np.median(times[v])) for v in variants)
        rows.append([label, "the simulator's" if noisy else "none", pop.sites.shape[0] * E,
                     f"{a:.2f}", f"{b:.2f}", f"{a / b:.2f}x",
                     " / ".join(f"{exes[v][1]:.0f}" for v in variants),
                     str(np.array_equal(outs["fixed stages"], outs["sized rounds"]))])
        print(" | ".join(map(str, rows[-1])), flush=True)
    return header, rows, {"P": P, "steps": steps, "repeats": repeats, "checkpoint runs": runs}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pop-size", type=int, default=50)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--checkpoint", nargs="*", default=[], metavar="NPZ",
                    help="also time the populations of these `rfvjax khepera` checkpoints")
    ap.add_argument("--runs", type=int, default=4, help="runs' populations taken from each checkpoint")
    ap.add_argument("--no-initial", action="store_true",
                    help="skip the GA's initial populations (both noises, plain and a-priori)")
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args()
    cases = () if a.no_initial else ("plain", "apriori")
    header, rows, meta = run(P=a.pop_size, steps=a.steps, repeats=a.repeats, cases=cases,
                             checkpoints=a.checkpoint, runs=a.runs)
    report("Batched warm solve: sized rounds against fixed stages (Khepera evaluation)", table(header, rows), meta,
           save=not a.no_record)


if __name__ == "__main__":
    main()
