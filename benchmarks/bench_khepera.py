"""Khepera closed-loop throughput: robot-steps/s of rfvjax (MJX) against native MuJoCo C.

The workload is one generation's fitness evaluation of the robot task (paper section 5.2):
P = 50 RFV controllers (K = 32 rules in 6-D) x 4 training scenarios x 500 control steps, each
step = sensors, one inference step per robot, one physics step.

* **rfvjax**: :func:`rfvjax.tasks.khepera.sim.evaluate`, one jitted program, on one device and
  with the population split over all host devices (``shard_map``, as ``evolve`` shards runs).
* **native**: the same MJCF stepped by MuJoCo C (``mujoco.batch.Batch``, all robots per call, 1
  and 2 threads) with the same sensors and fitness in NumPy (:class:`NativeRobots`), and the
  obvious NumPy/SciPy RFV controller: one ``scipy.spatial.Delaunay`` per controller (its sites
  plus the n + 1 vertices of a bounding simplex, so every query has a simplex), then per step
  ``find_simplex`` for the controller's 4 robots, barycentric weights renormalised over the real
  sites, consequents.

A profile splits rfvjax's step: physics alone (``mjx.step``), physics + sensors (a hand-written
policy), and the full loop (the remainder is the controllers' inference). Compile time apart;
median of repeats. Appends to benchmarks/RESULTS.md unless --no-record. ``--protocol DIRS``
instead tabulates finished ``rfvjax khepera`` results folders next to the paper's Table 2.
"""

from __future__ import annotations

import warnings

try:  # run as a module or as a script from benchmarks/ (neither imports jax: no backend yet)
    from benchmarks._record import configure_xla, median_time, report, table
except ImportError:  # pragma: no cover
    from _record import configure_xla, median_time, report, table

# The commands' settings (rfvjax.xla); RFVJAX_XLA_DEFAULTS=1 measures jax's defaults.
_DEFAULTS = configure_xla(devices="cores")
if _DEFAULTS:  # jax's defaults on purpose: make_world's warning says nothing new
    warnings.filterwarnings("ignore", message="jax did not start under rfvjax's XLA settings")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import Delaunay  # noqa: E402


class ScipyRFV:
    """One RFV controller in NumPy/SciPy (the baseline's inference)."""

    def __init__(self, sites, coeffs, active):
        sites, coeffs = np.asarray(sites, np.float64)[active], np.asarray(coeffs, np.float64)[active]
        n = sites.shape[1]
        v0 = -np.ones(n)  # a simplex around the unit cube: x >= -1, sum(x + 1) <= 3n
        virtual = np.vstack([v0, v0 + 3 * n * np.eye(n)])
        self.tri = Delaunay(np.vstack([sites, virtual]))
        self.k, self.n, self.coeffs = len(sites), n, coeffs

    def __call__(self, I):
        """I (B, n) normalised rule inputs -> outputs (B, m + r)."""
        s = self.tri.find_simplex(I)
        T = self.tri.transform[s]
        b = np.einsum("bij,bj->bi", T[:, :self.n], I - T[:, self.n])
        w = np.concatenate([b, 1 - b.sum(1, keepdims=True)], 1)
        verts = self.tri.simplices[s]
        real = verts < self.k
        w = np.where(real, np.maximum(w, 0), 0.0)
        w /= w.sum(1, keepdims=True)
        c = self.coeffs[np.where(real, verts, 0)]  # (B, n+1, o, n+1)
        rule = c[..., 0] + np.einsum("bvoj,bj->bvo", c[..., 1:], I)
        return np.einsum("bv,bvo->bo", w, rule)


def population(P, K=32, seed=0):
    """GA-like controllers: the GA's own random initial population (7 to 16 rules)."""
    import jax

    from rfvjax.evolution import ga
    from rfvjax.tasks.khepera import sim

    spec = sim.make_spec(capacity=K)
    config = ga.GAConfig(spec=spec, pop_size=P, maximize=True, init_rules=(7, 16))
    return spec, ga.init(jax.random.key(seed), config, ga.default_params()).population


def native_loop(scenarios, pop, steps, nthread, with_controller=True):
    from rfvjax.tasks.khepera.native import NativeRobots

    P, E = pop.sites.shape[0], len(scenarios)
    env = NativeRobots([sc for _ in range(P) for sc in scenarios], nthread=nthread)
    ctrls = ([ScipyRFV(pop.sites[p], pop.coeffs[p], np.asarray(pop.active[p])) for p in range(P)]
             if with_controller else [])
    x = env.reset()
    h = np.zeros((P * E, 1))
    motors = np.full((P * E, 2), 0.5)
    for _ in range(steps):
        if with_controller:
            I = np.clip(np.concatenate([x, h], 1), 0, 1)
            out = np.concatenate([ctrls[p](I[p * E:(p + 1) * E]) for p in range(P)])
            motors, h = out[:, :2], np.clip(out[:, 2:], 0, 1)
        x = env.step(motors)
    return env.fitness


def native_physics(scenarios, P, steps, nthread):
    """Physics only: ``mujoco.batch`` steps every robot with fixed wheel commands."""
    from mujoco.batch import Batch

    from rfvjax.tasks.khepera import mjcf

    b = Batch(mjcf.model(scenarios[0]), nsim=P * len(scenarios), nthread=nthread)
    b.bind("qpos")[:] = np.stack([sc.start for _ in range(P) for sc in scenarios])
    b.bind("ctrl")[:] = [0.05, 0.04, 0.0]
    for _ in range(steps):
        b.step()
    return b.bind("qpos")


def run(P=50, steps=500, repeats=3, native_repeats=1):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from rfvjax.evolution import per_device, shard_runs
    from rfvjax.tasks.khepera import policies, scenario, sim

    scs = scenario.family(scenario.TRAIN)
    E = len(scs)
    world = sim.make_world(scs)
    spec, pop = population(P)
    config = sim.TaskConfig(steps=steps)
    n = P * E * steps
    rows = []

    def timed(label, f, *args, robots=P * E):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        compile_s = time.perf_counter() - t0
        t = median_time(lambda: jax.block_until_ready(f(*args)), repeats)
        return [label, robots, f"{compile_s:.1f}", f"{t:.2f}", f"{robots * steps / t:,.0f}"], robots * steps / t

    # Native baselines first (no JAX threads busy).
    pop_np = jax.tree.map(np.asarray, pop)
    base = None
    for nthread in (1, 2):
        t = median_time(lambda: native_loop(scs, pop_np, steps, nthread), native_repeats)
        rate = n / t
        base = base or rate
        rows.append([f"native MuJoCo C ({nthread} thread{'s' * (nthread > 1)}) + NumPy/SciPy RFV", P * E, "-",
                     f"{t:.2f}", f"{rate:,.0f}"])
    t = median_time(lambda: native_loop(scs, pop_np, steps, 1, with_controller=False), native_repeats)
    rows.append(["  native MuJoCo C (1 thread), physics + NumPy sensors, no controller", P * E, "-", f"{t:.2f}",
                 f"{n / t:,.0f}"])
    for nthread in (1, 2):
        t = median_time(lambda: native_physics(scs, P, steps, nthread), native_repeats)
        rows.append([f"  native MuJoCo C ({nthread} thread{'s' * (nthread > 1)}), mj_step alone", P * E, "-",
                     f"{t:.2f}", f"{n / t:,.0f}"])

    f1 = jax.jit(lambda p: sim.evaluate(world, spec, p, config).fitness)
    row, full = timed("rfvjax MJX, 1 device", f1, pop)
    rows.append(row)
    devices = len(jax.devices())
    if devices > 1 and P % devices == 0:
        fs = jax.jit(per_device(lambda p: sim.evaluate(world, spec, p, config).fitness, devices))
        row, _ = timed(f"rfvjax MJX, population sharded over {devices} devices", fs, shard_runs(pop, devices))
        rows.append(row)

    # Profile (1 device): physics alone, physics + sensors, full loop.
    big = sim.make_world([sc for _ in range(P) for sc in scs])
    pol = jax.jit(lambda w: sim.run_policy(w, policies.braitenberg, policies.MEMORY0, config)[0])
    row, env_rate = timed("  profile: MJX physics + sensors + fitness, hand-written policy", pol, big)
    rows.append(row)

    def physics(w):
        d0 = jax.vmap(lambda q: mjx.make_data(w.mx).replace(qpos=q))(w.start)

        def body(d, i):
            u = jnp.stack([0.05 + 0.01 * jnp.sin(i + d.qpos[:, 0]), jnp.full(d.qpos.shape[:1], 0.04),
                           jnp.zeros(d.qpos.shape[:1])], 1)
            return jax.vmap(lambda dd, uu: mjx.step(w.mx, dd.replace(ctrl=uu)))(d, u), ()

        d, _ = jax.lax.scan(body, d0, jnp.arange(steps, dtype=jnp.float32))
        return d.qpos

    row, phys_rate = timed("  profile: mjx.step alone", jax.jit(physics), big)
    rows.append(row)
    us = lambda r: 1e6 / r  # noqa: E731
    # The profile rows run P x E robots with no controller; the differences are per robot-step.
    shares = {"physics (mjx.step)": us(phys_rate), "sensors, rays, fitness": us(env_rate) - us(phys_rate),
              "RFV inference (membership)": us(full) - us(env_rate)}
    rows = [r + [f"{base and float(r[-1].replace(',', '')) / base:.2f}x"] for r in rows]
    return rows, shares


def protocol_table(paths) -> str:
    """Table 2 from ``rfvjax khepera`` results folders (their summary.json), paper first."""
    import json
    from pathlib import Path

    from rfvjax.experiments.khepera import table2

    summaries = []
    for p in paths:
        s = json.loads((Path(p) / "summary.json").read_text())
        if "fitness_bound" not in s:  # a folder written before the bound was in the summary: it depends only on
            from rfvjax.tasks.khepera import scenario, sim  # the protocol

            pr = s["protocol"]
            s["fitness_bound"] = {"mean": float(sim.fitness_bound(scenario.family(pr["train"]), pr["steps"]).mean())}
        summaries.append(s)
    return table2(summaries, benchmark=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pop", type=int, default=50)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--protocol", nargs="+", metavar="RESULTS_DIR",
                    help="instead: tabulate finished `rfvjax khepera` results folders (Table 2)")
    a = ap.parse_args(argv)
    if a.protocol:
        report("Khepera protocol (paper Table 2)", protocol_table(a.protocol),
               {"command": "rfvjax khepera --full; python -m benchmarks.bench_khepera --protocol DIRS"},
               save=not a.no_record)
        return
    rows, shares = run(a.pop, a.steps, a.repeats)
    text = table(["implementation", "robots", "compile s", "run s", "robot-steps/s", "vs native 1 thread"], rows)
    total = sum(shares.values())
    text += "\n\nWhere an MJX robot-step goes (1 device, microseconds per robot-step):\n\n" + table(
        ["part", "us", "share"], [[k, f"{v:.2f}", f"{v / total:.0%}"] for k, v in shares.items()])
    report(f"Khepera closed loop: robot-steps/s ({a.pop} controllers K=32 x 4 scenarios x {a.steps} steps, float32)",
           text, {"repeats": a.repeats, "command": "python -m benchmarks.bench_khepera"}, save=not a.no_record)


if __name__ == "__main__":
    main()
