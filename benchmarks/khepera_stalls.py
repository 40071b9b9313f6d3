"""Why Khepera runs stall: each run's best controller of a results folder, read back and replayed.

    python -m benchmarks.khepera_stalls RESULTS_DIR [--escape 0.07] [--no-record]

``RESULTS_DIR`` is a finished ``rfvjax khepera`` folder (its ``summary.json`` and checkpoints).
For every condition and run: the best fitness, the first generation whose best passed
``--escape`` (the fitness of a robot that drives up the first corridor and hits the first
junction's front wall is about 0.06 on the H-tree: passing it means not hitting that wall, by
turning or by stopping short), and the best controller replayed on the training scenarios
(noise-free, the GA's steps: for a noise-free run the replay scores the GA's own figure, bit
for bit): its fitness, the step of its first bump (median over the scenarios), the turns it
takes right, and, while it is within
``--near`` m of the first intersection before its bump, the share of membership weight its
frozen (a-priori) rules carry and its mean wheel commands: whether evolved rules can steer
where the turn must be made. Appends the table to ``benchmarks/RESULTS.md`` unless
``--no-record``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rfvjax import xla

xla.configure()  # before jax makes an array: replays must be the commands' bits

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._record import report, table  # noqa: E402


def read_bests(folder: Path, cond: str, protocol: dict, spec, apriori):
    """(GAState with a runs axis, history) of a finished condition, read through ``evolve``'s
    own resume (no generation is left to run, so nothing is evaluated or compiled)."""
    from rfvjax.evolution import GAConfig, checkpoint, evolve

    path = folder / f"checkpoint_{cond}.npz"
    if not path.exists():  # evolve would start a fresh run instead
        raise FileNotFoundError(f"{path}: no checkpoint for condition {cond!r} in this folder")
    meta = checkpoint.read_meta(path)
    config = GAConfig(spec, pop_size=protocol["pop_size"], maximize=True, init_rules=tuple(protocol["init_rules"]),
                      frozen_consequents=meta.get("frozen_consequents", True))

    def never(pop):  # traced only if generations are left to run
        raise RuntimeError(f"{path} is not finished: finish it with `rfvjax khepera ... --resume` first")

    return evolve(0, never, config, generations=protocol["generations"], runs=protocol["runs"],
                  chunk=meta["chunk"], apriori=apriori if cond == "apriori" else None, checkpoint=path,
                  resume=True, progress=False, task=meta.get("task"), keyed=meta.get("keyed", False))


def replay(spec, best, protocol, near: float):
    """Per run: median first-bump step, turns right (of all), frozen weight share and mean motors
    near the first intersection."""
    from rfvjax import describe
    from rfvjax.controller import normalize_inputs
    from rfvjax.tasks.khepera import sim, turns
    from rfvjax.tasks.khepera.maze import family

    scs = family(protocol["train"], arena=protocol.get("arena", "htree"))  # no key: before the paper arena
    steps = protocol["steps"]
    best = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), best)  # gathered: evolve may shard the runs
    ev = sim.evaluate_jit(sim.make_world(scs), spec, best, sim.TaskConfig(steps=steps), None, record=True)
    tr = jax.tree.map(np.asarray, ev.trajectory)
    norm = jax.jit(jax.vmap(lambda x, h: normalize_inputs(spec, x, h)))
    rows = []
    for p in range(tr["alive"].shape[0]):
        alive = tr["alive"][p]
        bump = np.where(alive.all(-1), steps, np.argmin(alive, -1))
        right, shares, motors = 0, [], []
        for e, sc in enumerate(scs):
            T = int(bump[e])
            taken = turns.turns_taken(sc, tr["pose"][p, e, :T, :2])
            right += sum(t == want for t, want in zip(taken, sc.turns))
            at = np.linalg.norm(tr["pose"][p, e, :T, :2] - sc.intersections[0], axis=-1) < near
            if not at.any():
                continue
            # The query of step t is x(t) : h(t - 1), the internal unit fed back (0 at first).
            h_prev = np.concatenate([np.zeros((1, 1), tr["h"].dtype), tr["h"][p, e, :T - 1]])
            I = np.asarray(norm(jnp.asarray(tr["inputs"][p, e, :T]), jnp.asarray(h_prev)))
            ctrl = jax.tree.map(lambda a: a[p], best)
            st = describe.firing(spec, ctrl, I[at])
            shares.append(st["membership"][:, st["frozen"]].sum(1).mean())
            motors.append(tr["motors"][p, e, :T][at].mean(0))
        rows.append({"replayed": float(ev.fitness[p]), "bump": float(np.median(bump)), "right": right,
                     "turns": sum(len(sc.turns) for sc in scs),
                     "frozen share": float(np.mean(shares)) if shares else float("nan"),
                     "motors": np.mean(motors, 0) if motors else np.full(2, np.nan)})
    return rows


def main(argv=None) -> list:
    """Prints (and records) the table; returns its rows."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path, help="a finished `rfvjax khepera` results folder")
    p.add_argument("--escape", type=float, default=0.07, help="fitness that counts as past the first wall")
    p.add_argument("--near", type=float, default=0.15, help="m from the first intersection")
    p.add_argument("--no-record", action="store_true", help="print only, do not append to RESULTS.md")
    args = p.parse_args(argv)
    from rfvjax import rules
    from rfvjax.tasks.khepera import sim

    summary = json.loads((args.folder / "summary.json").read_text())
    protocol = summary["protocol"]
    spec = sim.make_spec(capacity=protocol["capacity"], out_of_hull=protocol["out_of_hull"])
    apriori = None
    if "apriori" in summary["conditions"]:
        # The recorded path is absolute: a folder moved from another machine uses the shipped file.
        from rfvjax.tasks.khepera import apriori_path

        recorded = Path(protocol.get("apriori_rules", ""))
        apriori = rules.load(recorded if recorded.is_file() else apriori_path(), spec=spec)[1]
    header = ["condition", "run", "best", "replayed noise-free", "rules", "first gen past escape",
              "first bump (median step)",
              "turns right", "frozen weight near junction 1", "wheels there (L, R)"]
    out = []
    for cond in summary["conditions"]:
        state, hist = read_bests(args.folder, cond, protocol, spec, apriori)
        curve = np.asarray(hist["best_ever"])
        for r, row in enumerate(replay(spec, state.best, protocol, args.near)):
            past = np.flatnonzero(curve[r] > args.escape)
            rules_n = int(np.asarray(state.best.active[r]).sum())
            out.append([cond, str(r), f"{float(state.best_fitness[r]):.4f}", f"{row['replayed']:.4f}", str(rules_n),
                        str(past[0]) if len(past) else "never", f"{row['bump']:.0f}",
                        f"{row['right']} / {row['turns']}", f"{row['frozen share']:.2f}",
                        f"{row['motors'][0]:.2f}, {row['motors'][1]:.2f}"])
    where = f"{protocol.get('arena', 'htree')} arena, {protocol['runs']} x {protocol['generations']}"
    report(f"Why Khepera runs stall ({where}; `benchmarks/khepera_stalls.py`)", table(header, out),
           {"folder": str(args.folder), "arena": protocol.get("arena", "htree"), "escape": args.escape,
            "near": args.near},
           save=not args.no_record)
    return out


if __name__ == "__main__":
    main()
