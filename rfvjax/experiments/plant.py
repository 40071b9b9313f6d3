"""The plant-control experiment (paper section 5.1, Table 1): protocol, results folder, figures.

``run(...)`` evolves ``runs`` independent GA runs in one batched program (sharded over the
available devices), optionally with Lamarckian fine-tuning, then writes to ``out``:

* ``summary.json``: settings, per-run best RMS, statistics, timings, versions, the paper's table;
* ``table.md``: mean / median / best / worst / std RMS over runs next to the paper's numbers;
* ``best_rules.json``: the best controller of all runs as a rule file;
* ``rms_curves.png``: best-of-generation RMS per generation (median and 10-90 % band over runs);
* ``tracking.png``: y_r against y_p for the best controller over the 250 steps (the paper's
  Fig. 7 kind), with the control u and the internal unit, and the held-out reference below;
* ``checkpoint.npz``: the GA state after every chunk (``resume=True`` continues it).

Files are written atomically (temporary file, then rename): an interrupted run leaves the
previous complete file or none.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from rfvjax.experiments._common import _atomic_write, _compile_clock, _savefig

__all__ = ["run", "HELD_OUT"]

# A held-out excitation for generalisation: other periods and amplitudes than the paper's
# r(t) (same horizon); the controller never sees it during evolution.
HELD_OUT = {"periods": (20.0, 50.0), "amplitudes": (0.3, 0.3)}

NAMES = {"input_names": ["y_r(t+1)", "y_p(t)"], "output_names": ["u(t)"], "internal_names": ["h"]}


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "best": float(np.min(x)),
            "worst": float(np.max(x)), "std": float(np.std(x))}


def _table(stats: dict, label: str, runs: int, generations: int) -> str:
    from rfvjax.tasks.plant import PAPER_TABLE1

    lines = ["| method | runs x generations | mean RMS | median | best | worst | std |", "|---|---|---|---|---|---|---|"]
    for name, v in PAPER_TABLE1.items():
        lines.append(f"| {name} (paper) | 50 x 1200 | {v['mean']:.4f} | | {v['best']:.4f} | | |")
    lines.append(f"| **{label}** | {runs} x {generations} | {stats['mean']:.4f} | {stats['median']:.4f} | "
                 f"{stats['best']:.4f} | {stats['worst']:.4f} | {stats['std']:.4f} |")
    return "\n".join(lines) + "\n"


def run(out="results/plant", *, runs: int = 50, generations: int = 1200, seed: int = 0, pop_size: int = 50,
        chunk: int = 20, finetune=None, resume: bool = False, progress: bool = True) -> dict:
    """Runs the protocol and writes the results folder; returns the summary dict.

    ``finetune`` is None (the paper's GA) or a :class:`~rfvjax.evolution.FinetuneConfig`.
    """
    if runs < 1 or generations < 1 or pop_size < 2 or chunk < 1:
        raise ValueError("runs, generations and chunk must be >= 1 and pop_size >= 2")
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rfvjax import plots, rules
    from rfvjax.evolution import GAConfig, evolve
    from rfvjax.tasks import plant

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = plant.make_spec()
    config = GAConfig(spec, pop_size=pop_size, init_rules=(plant.MIN_RULES, 12))
    fitness = plant.paper_fitness(spec)
    label = "rfvjax GA" + (" + fine-tuning" if finetune is not None else "")
    print(f"{label}: {runs} runs x {generations} generations, population {pop_size}, on "
          f"{len(jax.devices())} {jax.devices()[0].platform} device(s); results go to {out.resolve()}")
    compile_s = _compile_clock()
    t0 = time.perf_counter()
    state, hist = evolve(seed, fitness, config, generations=generations, runs=runs, chunk=chunk,
                         checkpoint=out / "checkpoint.npz", resume=resume, progress=progress, finetune=finetune)
    wall = time.perf_counter() - t0
    compile_s = compile_s()
    best_fit = np.asarray(state.best_fitness, np.float64)  # (runs,)
    stats = _stats(best_fit)
    i = int(np.argmin(best_fit))
    best = jax.tree.map(lambda a: a[i], state.best)

    # The best controller: rule file, tracking on the paper's reference and on a held-out one.
    rules.save(out / "best_rules.json", spec, best, names=NAMES,
               description=f"best of {runs} runs x {generations} generations ({label}); RMS {best_fit[i]:.5f}")
    yr = plant.reference()
    yr_held = plant.reference(plant.excitation(**HELD_OUT))
    sim = jax.jit(lambda c, y: plant.simulate(spec, c, y))
    yp, u, h, conv = (np.asarray(a) for a in sim(best, jnp.asarray(yr)))
    yp2, u2, h2, _ = (np.asarray(a) for a in sim(best, jnp.asarray(yr_held)))
    # The task's own fitness of the best's rollouts alone: evaluations are batch-invariant
    # (rfvjax.ordered), so this is the GA's figure bit for bit (the summary says whether it is).
    err = jax.jit(plant.tracking_rms)
    rms_check = float(err(jnp.asarray(yr, yp.dtype), jnp.asarray(yp)))
    rms_held = float(err(jnp.asarray(yr_held, yp2.dtype), jnp.asarray(yp2)))

    # Figures.
    curves = np.minimum.accumulate(np.asarray(hist["best"], np.float64), axis=1)  # best so far per run
    curves[:, -1] = np.minimum(curves[:, -1], best_fit)  # a final fine-tuning is not in the history
    g = np.arange(1, curves.shape[1] + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.fill_between(g, np.percentile(curves, 10, axis=0), np.percentile(curves, 90, axis=0), alpha=0.3,
                    label="10-90 % of runs")
    ax.plot(g, np.median(curves, axis=0), label="median over runs")
    ax.plot(g, np.mean(curves, axis=0), "--", label="mean over runs")
    for name, v in plant.PAPER_TABLE1.items():
        if name == "RFV":
            ax.axhline(v["mean"], color="k", ls=":", lw=1, label="paper RFV mean")
            ax.axhline(v["best"], color="r", ls=":", lw=1, label="paper RFV best")
    ax.set(yscale="log", xlabel="generation", ylabel="best RMS so far", title=f"{label}: {runs} runs")
    ax.legend()
    _savefig(fig, out / "rms_curves.png")

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    t = np.arange(1, plant.T + 1)
    plots.plot_rollout(yp, ref=yr, ax=axes[0], labels=["y_p (plant)"], t=t, ref_label="y_r (reference)",
                       title=f"paper reference: RMS {rms_check:.4f}")
    axes[1].plot(t, u, label="u (control)")
    axes[1].plot(t, h, label="h (internal unit)")
    axes[1].legend(loc="upper right")
    plots.plot_rollout(yp2, ref=yr_held, ax=axes[2], labels=["y_p (plant)"], t=t, ref_label="y_r (reference)",
                       title=f"held-out reference: RMS {rms_held:.4f}")
    axes[2].set_xlabel("t")
    _savefig(fig, out / "tracking.png")

    import importlib.metadata as md

    summary = {
        "method": label,
        "protocol": {"runs": runs, "generations": generations, "pop_size": pop_size, "seed": seed,
                     "p_crossover": 0.8, "p_mutation": 0.3, "p_add": 0.1, "p_delete": 0.1,
                     "tournament_size": config.tournament_size, "elites": config.elites,
                     "rules": [plant.MIN_RULES, plant.CAPACITY], "inputs": NAMES["input_names"],
                     "input_bounds": list(plant.BOUNDS), "horizon": plant.T},
        "finetune": None if finetune is None else dataclasses.asdict(finetune),
        "rms": stats,
        "rms_per_run": best_fit.tolist(),
        "rms_generation0": _stats(np.asarray(hist["best"])[:, 0]),  # best of the initial populations
        "best_run": i,
        "best_rules": int(np.sum(np.asarray(best.active))),
        "best_rms_recomputed": rms_check,
        "best_rms_recomputed_identical": rms_check == float(np.float32(best_fit[i])),
        "best_rms_held_out": rms_held,
        "held_out_reference": {k: list(v) for k, v in HELD_OUT.items()},
        "all_converged": bool(np.all(conv)),
        "wall_time_s": wall,
        "compile_time_s": compile_s,  # tracing + lowering + XLA compilation, included in wall_time_s
        "paper_table1": plant.PAPER_TABLE1,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "devices": [str(d) for d in jax.devices()]},
        "versions": {p: md.version(p) for p in ("jax", "jaxlib", "numpy", "optax")},
    }
    _atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    _atomic_write(out / "table.md", _table(stats, label, runs, generations))
    print(_table(stats, label, runs, generations))
    print(f"best controller: {summary['best_rules']} rules, RMS {best_fit[i]:.4f} (held-out reference "
          f"{rms_held:.4f}); wall time {wall:.0f} s, of which compiling {compile_s:.0f} s")
    print(f"wrote {out / 'summary.json'}, table.md, best_rules.json, rms_curves.png, tracking.png")
    return summary
