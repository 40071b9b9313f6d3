"""Why the a-priori condition lags: how much membership weight the frozen rules carry on the path.

For the paper's Table 3 rules alone and for the best controllers of an ``rfvjax khepera``
results folder (``best_plain.json``, ``best_apriori.json``, those it has), runs the four
training scenarios of the folder's arena (its ``summary.json``; the experiment's default without
one) for 500 steps and prints, per scenario, how long the robot lasts, the turns
it takes, the share of the membership weight on frozen (a-priori) rules along its path and its
mean forward speed; then, per controller, the firing table of its rules over the four paths
together (:func:`rfvjax.describe.firing_table`). Paths end at the first bump, as the fitness does.
``rfvjax rules FILE --trajectory SCENARIO`` gives the same statistics for one scenario.

    python -m benchmarks.analyse_khepera_apriori results/khepera
"""

from __future__ import annotations

from rfvjax import xla  # noqa: E402  (no backend yet)

# MJX batch-invariant, as in the commands: each robot gets the bits it gets in the experiment.
# Before the imports below, which create jax arrays.
xla.configure()

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rfvjax import describe, rules  # noqa: E402
from rfvjax.controller import Controller, normalize_inputs  # noqa: E402
from rfvjax.jsonio import read_json  # noqa: E402
from rfvjax.tasks.khepera import apriori_path, scenario, sim  # noqa: E402

STEPS = 500


def _paths(spec, tr, i, E):
    """Controller ``i``'s normalised inputs on each scenario up to its first bump: [(T_e, 6), ...].

    Step t's query is I = x(t) : h(t - 1), the internal unit fed back (0 before the first step),
    exactly what the controller saw.
    """
    norm = jax.vmap(lambda x, h: normalize_inputs(spec, x, h))
    out = []
    for e in range(E):
        T = max(int(tr["alive"][i, e].sum()), 1)  # alive[t]: no bump before step t
        h_prev = np.concatenate([np.zeros((1, 1), tr["h"].dtype), tr["h"][i, e, :T - 1]])
        out.append(np.asarray(norm(jnp.asarray(tr["inputs"][i, e, :T]), jnp.asarray(h_prev))))
    return out


def _arena(out: Path) -> str:
    """The arena the folder's controllers were evolved in (its summary.json; a summary without
    the key predates the paper arena: the H-tree), else the experiment's default."""
    from rfvjax.experiments import khepera

    summary = out / "summary.json"
    if summary.is_file():
        return read_json(summary)["protocol"].get("arena") or "htree"
    return khepera.ARENAS[0]


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit(__doc__)
    out = Path(argv[0])
    spec = sim.make_spec(capacity=32)
    arena = _arena(out)
    scs = scenario.family(scenario.TRAIN, arena=arena)
    print(f"the four training scenarios of the {arena} arena, {STEPS} steps")
    world = sim.make_world(scs)
    files = {"Table 3 alone": apriori_path()}
    for c in ("plain", "apriori"):
        if (out / f"best_{c}.json").exists():
            files[f"best {c}"] = out / f"best_{c}.json"
    if len(files) == 1:
        print(f"note: no best_plain.json or best_apriori.json in {out}; only the Table 3 rules", file=sys.stderr)
    ctrls = {name: rules.load(f, spec=spec)[1] for name, f in files.items()}
    pop = Controller(*(jnp.stack([jnp.asarray(getattr(c, f)) for c in ctrls.values()]) for f in Controller._fields))
    ev = sim.evaluate_jit(world, spec, pop, sim.TaskConfig(steps=STEPS), record=True)
    tr = jax.tree.map(np.asarray, ev.trajectory)
    for i, (name, c) in enumerate(ctrls.items()):
        paths = _paths(spec, tr, i, len(scs))
        # One membership batch for the four paths together (one compilation per controller),
        # split back by scenario for the per-scenario lines.
        st = describe.firing(spec, c, np.concatenate(paths))
        ends = np.cumsum([len(p) for p in paths])[:-1]
        print(f"{name} ({files[name]}): {int(np.asarray(c.active).sum())} rules ({int(st['frozen'].sum())} frozen), "
              f"fitness {float(ev.fitness[i]):.4f}")
        for e, (sc, mu) in enumerate(zip(scs, np.split(st["membership"], ends))):
            T = len(mu)
            v = np.clip(tr["motors"][i, e, :T].mean(1), 0, 1).mean()
            print(f"  {sc.name}: {T} steps before a bump or the end, turns "
                  f"{scenario.turns_taken(sc, tr['pose'][i, e, :T, :2])} (want {list(sc.turns)}), frozen weight "
                  f"{mu[:, st['frozen']].sum(1).mean():.2f}, mean v {v:.2f}")
        print(describe.firing_table(st) + " (the four paths together)\n")


if __name__ == "__main__":
    main()
