"""Plant closed-loop throughput: controller-steps/s of rfvjax against a NumPy/SciPy loop.

The workload is the fitness evaluation of the plant task (paper section 5.1): every controller
drives the plant for 250 steps against the reference, its memberships recomputed at every step.
The baseline is the obvious NumPy/SciPy implementation: one ``scipy.spatial.Delaunay`` per
controller, then per step ``find_simplex`` + barycentric weights + consequents + plant, in
plain Python (one core). rfvjax runs whole populations in one jitted program (compacted warm
dual simplex, ``rfvjax.controller.population_closed_loop``), one population on one device and
50 runs x 50 sharded over the host devices (as ``rfvjax plant`` does).

The controllers are GA-like (8 to 20 rules) plus the cube's corners, so scipy's hull covers the
whole domain and both compute the same thing. Compile time apart; median of repeats. Appends to
benchmarks/RESULTS.md unless --no-record.
"""

from __future__ import annotations

try:  # run as a module or as a script from benchmarks/ (neither imports jax: no backend yet)
    from benchmarks._record import configure_xla, median_time, report, table
except ImportError:  # pragma: no cover
    from _record import configure_xla, median_time, report, table

# The commands' settings (rfvjax.xla); RFVJAX_XLA_DEFAULTS=1 measures jax's defaults.
configure_xla(devices="cores")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from rfvjax.testing import python_closed_loop  # noqa: E402


def population(rng, P, K=40):
    """GA-like plant controllers: the cube's 8 corners + 0..12 random rules, N(0, 0.5) consequents."""
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T
    sites = rng.random((P, K, 3))
    sites[:, :8] = corners
    n_rules = rng.integers(8, 21, P)
    active = np.arange(K)[None] < n_rules[:, None]
    coeffs = rng.normal(0, 0.5, (P, K, 2, 4))
    coeffs[:, :, 1, 0] += 0.5  # internal unit around the middle of its range
    return sites, coeffs, active


def run(repeats=5, baseline_controllers=50):
    import jax
    import jax.numpy as jnp

    from rfvjax.controller import Controller
    from rfvjax.evolution import per_device, shard_runs
    from rfvjax.tasks import plant

    spec = plant.make_spec()
    yr = plant.reference()
    rng = np.random.default_rng(0)
    rows = []

    # NumPy/SciPy baseline, one controller at a time.
    s, c, a = population(rng, baseline_controllers)
    big = spec.out_of_hull == "large-simplex"  # the baseline computes what rfvjax computes
    t = median_time(lambda: [python_closed_loop(s[i], c[i], a[i], yr, large_simplex=big) for i in range(len(s))],
                    max(1, repeats // 2))
    base = len(s) * plant.T / t
    rows.append(["NumPy/SciPy loop (1 core)", len(s), "-", f"{base:,.0f}", "1.00x"])

    def to_ctrl(s, c, a):
        return Controller(jnp.asarray(s, jnp.float32), jnp.asarray(c, jnp.float32), jnp.asarray(a),
                          jnp.zeros(a.shape, bool))

    fit = plant.paper_fitness(spec)
    for label, R in (("rfvjax, one population (1 device)", 1), ("rfvjax, 50 runs x 50 sharded", 50)):
        P = 50 * R
        pop = to_ctrl(*population(rng, P))
        devices = len(jax.devices()) if R > 1 and R % len(jax.devices()) == 0 else 1
        f = jax.jit(per_device(fit, devices))  # as evolve shards its runs
        pop = shard_runs(pop, devices)
        t0 = time.perf_counter()
        jax.block_until_ready(f(pop))
        compile_s = time.perf_counter() - t0
        t = median_time(lambda: jax.block_until_ready(f(pop)), repeats)
        rate = P * plant.T / t
        rows.append([label, P, f"{compile_s:.1f}", f"{rate:,.0f}", f"{rate / base:.2f}x"])
    return rows


def protocol_table(paths) -> str:
    """Table 1 from ``rfvjax plant`` results folders (their summary.json), paper first."""
    import json

    from rfvjax.experiments.plant import table1

    return table1([json.loads((Path(p) / "summary.json").read_text()) for p in paths], benchmark=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--protocol", nargs="+", metavar="RESULTS_DIR",
                    help="instead: tabulate finished `rfvjax plant` results folders (Table 1)")
    a = ap.parse_args(argv)
    if a.protocol:
        report("Plant protocol (paper Table 1)", protocol_table(a.protocol),
               {"command": "rfvjax plant [--finetune]; python -m benchmarks.bench_plant --protocol DIRS"},
               save=not a.no_record)
        return
    rows = run(a.repeats)
    report("Plant closed loop: controller-steps/s (250 steps, K=40, float32)",
           table(["implementation", "controllers", "compile s", "controller-steps/s", "vs baseline"], rows),
           {"repeats": a.repeats, "command": "python -m benchmarks.bench_plant"}, save=not a.no_record)


if __name__ == "__main__":
    main()
