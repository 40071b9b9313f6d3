"""What the Khepera arenas allow: planned runs against the upper bound (issue 12).

    python -m benchmarks.khepera_planned [--grid] [--no-record]

A driver that knows its route and reads its pose (:mod:`rfvjax.tasks.khepera.planned`) runs
each arena's training and held-out scenarios, noise-free, 500 steps. The table gives its fitness
beside the route bound (``proximity=False``) and ``sim.fitness_bound`` (which also charges the
proximity floor), the steps at which the run earned more than the per-step bound (none may), and
where the H-tree bound's credit goes, read off the planned run's own steps (mean v, mean
v (1 - d), steps on the spot, the proximity on full-speed steps, the mean term and the mean
per-step bound before and after arrival). ``--grid`` also searches the shuttle's two ends on the
H-tree. The table is appended to ``benchmarks/RESULTS.md`` unless ``--no-record``.
"""

from __future__ import annotations

import argparse

from rfvjax import xla

xla.configure()  # before jax makes an array: the figures are the commands' bits

import numpy as np  # noqa: E402

from benchmarks._record import report, table  # noqa: E402
from rfvjax.tasks.khepera import HELD_OUT, TRAIN, bound, family, planned, sim  # noqa: E402

STEPS = 500
ARRIVED = 0.005  # d (normalised) below which the H-tree robot counts as at its target: 1.6 cm


def planned_run(scenarios, legs: int, near: float = -0.01, far: float = 0.7):
    """(fitness (E,), bumped (E,), trajectory of numpy arrays) of the planned run."""
    w = np.stack([planned.route_and_shuttle(sc, near=near, far=far, legs=legs) for sc in scenarios])
    fit, bumped, tr = planned.run_waypoints_jit(sim.make_world(scenarios), w, sim.TaskConfig(steps=STEPS))
    return np.asarray(fit), np.asarray(bumped), {k: np.asarray(v) for k, v in tr.items()}


def terms(tr) -> np.ndarray:
    """(E, T) what the planned run earned at each step, as the fitness counts it (1 from arrival
    on where the arena ends a trial there, 0 after a bump)."""
    v = np.clip(tr["motors"].mean(-1), 0.0, 1.0)
    term = v * (1 - tr["a"]) * (1 - tr["d"])
    if "arrived" in tr:
        term = np.where(tr["arrived"], 1.0, term)
    return term * tr["alive"]


def breakdown(tr, step_bounds=None) -> dict:
    """Per scenario: mean v, mean v (1 - d), steps on the spot (v < 0.05), median a on full-speed
    steps, first step at the target, mean term before and after it, and with ``step_bounds``
    (E, T) the bound's mean before and after that step."""
    v = np.clip(tr["motors"].mean(-1), 0.0, 1.0) * tr["alive"]
    term = terms(tr)
    out = {"v": v.mean(1), "v(1-d)": (v * (1 - tr["d"])).mean(1), "on the spot": (v < 0.05).sum(1),
           "a at full speed": np.array([np.median(a[s > 0.9]) for a, s in zip(tr["a"], v)])}
    at = np.array([int(np.argmax(d < ARRIVED)) if (d < ARRIVED).any() else STEPS for d in tr["d"]])
    out["at target"] = at
    out["term before"] = np.array([t[:k].mean() if k else np.nan for t, k in zip(term, at)])
    out["term after"] = np.array([t[k:].mean() if k < STEPS else np.nan for t, k in zip(term, at)])
    if step_bounds is not None:
        out["bound before"] = np.array([t[:k].mean() if k else np.nan for t, k in zip(step_bounds, at)])
        out["bound after"] = np.array([t[k:].mean() if k < STEPS else np.nan for t, k in zip(step_bounds, at)])
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", action="store_true", help="also search the H-tree shuttle's two ends")
    p.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = p.parse_args(argv)
    header = ["arena", "scenarios", "planned run: fitness per scenario", "mean", "route bound (mean)",
              "sim.fitness_bound (mean)", "bumps", "steps above the bound"]
    rows, notes = [], []
    for arena, legs in (("paper", 0), ("htree", 24)):
        for label, names in (("TRAIN", TRAIN), ("HELD_OUT", HELD_OUT)):
            scs = family(names, arena=arena)
            fit, bumped, tr = planned_run(scs, legs)
            sb = np.stack([bound.step_bounds(sc, STEPS) for sc in scs])
            route = bound.fitness_bound(scs, STEPS, proximity=False)
            over = int((terms(tr) > sb + 1e-6).sum())  # float32 simulation against a float64 bound
            rows.append([arena, label, ", ".join(f"{f:.4f}" for f in fit), f"{fit.mean():.4f}", f"{route.mean():.4f}",
                         f"{sb.mean():.4f}", str(int(bumped.sum())), str(over)])
            if arena == "htree" and label == "TRAIN":
                b = breakdown(tr, sb)
                notes.append("H-tree TRAIN, per scenario: " + "; ".join(
                    f"{k} " + ", ".join(f"{x:.4g}" for x in vals) for k, vals in b.items()))
    text = table(header, rows) + "\n\n" + "\n".join(notes)
    if args.grid:
        scs = family(TRAIN, arena="htree")
        grid = []
        for near in (-0.02, -0.01, 0.0, 0.02):
            for far in (0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.74):
                fit, bumped, _ = planned_run(scs, 24, near, far)
                grid.append([f"{near:+.2f}", f"{far:.2f}", f"{fit.mean():.4f}", str(int(bumped.sum()))])
        text += "\n\n" + table(["near end (m)", "far end (m)", "H-tree TRAIN mean", "bumps"], grid)
    report("What the Khepera arenas allow: planned runs against the bound (`benchmarks/khepera_planned.py`)",
           text, {"steps": STEPS}, save=not args.no_record)


if __name__ == "__main__":
    main()
