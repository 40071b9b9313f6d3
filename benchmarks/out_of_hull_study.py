"""The out-of-hull rule, studied (issue 12): how much of a controller's behaviour it decides, and
what each rule gives on both experiments.

For each rule of :data:`rfvjax.delaunay.OUT_OF_HULL` this runs

* the plant experiment, reduced (``--plant-runs`` x ``--plant-generations``, the paper's GA
  otherwise), and for its best controller the fraction of closed-loop steps whose input lies
  outside the sites' convex hull (:func:`rfvjax.delaunay.outside_hull`), where only the rule speaks;
* the Khepera experiment, reduced (``--khepera-runs`` x ``--khepera-generations``, both
  conditions), with the same fraction along the best controllers' evaluation paths;
* Table 3 alone (the a-priori rules, no evolution) on the eight scenarios: fitness, first bump,
  and whether the flag means "a lamp was seen" up to the first junction.

Results go to ``--out`` (default ``results/out_of_hull``): one results folder per experiment
and rule, ``study.json`` and ``study.md``. The numbers are deterministic; the wall times are
the only figures a busy machine changes.

    python benchmarks/out_of_hull_study.py [--plant-runs 10] [--khepera-runs 2] ...
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

OUTSIDE = 1e-5  # virtual weight above which a query counts as outside the hull (float32 noise ~1e-6)


def _outside_fraction(spec, ctrl, I) -> float:
    import jax.numpy as jnp

    from rfvjax import delaunay

    w = np.asarray(delaunay.outside_hull(ctrl.sites, ctrl.active, jnp.asarray(I, ctrl.sites.dtype)))
    return float(np.mean(w > OUTSIDE))


def plant_inputs(spec, ctrl, yr):
    """The normalised inputs I(t) = [y_r(t+1), y_p(t), h(t)] of the closed loop on ``yr``."""
    import jax
    import jax.numpy as jnp

    from rfvjax import controller
    from rfvjax.tasks import plant

    yp, _, h, _ = (np.asarray(a) for a in plant.simulate(spec, ctrl, jnp.asarray(yr)))
    yp_prev = np.concatenate([[0.0], yp[:-1]]).astype(yp.dtype)
    h_prev = np.concatenate([[0.0], h[:-1]]).astype(h.dtype)
    x = np.stack([np.asarray(yr, yp.dtype), yp_prev], 1)
    norm = jax.vmap(lambda xx, hh: controller.normalize_inputs(spec, xx, hh))
    return np.asarray(norm(jnp.asarray(x), jnp.asarray(h_prev[:, None])))


def plant_rows(out: Path, rules_, runs: int, generations: int) -> list[dict]:
    from rfvjax import rules
    from rfvjax.experiments import plant as experiment
    from rfvjax.tasks import plant

    rows = []
    for rule in rules_:
        t0 = time.perf_counter()
        s = experiment.run(out / f"plant_{rule}", runs=runs, generations=generations, out_of_hull=rule)
        spec, best = rules.load(out / f"plant_{rule}" / "best_rules.json")
        held = plant.reference(plant.excitation(**experiment.HELD_OUT))
        rows.append({"experiment": "plant", "rule": rule, "runs": runs, "generations": generations,
                     "mean": s["rms"]["mean"], "best": s["rms"]["best"], "std": s["rms"]["std"],
                     "best_held_out": s["best_rms_held_out"], "best_rules": s["best_rules"],
                     "outside_train": _outside_fraction(spec, best, plant_inputs(spec, best, plant.reference())),
                     "outside_held_out": _outside_fraction(spec, best, plant_inputs(spec, best, held)),
                     "wall_s": time.perf_counter() - t0})
    return rows


def khepera_inputs(spec, ctrls, scenarios, steps):
    """Per controller (leading axis) and scenario: the normalised inputs I(t) = x(t):h(t-1) of the
    steps that count (before a bump or arrival), as a list over controllers of (E, T, n) arrays
    and (E, T) masks, plus the evaluation."""
    import jax
    import jax.numpy as jnp

    from rfvjax import controller
    from rfvjax.tasks.khepera import sim

    ev = sim.evaluate_jit(sim.make_world(scenarios), spec, ctrls, sim.TaskConfig(steps=steps), record=True)
    tr = jax.tree.map(np.asarray, ev.trajectory)
    x, h = tr["inputs"], tr["h"]  # (P, E, T, 5), (P, E, T, 1)
    h_prev = np.concatenate([np.zeros_like(h[:, :, :1]), h[:, :, :-1]], axis=2)
    norm = jax.vmap(lambda xx, hh: controller.normalize_inputs(spec, xx, hh))
    I = np.asarray(norm(jnp.asarray(x.reshape(-1, 5)), jnp.asarray(h_prev.reshape(-1, 1)))).reshape(x.shape[:3] + (6,))
    counts = tr["alive"].astype(bool)
    if "arrived" in tr:
        counts &= ~np.concatenate([np.zeros_like(tr["arrived"][:, :, :1]), tr["arrived"][:, :, :-1]], 2).astype(bool)
    return I, counts, ev, tr


def _khepera_outside(spec, ctrl, I, counts) -> float:
    return _outside_fraction(spec, ctrl, I[counts]) if counts.any() else float("nan")


def khepera_rows(out: Path, rules_, runs: int, generations: int, arena: str) -> list[dict]:
    import jax

    from rfvjax import rules
    from rfvjax.experiments import khepera as experiment
    from rfvjax.tasks.khepera.maze import TRAIN, family

    rows = []
    scs = family(arena=arena)
    train = np.array([sc.name in TRAIN for sc in scs])
    for rule in rules_:
        t0 = time.perf_counter()
        folder = out / f"khepera_{arena}_{rule}"
        s = experiment.run(folder, runs=runs, generations=generations, out_of_hull=rule, arena=arena)
        for cond, res in s["conditions"].items():
            spec, best = rules.load(folder / f"best_{cond}.json")
            one = jax.tree.map(lambda a: a[None], best)
            I, counts, ev, _ = khepera_inputs(spec, one, scs, s["protocol"]["eval_steps"])
            rows.append({"experiment": f"khepera {arena}", "condition": cond, "rule": rule, "runs": runs,
                         "generations": generations, "mean": res["fitness"]["mean"], "best": res["fitness"]["best"],
                         "std": res["fitness"]["std"],
                         "best_held_out": float(np.asarray(ev.per_scenario)[0][~train].mean()),
                         "best_rules": int(np.asarray(best.active).sum()),
                         "held_out_turns_correct": res["best_controller"]["held_out_turns_correct"],
                         "semantics": res["best_controller"]["semantics"],
                         "outside_train": _khepera_outside(spec, best, I[0][train], counts[0][train]),
                         "outside_held_out": _khepera_outside(spec, best, I[0][~train], counts[0][~train]),
                         "wall_s": time.perf_counter() - t0})
    return rows


def table3_rows(rules_, arena: str, steps: int = 500) -> list[dict]:
    """Table 3 alone on the eight scenarios: fitness, bumps, and the flag up to the first junction
    (>= 0.9 once a lamp has been seen, <= 0.1 while none has)."""
    import jax

    from rfvjax import rules
    from rfvjax.tasks import khepera as K
    from rfvjax.tasks.khepera import sim
    from rfvjax.tasks.khepera.maze import family

    scs = family(arena=arena)
    rows = []
    for rule in rules_:
        spec, ctrl = rules.load(K.apriori_path(), spec=sim.make_spec(capacity=32, out_of_hull=rule))
        I, counts, ev, tr = khepera_inputs(spec, jax.tree.map(lambda a: a[None], ctrl), scs, steps)
        ok, first_bump = [], []
        for e, sc in enumerate(scs):
            y1, G, C = tr["h"][0, e, :, 0], tr["inputs"][0, e, :, 4], tr["inputs"][0, e, :, 1]
            wall = int(np.argmax(C > 0)) if (C > 0).any() else len(C)  # J1's front wall (or any) seen
            if sc.lamp_on[0] and (G[:wall] > 0).any():
                gone = int(np.flatnonzero(G[:wall] > 0).max()) + 1  # the lamp is out of sight from here
                ok.append(bool((y1[gone:wall] >= 0.9).all()))
            else:
                ok.append(bool((y1[:wall] <= 0.1).all()) and not sc.lamp_on[0])
            alive = tr["alive"][0, e].astype(bool)
            first_bump.append(int(np.argmin(alive)) if not alive.all() else None)
        rows.append({"arena": arena, "rule": rule, "fitness": float(np.asarray(ev.fitness)[0]),
                     "bumped": int(np.asarray(ev.bumped).sum()), "first_bump_steps": first_bump,
                     "flag_means_lamp_seen_to_J1": int(sum(ok)),
                     "outside_hull": _khepera_outside(spec, ctrl, I[0], counts[0])})
    return rows


def _write(out: Path, rows: list[dict], t3: list[dict]) -> str:
    from rfvjax.experiments.common import atomic_write, markdown_table

    header = ["experiment", "rule", "protocol", "mean", "best", "std", "best's held-out fitness / RMS",
              "best's rules", "best's steps outside hull (train / held out)", "wall s"]
    lines = []
    for r in rows:
        lines.append([r["experiment"] + (f" ({r['condition']})" if "condition" in r else ""), r["rule"],
                      f"{r['runs']} x {r['generations']}", f"{r['mean']:.4f}", f"{r['best']:.4f}", f"{r['std']:.4f}",
                      f"{r['best_held_out']:.4f}", r["best_rules"],
                      f"{r['outside_train']:.0%} / {r['outside_held_out']:.0%}", f"{r['wall_s']:.0f}"])
    table = markdown_table(header, lines)
    if t3:
        table += "\n\nTable 3 alone (no evolution), eight scenarios:\n\n" + markdown_table(
            ["arena", "rule", "fitness", "scenarios bumped", "first bump (steps)", "flag right up to J1 (of 8)",
             "steps outside hull"],
            [[r["arena"], r["rule"], f"{r['fitness']:.4f}", r["bumped"],
              ", ".join("-" if b is None else str(b) for b in r["first_bump_steps"]),
              r["flag_means_lamp_seen_to_J1"], f"{r['outside_hull']:.0%}"] for r in t3])
    atomic_write(out / "study.json", json.dumps({"rows": rows, "table3_alone": t3}, indent=2) + "\n")
    atomic_write(out / "study.md", table + "\n")
    return table


def main(argv=None) -> int:
    from rfvjax import xla

    xla.configure(devices="cores")
    from rfvjax.delaunay import OUT_OF_HULL

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="results/out_of_hull")
    p.add_argument("--rules", nargs="+", default=list(OUT_OF_HULL), choices=OUT_OF_HULL)
    p.add_argument("--plant-runs", type=int, default=10, help="0 skips the plant")
    p.add_argument("--plant-generations", type=int, default=300)
    p.add_argument("--khepera-runs", type=int, default=2, help="0 skips the Khepera protocol")
    p.add_argument("--khepera-generations", type=int, default=25)
    p.add_argument("--arenas", nargs="+", default=["paper"], choices=["paper", "htree"])
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t3 = [r for arena in args.arenas for r in table3_rows(args.rules, arena)]
    rows = plant_rows(out, args.rules, args.plant_runs, args.plant_generations) if args.plant_runs else []
    for arena in args.arenas if args.khepera_runs else ():
        rows += khepera_rows(out, args.rules, args.khepera_runs, args.khepera_generations, arena)
    print(_write(out, rows, t3))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
