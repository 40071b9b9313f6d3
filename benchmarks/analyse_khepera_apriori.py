"""Why the a-priori condition lags: how much membership weight the frozen rules carry on the path.

For the paper's Table 3 rules alone and for the best controllers of an ``rfvjax khepera``
results folder, runs the four training scenarios for 500 steps and prints, per scenario, how
long the robot lasts, the turns it takes, the mean share of the membership weight on frozen
(a-priori) rules along its path, and its mean forward speed.

    python -m benchmarks.analyse_khepera_apriori results/khepera
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax import delaunay, rules
from rfvjax.controller import Controller
from rfvjax.tasks.khepera import apriori_path, scenario, sim


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit(__doc__)
    out = argv[0]
    spec = sim.make_spec(capacity=32)
    scs = scenario.family(scenario.TRAIN)
    world = sim.make_world(scs)
    ctrls = {"Table 3 alone": rules.load(apriori_path(), spec=spec)[1]}
    for c in ("plain", "apriori"):
        ctrls[f"best {c}"] = rules.load(f"{out}/best_{c}.json", spec=spec)[1]
    pop = Controller(*(jnp.stack([jnp.asarray(getattr(c, f)) for c in ctrls.values()]) for f in Controller._fields))
    ev = sim.evaluate_jit(world, spec, pop, sim.TaskConfig(steps=500), record=True)
    tr = jax.tree.map(np.asarray, ev.trajectory)
    mem = jax.jit(jax.vmap(delaunay.membership, in_axes=(None, None, 0)))
    for i, (name, c) in enumerate(ctrls.items()):
        frozen = np.asarray(c.frozen) & np.asarray(c.active)
        print(f"{name}: {int(np.asarray(c.active).sum())} rules ({int(frozen.sum())} frozen), "
              f"fitness {float(ev.fitness[i]):.4f}")
        for e, sc in enumerate(scs):
            T = int(tr["alive"][i, e].sum())
            h_prev = np.concatenate([np.zeros((1, 1)), tr["h"][i, e, :T - 1]])  # the unit fed back
            x = np.clip(np.concatenate([tr["inputs"][i, e, :T], h_prev], 1), 0, 1).astype(np.float32)
            mu = np.asarray(mem(jnp.asarray(c.sites), jnp.asarray(c.active), jnp.asarray(x)))
            v = np.clip(tr["motors"][i, e, :T].mean(1), 0, 1).mean()
            print(f"  {sc.name}: {T} steps before a bump or the end, turns "
                  f"{scenario.turns_taken(sc, tr['pose'][i, e, :T, :2])} (want {list(sc.turns)}), frozen weight "
                  f"{mu[:, frozen].sum(1).mean():.2f}, mean v {v:.2f}")


if __name__ == "__main__":
    main()
