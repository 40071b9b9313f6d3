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
import time
from pathlib import Path

import numpy as np

from rfvjax.experiments.common import (atomic_write, compile_clock, ga_settings, machine, markdown_table, savefig,
                                       stats, versions)

__all__ = ["run", "table1", "HELD_OUT", "NAMES"]

# A held-out excitation for generalisation: other periods and amplitudes than the paper's
# r(t) (same horizon); the controller never sees it during evolution.
HELD_OUT = {"periods": (20.0, 50.0), "amplitudes": (0.3, 0.3)}

NAMES = {"input_names": ["y_r(t+1)", "y_p(t)"], "output_names": ["u(t)"], "internal_names": ["h"]}

# The statistics of the runs' best RMS a summary records (lower is better).
RMS_STATS = ("mean", "median", "best", "worst", "std")


def _rms_stats(x) -> dict:
    s = stats(x, maximize=False)
    return {k: s[k] for k in RMS_STATS}


def table1(summaries, *, benchmark: bool = False) -> str:
    """Table 1 in Markdown (no trailing newline): the paper's rows, then one row per summary
    (what :func:`run` returns, or a results folder's ``summary.json``).

    The default is the experiment's ``table.md``: mean / median / best / worst / std of the runs'
    best RMS. ``benchmark=True`` is the layout of ``python -m benchmarks.bench_plant --protocol``,
    which sets finished folders side by side: the fine-tuning settings in the method's name, and
    the best controller's RMS on the held-out reference and the wall time instead of the std.
    """
    from rfvjax.tasks.plant import PAPER_TABLE1

    blank = [""] if benchmark else []
    rows = [[f"{k} (paper)", "50 x 1200", f"{v['mean']:.4f}", "", f"{v['best']:.4f}", "", ""] + blank
            for k, v in PAPER_TABLE1.items()]
    for s in summaries:
        r, pr = s["rms"], s["protocol"]
        cells = [f"{pr['runs']} x {pr['generations']}", f"{r['mean']:.4f}", f"{r['median']:.4f}", f"{r['best']:.4f}",
                 f"{r['worst']:.4f}"]
        if benchmark:
            ft = s["finetune"]
            sites = f", site lr {ft['site_learning_rate']}" if ft and ft.get("sites") else ""
            label = s["method"] + (f" (every {ft['every']}, {ft['steps']} Adam steps, top {ft['top']}, "
                                   f"lr {ft['learning_rate']}{sites})" if ft else "")
            rows.append([label, *cells, f"{s['best_rms_held_out']:.4f}", f"{s['wall_time_s'] / 60:.1f}"])
        else:
            rows.append([f"**{s['method']}**", *cells, f"{r['std']:.4f}"])
    if benchmark:
        return markdown_table(["method", "runs x gens", "mean RMS", "median", "best", "worst", "best, held-out ref.",
                               "wall min"], rows)
    return markdown_table(["method", "runs x generations", "mean RMS", "median", "best", "worst", "std"], rows,
                          tight_blanks=True)


def run(out="results/plant", *, runs: int = 50, generations: int = 1200, seed: int = 0, pop_size: int = 50,
        chunk: int = 20, finetune=None, resume: bool = False, progress: bool = True,
        out_of_hull: str | None = None) -> dict:
    """Runs the protocol and writes the results folder; returns the summary dict.

    The defaults are the paper's protocol (``rfvjax plant`` takes its own from here).
    ``finetune`` is None (the paper's GA) or a :class:`~rfvjax.evolution.FinetuneConfig`.
    ``out_of_hull``: the membership rule outside the sites' hull (default the library's,
    :data:`rfvjax.delaunay.DEFAULT_OUT_OF_HULL`).
    """
    if runs < 1 or generations < 1 or pop_size < 2 or chunk < 1:
        raise ValueError("runs, generations and chunk must be >= 1 and pop_size >= 2")
    import jax
    import matplotlib

    matplotlib.use("Agg")

    from rfvjax import rules
    from rfvjax.evolution import GAConfig
    from rfvjax.tasks import plant

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = plant.make_spec() if out_of_hull is None else plant.make_spec(out_of_hull=out_of_hull)
    config = GAConfig(spec, pop_size=pop_size, init_rules=(plant.MIN_RULES, 12))
    fitness = plant.paper_fitness(spec)
    label = "rfvjax GA" + ("" if finetune is None else " + fine-tuning" + (" (sites)" if finetune.sites else ""))
    print(f"{label}: {runs} runs x {generations} generations, population {pop_size}, on "
          f"{len(jax.devices())} {jax.devices()[0].platform} device(s); results go to {out.resolve()}")
    state, hist, wall, compile_s = _protocol(out, fitness, config, seed=seed, runs=runs, generations=generations,
                                             chunk=chunk, finetune=finetune, resume=resume, progress=progress)
    best_fit, i, best, curves = _analyse(state, hist)
    rules.save(out / "best_rules.json", spec, best, names=NAMES,
               description=f"best of {runs} runs x {generations} generations ({label}); RMS {best_fit[i]:.5f}")
    track = _reevaluate(spec, best)
    _figures(out, label, runs, curves, track)
    summary = _summary(label, config, finetune, seed=seed, runs=runs, generations=generations, best_fit=best_fit,
                       hist=hist, i=i, best=best, track=track, wall=wall, compile_s=compile_s)
    table = table1([summary]) + "\n"
    atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write(out / "table.md", table)
    print(table)
    print(f"best controller: {summary['best_rules']} rules, RMS {best_fit[i]:.4f} (held-out reference "
          f"{track['rms_held']:.4f}); wall time {wall:.0f} s, of which compiling {compile_s:.0f} s")
    print(f"wrote {out / 'summary.json'}, table.md, best_rules.json, rms_curves.png, tracking.png")
    return summary


def _protocol(out, fitness, config, *, seed, runs, generations, chunk, finetune, resume, progress):
    """The GA runs, checkpointed in ``out``: (final state, history, wall seconds, compile seconds)."""
    from rfvjax.evolution import evolve

    compile_s = compile_clock()
    t0 = time.perf_counter()
    state, hist = evolve(seed, fitness, config, generations=generations, runs=runs, chunk=chunk,
                         checkpoint=out / "checkpoint.npz", resume=resume, progress=progress, finetune=finetune)
    return state, hist, time.perf_counter() - t0, compile_s()


def _analyse(state, hist):
    """Each run's best RMS, the best run, its controller and the best-so-far curves (runs, generations)."""
    import jax

    best_fit = np.asarray(state.best_fitness, np.float64)  # (runs,)
    i = int(np.argmin(best_fit))
    best = jax.tree.map(lambda a: a[i], state.best)
    curves = np.minimum.accumulate(np.asarray(hist["best"], np.float64), axis=1)  # best so far per run
    curves[:, -1] = np.minimum(curves[:, -1], best_fit)  # a final fine-tuning is not in the history
    return best_fit, i, best, curves


def _reevaluate(spec, best) -> dict:
    """The best controller alone on the paper's reference and on the held-out one: rollouts and RMS.

    The task's own fitness of these rollouts: evaluations are batch-invariant (rfvjax.ordered),
    so ``rms`` is the GA's figure bit for bit (the summary says whether it is).
    """
    import jax
    import jax.numpy as jnp

    from rfvjax.tasks import plant

    yr = plant.reference()
    yr_held = plant.reference(plant.excitation(**HELD_OUT))
    sim = jax.jit(lambda c, y: plant.simulate(spec, c, y))
    yp, u, h, conv = (np.asarray(a) for a in sim(best, jnp.asarray(yr)))
    yp2, u2, h2, _ = (np.asarray(a) for a in sim(best, jnp.asarray(yr_held)))
    err = jax.jit(plant.tracking_rms)
    return {"yr": yr, "yp": yp, "u": u, "h": h, "conv": conv, "yr_held": yr_held, "yp_held": yp2,
            "rms": float(err(jnp.asarray(yr, yp.dtype), jnp.asarray(yp))),
            "rms_held": float(err(jnp.asarray(yr_held, yp2.dtype), jnp.asarray(yp2)))}


def _figures(out, label, runs, curves, track) -> None:
    """``rms_curves.png`` (best so far over runs) and ``tracking.png`` (the best controller)."""
    import matplotlib.pyplot as plt

    from rfvjax import plots
    from rfvjax.tasks import plant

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
    savefig(fig, out / "rms_curves.png")

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    t = np.arange(1, plant.T + 1)
    plots.plot_rollout(track["yp"], ref=track["yr"], ax=axes[0], labels=["y_p (plant)"], t=t,
                       ref_label="y_r (reference)", title=f"paper reference: RMS {track['rms']:.4f}")
    axes[1].plot(t, track["u"], label="u (control)")
    axes[1].plot(t, track["h"], label="h (internal unit)")
    axes[1].legend(loc="upper right")
    plots.plot_rollout(track["yp_held"], ref=track["yr_held"], ax=axes[2], labels=["y_p (plant)"], t=t,
                       ref_label="y_r (reference)", title=f"held-out reference: RMS {track['rms_held']:.4f}")
    axes[2].set_xlabel("t")
    savefig(fig, out / "tracking.png")


def _summary(label, config, finetune, *, seed, runs, generations, best_fit, hist, i, best, track, wall,
             compile_s) -> dict:
    from rfvjax.tasks import plant

    return {
        "method": label,
        "protocol": {"runs": runs, "generations": generations, "pop_size": config.pop_size, "seed": seed,
                     **ga_settings(config), "rules": [plant.MIN_RULES, plant.CAPACITY],
                     "inputs": NAMES["input_names"], "input_bounds": list(plant.BOUNDS), "horizon": plant.T},
        "finetune": None if finetune is None else dataclasses.asdict(finetune),
        "rms": _rms_stats(best_fit),
        "rms_per_run": best_fit.tolist(),
        "rms_generation0": _rms_stats(np.asarray(hist["best"])[:, 0]),  # best of the initial populations
        "best_run": i,
        "best_rules": int(np.sum(np.asarray(best.active))),
        "best_rms_recomputed": track["rms"],
        "best_rms_recomputed_identical": track["rms"] == float(np.float32(best_fit[i])),
        "best_rms_held_out": track["rms_held"],
        "held_out_reference": {k: list(v) for k, v in HELD_OUT.items()},
        "all_converged": bool(np.all(track["conv"])),
        "wall_time_s": wall,
        "compile_time_s": compile_s,  # tracing + lowering + XLA compilation, included in wall_time_s
        "paper_table1": plant.PAPER_TABLE1,
        "machine": machine(),
        "versions": versions("jax", "jaxlib", "numpy", "optax"),
    }
