"""The plant-control experiment (paper section 5.1, Table 1): protocol, results folder, figures.

``run(...)`` evolves ``runs`` independent GA runs in one batched program (sharded over the
available devices), optionally with Lamarckian fine-tuning, then writes to ``out``:

* ``summary.json``: settings, per-run best RMS, statistics, timings, versions, the paper's table;
* ``table.md``: mean / median / best / worst / std RMS over runs next to the paper's numbers;
* ``best_rules.json``: the best controller of all runs as a rule file;
* ``rms_curves.png``: best-of-generation RMS per generation (median and 10-90 % band over runs);
* ``tracking.png``: y_r against y_p for the best controller over the 250 steps (the paper's
  Fig. 7 kind), with the control u and the internal unit, and the held-out reference below;
* ``diversity.png``: rule counts, site spread and fitness spread of the populations per
  generation (why a search stalls);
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

from rfvjax.experiments.common import (atomic_write, compile_clock, elapsed, ga_settings, machine, markdown_table,
                                       savefig, stats, versions)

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

    blank = ["", ""] if benchmark else []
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
            held = s.get("rms_held_out")  # summaries before the per-run held-out figures lack it
            rows.append([label, *cells, f"{s['best_rms_held_out']:.4f}", f"{held['mean']:.4f}" if held else "",
                         f"{s['wall_time_s'] / 60:.1f}"])
        else:
            rows.append([f"**{s['method']}**", *cells, f"{r['std']:.4f}"])
    if benchmark:
        return markdown_table(["method", "runs x gens", "mean RMS", "median", "best", "worst", "best, held-out ref.",
                               "mean of the runs' bests, held-out", "wall min"], rows)
    return markdown_table(["method", "runs x generations", "mean RMS", "median", "best", "worst", "std"], rows,
                          tight_blanks=True)


def run(out="results/plant", *, runs: int = 50, generations: int = 1200, seed: int = 0, pop_size: int = 50,
        chunk: int = 20, finetune=None, resume: bool = False, progress: bool = True,
        out_of_hull: str | None = None, train_references: int = 0, params=None, label: str | None = None,
        schedule=None) -> dict:
    """Runs the protocol and writes the results folder; returns the summary dict.

    The defaults are the paper's protocol (``rfvjax plant`` takes its own from here).
    ``finetune`` is None (the paper's GA) or a :class:`~rfvjax.evolution.FinetuneConfig`.
    ``out_of_hull``: the membership rule outside the sites' hull (default the library's,
    :data:`rfvjax.delaunay.DEFAULT_OUT_OF_HULL`).
    ``train_references``: how many of :data:`rfvjax.tasks.plant.TRAINING_EXCITATIONS` the GA
    trains on beside the paper's reference (0, the paper's protocol: its reference alone). The
    table's figures stay the paper reference's RMS of each run's best.
    ``params``: the GA's :class:`~rfvjax.evolution.GAParams` (default the faithful ones,
    :func:`rfvjax.evolution.default_params`); ``label`` names the row (default from the options).
    ``schedule``: a :class:`~rfvjax.evolution.MutationSchedule` (a tuned GA: scales that shrink
    over the run), or None for the paper's fixed scales.
    """
    from rfvjax.tasks import plant

    if runs < 1 or generations < 1 or pop_size < 2 or chunk < 1:
        raise ValueError("runs, generations and chunk must be >= 1 and pop_size >= 2")
    if not 0 <= train_references <= len(plant.TRAINING_EXCITATIONS):
        raise ValueError(f"train_references must be in [0, {len(plant.TRAINING_EXCITATIONS)}], got {train_references}")
    import jax
    import matplotlib

    matplotlib.use("Agg")

    from rfvjax import rules
    from rfvjax.evolution import GAConfig

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = plant.make_spec() if out_of_hull is None else plant.make_spec(out_of_hull=out_of_hull)
    config = GAConfig(spec, pop_size=pop_size, init_rules=(plant.MIN_RULES, 12))
    fitness = plant.training_fitness(spec, train_references)
    if label is None:
        label = "rfvjax GA" + ("" if finetune is None else " + fine-tuning" + (" (sites)" if finetune.sites else ""))
        if train_references:
            label += f", {1 + train_references} training references"
        if schedule is not None:
            label += f", tuned: mutation scales shrinking to {schedule.final:g}x"
    print(f"{label}: {runs} runs x {generations} generations, population {pop_size}, on "
          f"{len(jax.devices())} {jax.devices()[0].platform} device(s); results go to {out.resolve()}")
    state, hist, wall, compile_s = _protocol(out, fitness, config, seed=seed, runs=runs, generations=generations,
                                             chunk=chunk, finetune=finetune, resume=resume, progress=progress,
                                             task={"train_references": train_references} if train_references else None,
                                             params=params, schedule=schedule)
    train_fit, best_fit, held_fit, i, best, curves, track = _analyse(spec, state, hist, train_references)
    rules.save(out / "best_rules.json", spec, best, names=NAMES,
               description=f"best of {runs} runs x {generations} generations ({label}); RMS {best_fit[i]:.5f}")
    _figures(out, label, runs, curves, track)
    _diversity_figure(out, label, hist)
    summary = _summary(label, config, finetune, seed=seed, runs=runs, generations=generations, best_fit=best_fit,
                       hist=hist, i=i, best=best, track=track, wall=wall, compile_s=compile_s,
                       train_fit=train_fit, held_fit=held_fit, train_references=train_references, params=params,
                       schedule=schedule)
    table = table1([summary]) + "\n"
    atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write(out / "table.md", table)
    print(table)
    print(f"best controller: {summary['best_rules']} rules, RMS {best_fit[i]:.4f} (held-out reference "
          f"{track['rms_held']:.4f}); wall time {wall:.0f} s, of which compiling {compile_s:.0f} s")
    print(f"wrote {out / 'summary.json'}, table.md, best_rules.json, rms_curves.png, tracking.png, diversity.png")
    return summary


def _protocol(out, fitness, config, *, seed, runs, generations, chunk, finetune, resume, progress, task, params,
              schedule):
    """The GA runs, checkpointed in ``out``: (final state, history, wall seconds, compile seconds)."""
    from rfvjax.evolution import evolve

    compile_s = compile_clock()
    t0 = time.perf_counter()
    state, hist = evolve(seed, fitness, config, params, generations=generations, runs=runs, chunk=chunk,
                         checkpoint=out / "checkpoint.npz", resume=resume, progress=progress, finetune=finetune,
                         task=task, schedule=schedule)
    return state, hist, elapsed(out / "checkpoint.npz", time.perf_counter() - t0), compile_s()


def _analyse(spec, state, hist, train_references):
    """Each run's best: its training fitness, its RMS on the paper's reference and on the held-out
    one; the best run (by the paper's reference), its controller, the best-so-far curves of the
    training fitness (runs, generations), and the best controller's rollouts (``track``)."""
    import jax

    train_fit = np.asarray(state.best_fitness, np.float64)  # (runs,)
    paper, held = _reevaluate(spec, state.best)
    best_fit = train_fit if train_references == 0 else paper["rms"]
    held_fit = held["rms"]
    i = int(np.argmin(best_fit))
    best = jax.tree.map(lambda a: a[i], state.best)
    curves = np.minimum.accumulate(np.asarray(hist["best"], np.float64), axis=1)  # best so far per run
    curves[:, -1] = np.minimum(curves[:, -1], train_fit)  # a final fine-tuning is not in the history
    track = {"yr": paper["yr"], "yp": paper["yp"][i], "u": paper["u"][i], "h": paper["h"][i], "conv": paper["conv"][i],
             "yr_held": held["yr"], "yp_held": held["yp"][i],
             "rms": float(paper["rms"][i]), "rms_held": float(held["rms"][i])}
    return train_fit, best_fit, held_fit, i, best, curves, track


def _reevaluate(spec, bests) -> tuple:
    """Every run's best on the paper's reference and on the held-out one: (paper, held), each a
    dict of the reference ``yr`` (T,) and per-run rollouts ``yp``, ``u``, ``h``, ``conv`` (runs, T)
    and ``rms`` (runs,) float64.

    One compiled program serves both references (the reference is an argument), uncompacted:
    for a batch of a few dozen controllers compaction's extra branches cost more to compile
    (17.9 s against 12.5 s for 50 runs) than they save in a single call. Evaluations are
    batch-invariant (rfvjax.ordered) and compaction changes no bit, so with the paper's
    reference alone ``rms`` is the GA's own figure bit for bit (the summary says whether it is).
    """
    import jax
    import jax.numpy as jnp

    from rfvjax.tasks import plant

    err = jax.jit(plant.tracking_rms)

    def run(yr):
        yp, u, h, conv = (np.asarray(a) for a in plant.simulate_population(spec, bests, jnp.asarray(yr),
                                                                           compact=False))
        rms = np.asarray(err(jnp.asarray(yr, yp.dtype), jnp.asarray(yp)), np.float64)
        return {"yr": yr, "yp": yp, "u": u, "h": h, "conv": conv, "rms": rms}

    return run(plant.reference()), run(plant.reference(plant.excitation(**HELD_OUT)))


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


def _diversity_figure(out, label, hist) -> None:
    """``diversity.png``: how varied the populations are over the generations (median over runs
    and the 10-90 % band), beside the best RMS: the picture of a stalled search."""
    import matplotlib.pyplot as plt

    panels = [("best", "best RMS of the generation", True), ("rules_mean", "mean rule count", False),
              ("rules_std", "std of rule counts", False), ("site_distance", "site distance to the best", True),
              ("fitness_std", "std of the finite RMS values", True)]
    panels = [p for p in panels if p[0] in hist]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 2.0 * len(panels)), sharex=True)
    for ax, (key, title, log) in zip(np.atleast_1d(axes), panels):
        v = np.asarray(hist[key], np.float64)  # (runs, generations)
        v = np.where(np.isfinite(v), v, np.nan)
        g = np.arange(1, v.shape[-1] + 1)
        ax.fill_between(g, np.nanpercentile(v, 10, axis=0), np.nanpercentile(v, 90, axis=0), alpha=0.3)
        ax.plot(g, np.nanmedian(v, axis=0))
        ax.set(title=title, yscale="log" if log else "linear")
    np.atleast_1d(axes)[-1].set_xlabel("generation")
    fig.suptitle(f"{label}: population diversity (median and 10-90 % of runs)")
    fig.tight_layout()
    savefig(fig, out / "diversity.png")


def _summary(label, config, finetune, *, seed, runs, generations, best_fit, hist, i, best, track, wall,
             compile_s, train_fit, held_fit, train_references, params, schedule) -> dict:
    from rfvjax.tasks import plant

    return {
        "method": label,
        "protocol": {"runs": runs, "generations": generations, "pop_size": config.pop_size, "seed": seed,
                     **ga_settings(config, params), "rules": [plant.MIN_RULES, plant.CAPACITY],
                     "inputs": NAMES["input_names"], "input_bounds": list(plant.BOUNDS), "horizon": plant.T,
                     "train_references": [{k: list(v) for k, v in e.items()} for e in
                                          plant.TRAINING_EXCITATIONS[:train_references]],
                     "mutation_schedule": None if schedule is None else schedule.meta()},
        "finetune": None if finetune is None else dataclasses.asdict(finetune),
        "rms": _rms_stats(best_fit),  # each run's best on the paper's reference
        "rms_per_run": best_fit.tolist(),
        "training_fitness_per_run": train_fit.tolist(),  # RMS over every training reference
        "rms_held_out": _rms_stats(held_fit),
        "rms_held_out_per_run": held_fit.tolist(),
        # Each run's best training fitness before the fine-tuning after the last generation (the
        # history ends before it): with fine-tuning at the end only, the GA's own result, so
        # one run gives both rows.
        "training_fitness_before_final_finetune": None if finetune is None else
        _rms_stats(np.min(np.asarray(hist["best"], np.float64), axis=1)),
        # The initial populations' best training fitness (the paper reference's RMS without
        # training references): what evolution starts from.
        "rms_generation0": _rms_stats(np.asarray(hist["best"])[:, 0]),
        # Population diversity (rfvjax.evolution.ga.diversity), median over runs, at a few generations.
        "diversity": {k: {str(g): float(np.nanmedian(np.asarray(hist[k], np.float64)[:, g - 1]))
                          for g in sorted({1, 10, 100, 300, generations} & set(range(1, generations + 1)))}
                      for k in ("rules_mean", "rules_std", "site_distance", "fitness_std") if k in hist},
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


def reference_construction(n_rules: int = 40, *, refine_steps: int = 300, learning_rate: float = 0.002,
                           site_learning_rate: float = 0.0005, seed: int = 0) -> dict:
    """A hand-built controller for the plant, the yardstick the evolved rows read against.

    The plant is ``f(y_p(t), y_p(t-1)) + u(t)``, so on the ideal trajectory (``y_p = y_r``) the
    control ``u(t) = y_r(t+1) - f(y_r(t), y_r(t-1))`` tracks exactly, and the internal unit can
    carry ``y_p(t)`` to the next step exactly (``h' = I_2``, linear in the normalised inputs).

    1. Sites: the cube's 8 corners (the whole domain is then inside the hull) and k-means
       centres of the ideal trajectory's rule inputs ``[y_r(t+1), y_r(t), h(t)]``.
    2. Consequents: ``h' = I_2`` in every rule; ``u``'s by least squares on the ideal
       trajectory (with the sites fixed the output is linear in them).
    3. Refinement: Adam on the closed-loop RMS through sites and consequents together
       (:func:`rfvjax.evolution.finetune`, ``sites=True``), keeping the best iterate.

    Returns a dict of RMS figures (one-step open-loop error of the fit, closed loop before and
    after refinement, on the paper's reference and on :data:`HELD_OUT`), the wall time and the
    refined controller (``"controller"``).
    """
    import jax
    import jax.numpy as jnp
    from scipy.cluster.vq import kmeans2

    from rfvjax import delaunay
    from rfvjax.controller import Controller
    from rfvjax.evolution import FinetuneConfig, finetune
    from rfvjax.tasks import plant

    if not 8 < n_rules <= plant.CAPACITY:
        raise ValueError(f"n_rules must be in (8, {plant.CAPACITY}] (the 8 corners and at least one centre)")
    t0 = time.perf_counter()
    spec = plant.make_spec()
    lo, hi = plant.BOUNDS
    yr = plant.reference().astype(np.float64)
    yp = np.concatenate([[0.0], yr[:-1]])  # y_p(t) on the ideal trajectory, t = 0 .. T-1
    yp_prev = np.concatenate([[0.0, 0.0], yr[:-2]])
    norm = lambda v: np.clip((v - lo) / (hi - lo), 0.0, 1.0)  # noqa: E731
    h = np.concatenate([[0.0], norm(yp[:-1])])  # h(0) = 0, then the remembered normalised y_p(t-1)
    X = np.stack([norm(yr), norm(yp), h], axis=1)  # (T, 3) rule inputs
    u = yr - plant.plant_next(yp, yp_prev, 0.0)  # the exact control on the ideal trajectory

    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T.astype(np.float64)
    centres, _ = kmeans2(X, n_rules - 8, seed=seed, minit="++")
    K = plant.CAPACITY
    sites = np.zeros((K, 3))
    sites[:n_rules] = np.vstack([corners, centres])
    active = np.arange(K) < n_rules
    mu = np.asarray(delaunay.membership(jnp.asarray(sites, jnp.float32), jnp.asarray(active),
                                        jnp.asarray(X, jnp.float32), out_of_hull=spec.out_of_hull), np.float64)
    Xa = np.concatenate([np.ones((len(X), 1)), X], axis=1)  # (T, 4): the consequent's [1, I]
    Phi = (mu[:, :n_rules, None] * Xa[:, None, :]).reshape(len(X), -1)
    # A small ridge: rules the trajectory barely visits (the corners) get near-zero consequents.
    lam = 1e-6
    a = np.linalg.solve(Phi.T @ Phi + lam * np.eye(Phi.shape[1]), Phi.T @ u)
    coeffs = np.zeros((K, 2, 4))
    coeffs[:n_rules, 0] = a.reshape(n_rules, 4)
    coeffs[:n_rules, 1, 2] = 1.0  # h' = I_2: the normalised y_p(t)
    one_step = float(np.sqrt(np.mean((Phi @ a - u) ** 2)))

    ctrl = Controller(jnp.asarray(sites, jnp.float32), jnp.asarray(coeffs, jnp.float32), jnp.asarray(active),
                      jnp.zeros(K, bool))
    yr32 = jnp.asarray(plant.reference())
    held = jnp.asarray(plant.reference(plant.excitation(**HELD_OUT)))
    before = (float(plant.rms(spec, ctrl, yr32)), float(plant.rms(spec, ctrl, held)))
    cfg = FinetuneConfig(steps=refine_steps, learning_rate=learning_rate, top=1, sites=True,
                         site_learning_rate=site_learning_rate)
    pop = jax.tree.map(lambda v: jnp.stack([v, v])[None], ctrl)  # one run of two copies
    fit0 = jnp.full((1, 2), before[0], jnp.float32)
    fitness = plant.paper_fitness(spec)
    new, _, _ = jax.jit(lambda p, f: finetune(fitness, p, f, cfg))(pop, fit0)
    refined = jax.tree.map(lambda v: v[0, 0], new)
    after = (float(plant.rms(spec, refined, yr32)), float(plant.rms(spec, refined, held)))
    return {"n_rules": n_rules, "one_step_rms": one_step, "rms_lstsq": before[0], "rms_lstsq_held_out": before[1],
            "rms": after[0], "rms_held_out": after[1], "refine_steps": refine_steps, "learning_rate": learning_rate,
            "site_learning_rate": site_learning_rate, "wall_time_s": time.perf_counter() - t0, "controller": refined}
