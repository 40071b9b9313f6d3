"""The evolutionary-robotics experiment (paper section 5.2, Table 2): protocol, results, figures.

``run(...)`` evolves controllers for the Khepera light-signal task, on the paper arena by default
(``arena="paper"``, :mod:`rfvjax.tasks.khepera.paper_arena`; ``arena="htree"`` is the harder
H-tree variant, :mod:`rfvjax.tasks.khepera.maze`), in two conditions, each with
all its runs batched in one program sharded over the devices: ``plain`` (the RFV GA) and
``apriori`` (the same, with the six frozen rules of the paper's Table 3, the internal unit as a
"light seen" flag). Then it evaluates every run's best controller on all eight scenarios for
``eval_steps`` steps and writes to ``out``:

* ``summary.json``: settings (the arena included, ``protocol.arena``), per-run best fitness as the
  GA recorded it and re-evaluated alone
  (see ``_reevaluate_alone``), statistics (mean / best / variance), turn
  accuracy on the held-out scenarios, the internal unit's correlation with "a lamp was seen
  since the last intersection", the arena's upper bound on fitness
  (:func:`rfvjax.tasks.khepera.sim.fitness_bound`), timings, versions and the paper's table;
* ``table.md``: the same next to the paper's Table 2;
* ``best_<condition>.json``: the best controller of each condition (the run whose best scores
  highest re-evaluated alone) as a rule file; the figures and ``best_controller`` use it too;
* ``fitness_curves.png``: best-so-far fitness per generation (median and band over runs);
* ``trajectory.png``: both conditions' best controllers on a held-out scenario (the paper's
  Fig. 8 kind) and ``internal_unit.png``: their internal unit over time with the steps a lamp
  was seen and the intersections marked (the paper's Fig. 9 kind);
* ``checkpoint_<condition>.npz``: the GA state after every chunk (``resume=True`` continues).

Files are written atomically: an interrupted run leaves the previous complete file or none.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from rfvjax import xla
from rfvjax.experiments.common import (atomic_write, compare, compile_clock, elapsed, ga_settings, machine,
                                       markdown_table, savefig, stats, versions)

__all__ = ["run", "table2", "comparison_line", "PAPER_TABLE2", "CONDITIONS", "ARENAS", "lamp_flag", "semantics", "FULL",
           "REDUCED"]

# The paper's Table 2: fitness over 10 runs of 200 generations (1 is best).
PAPER_TABLE2 = {"RFV": {"mean": 0.7728, "best": 0.8723, "var": 0.0686},
                "RFV + a-priori": {"mean": 0.8510, "best": 0.8835, "var": 0.0255}}
CONDITIONS = {"plain": "RFV", "apriori": "RFV + a-priori"}
# How the a-priori rules are fixed: whole (the default), or their sites only (ours).
APRIORI_CONSEQUENTS = ("frozen", "evolve")
ARENAS = ("paper", "htree")  # the first is the default

FULL = {"runs": 10, "generations": 200}  # the paper's protocol
REDUCED = {"runs": 2, "generations": 25}  # a few minutes on a laptop
FIGURE_SCENARIO = "LRR"  # held out; left first, so the signal must be forgotten after the first turn
NAMES = {"input_names": ["L", "C", "R", "B", "G"], "output_names": ["v1", "v2"], "internal_names": ["y1"]}
LIGHT_SEEN = 0.0  # a lamp counts as seen when the mean light input is above this
# fold_in(key(seed), NOISE_STREAM): the frozen sensor noise's key (conditions use 0, 1); + 1 the
# fresh draws the bests are re-evaluated under, + 2 the final evaluation's noise, + 3 the draws
# that pick a redrawn-noise run's best (apart from + 1, so the reported figure is not the one it
# was picked on).
NOISE_STREAM = 1000
FRESH_DRAWS = 8  # fresh noise realisations per best
NOISE_CHECK = 0.02  # the sensor noise a noise-free run's bests are also scored under (the noisy runs' level)
NOISE_MODES = ("frozen", "redrawn")
PICK_CANDIDATES = 5  # redrawn noise: the final population's best by their last noisy fitness, and the best ever


def _bound_label(arena: str, proximity: bool) -> str:
    """What an arena's ``sim.fitness_bound`` credits. Summaries written before the bound charged
    the proximity floor (no ``proximity`` key) hold the route bound."""
    walls = "the least proximity a place allows" if proximity else "no proximity penalty"
    return f"full speed along the route, {walls}" + (", arrival at the earliest step" if arena == "paper" else "")


def lamp_flag(light, leaves, threshold: float = LIGHT_SEEN) -> np.ndarray:
    """1 from a step where a lamp is seen (``light > threshold``) until the robot leaves the
    next intersection, else 0: the meaning the paper gives its internal unit.

    Args:
      light: (T,) light input G. leaves: steps at which the robot left an intersection.
    """
    flag = np.zeros(len(light))
    on, ends = False, sorted(int(t) for t in leaves)
    for t, g in enumerate(light):
        if ends and t >= ends[0]:
            on = False
            ends.pop(0)
        on = on or g > threshold
        flag[t] = on
    return flag


def semantics(h, flag) -> float:
    """Pearson correlation of the internal unit with the flag (NaN when either is constant)."""
    h, flag = np.asarray(h, np.float64).ravel(), np.asarray(flag, np.float64).ravel()
    if h.std() < 1e-9 or flag.std() < 1e-9:
        return float("nan")
    return float(np.corrcoef(h, flag)[0, 1])


def _analyse(scs, tr, held_out, light_seen: float = LIGHT_SEEN) -> dict:
    """Turns and semantics of one controller from its recorded trajectories on ``scs``."""
    from rfvjax.tasks.khepera.turns import passages, turns_taken

    per, hs, flags = {}, [], []
    for e, sc in enumerate(scs):
        xy = tr["pose"][e, :, :2]
        turns = turns_taken(sc, xy)
        leaves = [p[1] for p in passages(sc, xy) if p is not None]
        flag = lamp_flag(tr["inputs"][e, :, 4], leaves, light_seen)
        per[sc.name] = {"turns": turns, "correct": [t == w for t, w in zip(turns, sc.turns)], "leaves": leaves}
        if sc.name in held_out:
            hs.append(tr["h"][e, :, 0])
            flags.append(flag)
    held = [c for n, v in per.items() if n in held_out for c in v["correct"]]
    return {"scenarios": per, "held_out_turns_correct": float(np.mean(held)),
            "all_turns_correct": float(np.mean([c for v in per.values() for c in v["correct"]])),
            "semantics": semantics(np.concatenate(hs), np.concatenate(flags))}


def _noise_kinds(sensor_noise, simulator_noise) -> list[str]:
    """The noise a protocol evolves under, in words (the console line and the table's labels)."""
    return ([f"sensor noise {sensor_noise:g}"] if sensor_noise else []) + (
        ["the simulator's noise"] if simulator_noise else [])


def _std(s) -> str:
    # Summaries written before the std was recorded have the variance only.
    return f"{s['std'] if 'std' in s else float(np.sqrt(s['var'])):.4f}"


def table2(summaries, *, benchmark: bool = False) -> str:
    """Table 2 in Markdown (no trailing newline): the paper's rows, then each summary's (what
    :func:`run` returns, or a results folder's ``summary.json``), then the arena's upper bound.

    The default is the experiment's ``table.md``: per condition the GA's figures with the best
    controller's turns and semantics, then each condition's bests re-evaluated alone.
    ``benchmark=True`` is the layout of ``python -m benchmarks.bench_khepera --protocol``, which
    sets finished folders side by side: each condition's row followed by its re-evaluated row
    (where the summary has one), with the wall time.
    """
    # The paper's "variance" column can only be a standard deviation (ten runs <= 0.8835 with mean
    # 0.8510 allow a variance of at most ~0.0095, not 0.0255): it goes in the std column.
    head = ["runs x gens" if benchmark else "runs x generations", "mean fitness", "best", "variance",
            "std (paper: its \"variance\")"]
    what = ["held-out turns right{}best ctrl", "held-out turns right{}all runs", "corr(y1, lamp seen){}best ctrl"]
    what = [w.format(", ") if benchmark else w.format(" (") + ")" for w in what]
    wall = ["wall min"] if benchmark else []
    header = ["method" if benchmark else "condition", *head, *what, *wall]
    rows = [[f"{k} (paper)", "10 x 200", f"{v['mean']:.4f}", f"{v['best']:.4f}", "", f"{v['var']:.4f}", "", "", ""]
            + [""] * len(wall) for k, v in PAPER_TABLE2.items()]
    bounds, arenas, labels = set(), set(), set()
    for s in summaries:
        pr = s["protocol"]
        rxg = f"{pr['runs']} x {pr['generations']}"
        arena = pr.get("arena")  # None: a summary written before the paper arena (the H-tree)
        arenas.add(arena)
        bounds.add(f"{s['fitness_bound']['mean']:.4f}")
        labels.add(_bound_label(arena or "htree", s["fitness_bound"].get("proximity", False))
                   # The bound is the noise-free task's: noisy readings and moves can pass it.
                   + (", noise-free" if pr.get("sensor_noise") or pr.get("simulator_noise") else ""))
        ours, alone = [], []
        for cond, r in s["conditions"].items():
            f, b = r["fitness"], r["best_controller"]
            where = [f"{arena} arena"] if arena else []
            if cond == "apriori" and pr.get("apriori_consequents", "frozen") != "frozen":
                where.append("a-priori consequents evolve, ours")
            if pr.get("sensor_noise") or pr.get("simulator_noise"):  # evolved under noise
                redrawn = pr.get("noise") == "redrawn"  # summaries from before redrawn noise: frozen
                kinds = _noise_kinds(pr.get("sensor_noise"), pr.get("simulator_noise"))
                where.append(f"evolved under {' and '.join(kinds)}"
                             + (" redrawn every generation; GA figures: best single noisy evaluations"
                                if redrawn else ""))
            name = f"rfvjax {CONDITIONS[cond]}" + (f" ({', '.join(where)})" if where else "")
            ours.append([name if benchmark else f"**{name}**", rxg, f"{f['mean']:.4f}", f"{f['best']:.4f}",
                         f"{f['var']:.4f}", _std(f), f"{b['held_out_turns_correct']:.0%}",
                         f"{r['held_out_turns_correct_mean']:.0%}", f"{b['semantics']:.2f}"]
                        + [f"{r['wall_time_s'] / 60:.1f}"] * len(wall))
            # Each condition's further rows: its bests re-evaluated alone (summaries from before
            # that have none), for runs evolved under sensor noise without it and under fresh
            # noise, and for noise-free runs under the noise of --noise-check.
            more, checked = [], r.get("fitness_under_noise", {})
            for key, label in (("fitness_alone", "each run's best re-evaluated alone"),
                               ("fitness_noise_free", "each run's best without the noise it evolved under"),
                               ("fitness_fresh_noise", "each run's best under fresh noise (mean of "
                                f"{r.get('fitness_fresh_noise', {}).get('draws')} draws)"),
                               ("fitness_under_noise", "each run's best under sensor noise "
                                f"{checked.get('noise_std', 0):g}, never evolved with (ours; mean of "
                                f"{checked.get('draws')} draws)")):
                a = r.get(key)
                if a is not None:
                    more.append([f"{name}, {label}", rxg, f"{a['mean']:.4f}", f"{a['best']:.4f}", f"{a['var']:.4f}",
                                 _std(a), "", "", ""] + [""] * len(wall))
            alone.append(more)
        if benchmark:  # each condition's row and its re-evaluations together
            rows += [row for mine, more in zip(ours, alone) for row in [mine, *more]]
        else:
            rows += ours + [row for more in alone for row in more]
    bound = " / ".join(sorted(bounds))
    where = "this arena" if arenas <= {None} else "the " + " / ".join(sorted(a or "htree" for a in arenas)) + " arena"
    if benchmark:
        rows.append([f"upper bound on {where} (`sim.fitness_bound`)", "", bound, "", "", "", "", "", "", ""])
    else:
        label = "; ".join(sorted(labels))
        rows.append([f"upper bound on {where} ({label})", "", bound, bound, "", "", "", "", ""])
    return markdown_table(header, rows, tight_blanks=not benchmark)


def comparison_line(c: dict) -> str:
    """One sentence for ``table.md``: the rank test and bootstrap intervals of a summary's
    ``comparison`` (:func:`rfvjax.experiments.common.compare`, a-priori against plain)."""
    iv = lambda v: f"[{v[0]:+.4f}, {v[1]:+.4f}]"  # noqa: E731
    return (f"RFV + a-priori against RFV ({c['n'][1]} and {c['n'][0]} runs): mean difference {c['mean_diff']:+.4f} "
            f"(bootstrap 95% interval {iv(c['mean_diff_ci95'])}), Mann-Whitney U two-sided p = "
            f"{c['p_mann_whitney']:.3g} (one-sided, a-priori higher: p = {c['p_b_greater']:.3g}); standard deviation "
            f"difference {c['std_diff']:+.4f} (95% interval {iv(c['std_diff_ci95'])}).")


def run(out="results/khepera", *, runs: int = REDUCED["runs"], generations: int = REDUCED["generations"],
        seed: int = 0, pop_size: int = 50, chunk: int = 5, apriori=None, conditions=("plain", "apriori"),
        steps: int = 500, eval_steps: int = 800, resume: bool = False, progress: bool = True,
        arena: str = "paper", out_of_hull: str | None = None, sensor_noise: float = 0.0,
        noise: str = "frozen", noise_check: float = NOISE_CHECK, simulator_noise: bool = False,
        apriori_consequents: str = "frozen") -> dict:
    """Runs the protocol for each condition and writes the results folder; returns the summary.

    The defaults are a reduced protocol (:data:`REDUCED`; :data:`FULL` is the paper's);
    ``rfvjax khepera`` takes its own defaults from here.

    Args:
      apriori: rule file of the a-priori rules (default: the paper's Table 3, shipped).
      conditions: any of "plain", "apriori", in order.
      steps: control steps per training scenario (the paper's s = 500).
      eval_steps: steps of the final evaluation on all eight scenarios (the paper's 800).
      arena: ``"paper"`` (the default, :mod:`rfvjax.tasks.khepera.paper_arena`) or ``"htree"``
        (the harder H-tree variant, :mod:`rfvjax.tasks.khepera.maze`).
      out_of_hull: the membership rule outside the sites' hull (default the library's,
        :data:`rfvjax.delaunay.DEFAULT_OUT_OF_HULL`); the a-priori rules (a version 1 file) take it.
      sensor_noise: std of Gaussian noise on every normalised sensor reading during evolution
        (0, the default: none, as the paper states none). Frozen: one realisation per training
        scenario, drawn from ``seed``, the same for every generation
        (:func:`rfvjax.tasks.khepera.sim.fitness_fn`). With noise, each run's best is also
        re-evaluated without it (``fitness_noise_free``) and under fresh noise
        (``fitness_fresh_noise``), and the final evaluation on all eight scenarios takes fresh
        noise too.
      noise: ``"frozen"`` (above) or ``"redrawn"``: the noise is drawn anew every generation
        (the same for every individual of a run; ``evolve(..., keyed=True)``), so no controller
        can be tuned to one realisation. The GA's best-ever figure is then its luckiest single
        evaluation, so each run's best is picked again: among the best ever and the final
        population's best :data:`PICK_CANDIDATES` - 1, the highest mean over :data:`FRESH_DRAWS`
        draws of a stream of its own; it is reported under other fresh draws.
      simulator_noise: evolve under the noise of the simulator the paper used (Michel's Khepera
        Simulator 2.0: uniform, mostly multiplicative noise on every reading and every move,
        :func:`rfvjax.tasks.khepera.sim.simulator_sensor_noise`), frozen or redrawn as ``noise``
        says, and treated as ``sensor_noise`` is above (alone or with it).
      apriori_consequents: ``"frozen"`` (the default: the a-priori rules are kept whole, as
        their sites are) or ``"evolve"``: their sites stay fixed but mutation may change their
        coefficients (ours: the other reading of the paper's "fixed Voronoi sites that will not
        be modified by evolution"; :class:`rfvjax.evolution.GAConfig` ``frozen_consequents``).
      noise_check: for a noise-free run, each run's best is also scored under Gaussian sensor
        noise of this std (:data:`FRESH_DRAWS` draws, ``fitness_under_noise``; 0: skip). Ours,
        not the paper's: real and simulated Khepera sensors are noisy, and on the paper arena a
        noise-free score overstates what a controller does with noisy readings.
    """
    if runs < 1 or generations < 1 or pop_size < 2 or chunk < 1 or steps < 1 or eval_steps < 1:
        raise ValueError("runs, generations, chunk, steps and eval_steps must be >= 1 and pop_size >= 2")
    conditions = tuple(conditions)
    if not conditions or any(c not in CONDITIONS for c in conditions) or len(set(conditions)) != len(conditions):
        raise ValueError(f"conditions must be distinct names among {list(CONDITIONS)}, got {list(conditions)}")
    if arena not in ARENAS:
        raise ValueError(f"arena must be one of {', '.join(ARENAS)}, got {arena!r}")
    if not (0 <= sensor_noise < 1):
        raise ValueError(f"sensor_noise must be in [0, 1), got {sensor_noise!r}")
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {', '.join(NOISE_MODES)}, got {noise!r}")
    if noise == "redrawn" and not (sensor_noise or simulator_noise):
        raise ValueError("noise='redrawn' needs sensor_noise > 0 or simulator_noise (there is nothing to redraw)")
    if not (0 <= noise_check < 1):
        raise ValueError(f"noise_check must be in [0, 1), got {noise_check!r}")
    if apriori_consequents not in APRIORI_CONSEQUENTS:
        raise ValueError(f"apriori_consequents must be one of {', '.join(APRIORI_CONSEQUENTS)}, "
                         f"got {apriori_consequents!r}")
    redraw = noise == "redrawn"
    noisy = bool(sensor_noise) or bool(simulator_noise)
    import jax
    import matplotlib

    matplotlib.use("Agg")

    from rfvjax import rules
    from rfvjax.evolution import GAConfig
    from rfvjax.tasks import khepera as K
    from rfvjax.tasks.khepera import sim
    from rfvjax.tasks.khepera.maze import HELD_OUT, TRAIN, family

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = sim.make_spec(capacity=32) if out_of_hull is None else sim.make_spec(capacity=32, out_of_hull=out_of_hull)
    apriori_path = Path(apriori) if apriori is not None else K.apriori_path()
    apriori_ctrl = rules.load(apriori_path, spec=spec)[1] if "apriori" in conditions else None
    train, everything = family(TRAIN, arena=arena), family(arena=arena)
    world = sim.make_world(train)
    # One function object: one compilation. Its own stream of the seed for the frozen noise, so
    # the GA's keys are those of a noise-free run.
    noise_key = jax.random.fold_in(jax.random.key(seed), NOISE_STREAM) if noisy and not redraw else None
    train_config = sim.TaskConfig(steps=steps, sensor_noise=sensor_noise, simulator_noise=bool(simulator_noise))
    fitness = sim.fitness_fn(world, spec, train_config, key=noise_key, redraw=redraw)
    config = GAConfig(spec, pop_size=pop_size, maximize=True, init_rules=(spec.n_rule_inputs + 1, 16),
                      frozen_consequents=apriori_consequents == "frozen")
    print(f"Khepera light-signal task ({arena} arena): {', '.join(conditions)}; {runs} runs x {generations} "
          f"generations, "
          f"population {pop_size}, {len(train)} scenarios x {steps} steps"
          + "".join(f", {k}" for k in _noise_kinds(sensor_noise, simulator_noise)) + (f" ({noise})" if noisy else "")
          + (", a-priori consequents evolve (ours)" if apriori_consequents != "frozen" else "")
          + f", on {len(jax.devices())} "
          f"{jax.devices()[0].platform} device(s); results go to {out.resolve()}")
    bound = sim.fitness_bound(train, steps)  # after the banner: a few seconds of ray casts
    compile_s, started = compile_clock(), time.perf_counter()
    # A frozen-noise task records only its level, as it did before redrawn noise existed.
    task = None if not noisy else {**({"sensor_noise": sensor_noise} if sensor_noise else {}),
                                   **({"simulator_noise": True} if simulator_noise else {}),
                                   **({"noise": noise} if redraw else {})}
    res, best, curves, walls, finals = _protocol(out, fitness, config, conditions, apriori_ctrl, seed=seed, runs=runs,
                                                 generations=generations, chunk=chunk, resume=resume,
                                                 progress=progress, task=task, keyed=redraw)
    if redraw:
        pick = jax.random.fold_in(jax.random.key(seed), NOISE_STREAM + 3)
        _pick_under_fresh_noise(world, spec, train_config, pick, finals, best, res, conditions, runs)
    else:
        _reevaluate_alone(fitness, best, res, conditions, runs)
    fresh = jax.random.fold_in(jax.random.key(seed), NOISE_STREAM + 1)
    if not noisy and noise_check:
        check_config = dataclasses.replace(train_config, sensor_noise=noise_check)
        _reevaluate_fresh_noise(world, spec, check_config, fresh, best, res, conditions, runs,
                                field="fitness_under_noise", noise_std=noise_check)
    eval_config, eval_key = dataclasses.replace(train_config, steps=eval_steps), None
    if noisy:
        _reevaluate_noise_free(sim.fitness_fn(world, spec, train_config.without_noise()), best, res, conditions, runs)
        # Noise the GA never saw: is the best owed to its one frozen realisation? The final
        # evaluation takes fresh noise too, since these controllers are made for noisy readings.
        _reevaluate_fresh_noise(world, spec, train_config, fresh, best, res, conditions, runs)
        eval_key = jax.random.fold_in(jax.random.key(seed), NOISE_STREAM + 2)
    # Under noise the light input is never exactly 0 (the mean of 8 clipped readings sits near
    # 0.4 std with a spread near 0.2 std): "a lamp was seen" needs a reading above that floor.
    # The simulator's dark reads up to 25 of 450 above 0 (and a mean of 8 readings no more).
    light_seen = LIGHT_SEEN + 3 * sensor_noise + (sim.SIM_LIGHT_DARK * sim.SIM_LIGHT_GAIN / sim.SIM_LIGHT_SPAN
                                                  if simulator_noise else 0.0)
    ev, tr = _evaluate_all(spec, everything, best, conditions, eval_config, eval_key)
    compile_s = compile_s()
    _analyse_conditions(res, ev, tr, everything, HELD_OUT, conditions, runs, light_seen)
    for cond in conditions:
        i = res[cond]["best_run"]
        rules.save(out / f"best_{cond}.json", spec, jax.tree.map(lambda a: a[i], best[cond]), names=NAMES,
                   description=f"best of {runs} runs x {generations} generations ({CONDITIONS[cond]}), run {i}; "
                               + (f"training fitness {res[cond]['fitness_fresh_noise_per_run'][i]:.4f} under "
                                  f"fresh noise, picked from its run (the GA's noisy best ever "
                                  f"{res[cond]['fitness_per_run'][i]:.4f})" if redraw else
                                  f"training fitness {res[cond]['fitness_alone_per_run'][i]:.4f} alone, "
                                  f"{res[cond]['fitness_per_run'][i]:.4f} in the GA"))
    _figures(out, res, curves, tr, everything, conditions, runs=runs, generations=generations, eval_steps=eval_steps,
             light_seen=light_seen)
    protocol = {"arena": arena, "runs": runs, "generations": generations, "pop_size": pop_size, "seed": seed,
                **({"noise": noise} if noisy else {}),
                **ga_settings(config),
                "capacity": spec.capacity, "init_rules": list(config.init_rules), "train": list(TRAIN),
                "held_out": list(HELD_OUT), "steps": steps, "eval_steps": eval_steps, "sensor_noise": sensor_noise,
                **({"simulator_noise": True} if simulator_noise else {}),
                **({} if noisy else {"noise_check": noise_check}),
                "light_seen_threshold": light_seen,
                "apriori_rules": str(apriori_path) if "apriori" in conditions else None,
                # Recorded only when it is not the default, so older summaries read as frozen.
                **({"apriori_consequents": apriori_consequents} if apriori_consequents != "frozen" else {}),
                "full_protocol": runs == FULL["runs"] and generations == FULL["generations"] and pop_size == 50}
    summary = _summary(protocol, res, bound, walls, compile_s)
    if set(conditions) == set(CONDITIONS) and runs >= 2:
        # The paper's claim, tested: the a-priori condition scores higher and varies less.
        fig = _run_figure(res["plain"])
        what = "under fresh noise" if fig == "fitness_fresh_noise_per_run" else "re-evaluated alone"
        summary["comparison"] = {"what": f"RFV + a-priori (b) against RFV (a): each run's best fitness, {what}",
                                 **compare(res["plain"][fig], res["apriori"][fig])}
    atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    table = table2([summary]) + "\n"
    if "comparison" in summary:
        table += "\n" + comparison_line(summary["comparison"]) + "\n"
    atomic_write(out / "table.md", table)
    print(table)
    # The GAs' wall time and the whole experiment's (its re-evaluations and figures too), which
    # the compile time belongs to: compiling can take longer than the GAs themselves.
    print(f"GA wall time {summary['wall_time_s']:.0f} s; the experiment {time.perf_counter() - started:.0f} s, "
          f"of it compiling {compile_s:.0f} s; wrote {out / 'summary.json'}, "
          f"table.md, {', '.join(f'best_{c}.json' for c in conditions)}, fitness_curves.png, trajectory.png, "
          f"internal_unit.png")
    return summary


def _summary(protocol, res, bound, walls, compile_s) -> dict:
    return {
        "protocol": protocol,
        "conditions": res,
        "fitness_bound": {"mean": float(bound.mean()), "per_scenario": dict(zip(protocol["train"], bound.tolist())),
                          "proximity": True},
        "wall_time_s": sum(walls.values()),
        "compile_time_s": compile_s,
        "paper_table2": PAPER_TABLE2,
        "machine": machine(),
        "versions": versions("jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx"),
    }


def _protocol(out, fitness, config, conditions, apriori, *, seed, runs, generations, chunk, resume, progress,
              task=None, keyed=False):
    """The GA runs of each condition, checkpointed in ``out``: per condition its results so far,
    its runs' best controllers, best-so-far curves (runs, generations), wall seconds and final
    (population, fitness)."""
    import jax

    from rfvjax.evolution import evolve

    res, best, curves, walls, finals = {}, {}, {}, {}, {}
    for k, cond in enumerate(conditions):
        t0 = time.perf_counter()
        if progress:
            print(f"[{k + 1}/{len(conditions)}] {CONDITIONS[cond]}")
        # Each condition has its own key, whichever conditions this call runs.
        ckey = jax.random.fold_in(jax.random.key(seed), list(CONDITIONS).index(cond))
        state, hist = evolve(ckey, fitness, config, generations=generations,
                             runs=runs, chunk=chunk, apriori=apriori if cond == "apriori" else None,
                             checkpoint=out / f"checkpoint_{cond}.npz", resume=resume, progress=progress,
                             task=task, keyed=keyed)
        walls[cond] = elapsed(out / f"checkpoint_{cond}.npz", time.perf_counter() - t0)
        fit = np.asarray(state.best_fitness, np.float64)
        res[cond] = {"fitness": stats(fit, maximize=True), "fitness_per_run": fit.tolist(),
                     "fitness_generation0": stats(np.asarray(hist["best"])[:, 0], maximize=True),
                     "wall_time_s": walls[cond], "rules_per_run": np.asarray(state.best.active).sum(1).tolist()}
        best[cond] = state.best
        curves[cond] = np.maximum.accumulate(np.asarray(hist["best"], np.float64), axis=1)
        finals[cond] = (state.population, state.fitness)
    return res, best, curves, walls, finals


def _run_figure(r) -> str:
    """The per-run figure that picks a condition's best controller and enters the comparison:
    the mean under fresh noise where the GA's own figure is a noisy one (redrawn noise), else
    the best re-evaluated alone."""
    return "fitness_alone_per_run" if "fitness_alone_per_run" in r else "fitness_fresh_noise_per_run"


def _pick_under_fresh_noise(world, spec, config, key, finals, best, res, conditions, runs,
                            draws: int = FRESH_DRAWS) -> None:
    """Redrawn noise: replaces each run's best ever (its luckiest noisy evaluation) by the
    candidate with the highest mean over ``draws`` fresh draws: the best ever and the final
    population's best :data:`PICK_CANDIDATES` - 1 by their last fitness. Records the pick
    (``picked``: 0 is the best ever, i > 0 the final population's i-th best) and its mean
    (``fitness_pick``)."""
    import jax

    from rfvjax.controller import Controller

    pop_size = np.shape(finals[conditions[0]][1])[1]  # every condition has the same population size
    C = 1 + min(PICK_CANDIDATES - 1, pop_size)  # fewer in a population smaller than that
    cands = []  # (conditions, runs, C, ...) per leaf
    for cond in conditions:
        pop, fit = finals[cond]
        order = np.argsort(-np.asarray(fit), axis=1, kind="stable")[:, :C - 1]  # (runs, C - 1)
        top = jax.tree.map(lambda a: np.asarray(a)[np.arange(runs)[:, None], order], pop)
        cands.append(jax.tree.map(lambda b, t: np.concatenate([np.asarray(b)[:, None], t], axis=1), best[cond], top))
    cands = jax.tree.map(lambda *a: np.stack(a), *cands)
    flat = Controller(*(jax.numpy.asarray(a.reshape((-1,) + a.shape[3:])) for a in cands))
    per_cond = _mean_under_fresh_noise(world, spec, flat, config, key, draws).reshape(len(conditions), runs, C)
    for k, cond in enumerate(conditions):
        i = np.argmax(np.nan_to_num(per_cond[k], nan=-np.inf), axis=1)
        best[cond] = Controller(*(jax.numpy.asarray(a[k, np.arange(runs), i]) for a in cands))
        res[cond].update({"picked": i.tolist(), "fitness_pick_per_run": per_cond[k, np.arange(runs), i].tolist(),
                          "rules_per_run": np.asarray(best[cond].active).sum(1).tolist()})


def _mean_under_fresh_noise(world, spec, pop, config, key, draws: int) -> np.ndarray:
    """Each controller of ``pop`` on the training scenarios: the mean fitness (P,) over
    ``draws`` noise realisations, ``fold_in(key, i)`` for i < ``draws``."""
    import jax

    from rfvjax.tasks.khepera import sim

    ev = jax.jit(lambda k: sim.evaluate(world, spec, pop, config, k).fitness)
    return np.mean([np.asarray(ev(jax.random.fold_in(key, i)), np.float64) for i in range(draws)], axis=0)


def _reevaluate_alone(fitness, best, res, conditions, runs) -> None:
    """Adds to ``res`` each run's best re-evaluated alone, and whether it scores the GA's figure.

    The GA's figures come from evaluations in batches of the whole population. A robot grazing
    a wall turns a rounding difference into a bump or none, so if rounding depended on the
    batch a selected best could owe its fitness to luck. Evaluations are batch-invariant
    (rfvjax.ordered, rfvjax.xla), so each best re-evaluated alone (P = 1) must score exactly
    what the GA recorded: checked here, on every run, and reported.
    """
    for cond, fa in _each_alone(fitness, best, conditions, runs):
        same = bool(np.array_equal(fa, np.asarray(res[cond]["fitness_per_run"], fa.dtype)))
        res[cond].update({"fitness_alone": stats(fa, maximize=True), "fitness_alone_per_run": fa.tolist(),
                          "alone_equals_ga": same})
        if not same:
            print(f"warning: {CONDITIONS[cond]}: a best re-evaluated alone scores differently from the GA's record "
                  f"(is XLA_FLAGS missing {' '.join(xla.DETERMINISTIC_FLAGS)}?)")


def _each_alone(fitness, best, conditions, runs):
    """(condition, (runs,) float array): each run's best scored by ``fitness`` alone (P = 1)."""
    import jax

    alone = jax.jit(fitness)
    for cond in conditions:
        yield cond, np.array([float(alone(jax.tree.map(lambda a: a[k:k + 1], best[cond]))[0]) for k in range(runs)])


def _reevaluate_noise_free(fitness, best, res, conditions, runs) -> None:
    """Adds to ``res`` each run's best evaluated alone without the frozen noise it evolved
    under (``fitness_noise_free``): how much of its fitness it owes to that one realisation."""
    for cond, f in _each_alone(fitness, best, conditions, runs):
        res[cond].update({"fitness_noise_free": stats(f, maximize=True), "fitness_noise_free_per_run": f.tolist()})


def _stacked(best, conditions):
    """Every run's best controller of each condition in one batch, condition by condition."""
    import jax

    from rfvjax.controller import Controller

    pop = jax.tree.map(lambda *a: np.concatenate(a), *[best[c] for c in conditions])
    return Controller(*(jax.numpy.asarray(a) for a in pop))


def _reevaluate_fresh_noise(world, spec, config, key, best, res, conditions, runs, draws: int = FRESH_DRAWS, *,
                            field: str = "fitness_fresh_noise", **extra) -> None:
    """Adds to ``res`` each run's best on the training scenarios under ``draws`` noise
    realisations it never met (``field``, default ``fitness_fresh_noise``: the mean over draws,
    per run, with ``extra`` recorded beside the statistics)."""
    f = _mean_under_fresh_noise(world, spec, _stacked(best, conditions), config, key, draws)
    for k, cond in enumerate(conditions):
        per = f[k * runs:(k + 1) * runs]
        res[cond].update({field: {**stats(per, maximize=True), "draws": draws, **extra},
                          f"{field}_per_run": per.tolist()})


def _evaluate_all(spec, everything, best, conditions, config, key=None):
    """Every run's best controller on all scenarios under ``config`` (a TaskConfig; ``key``
    when it has noise), in one batch (condition by condition, run by run): the evaluation and
    its trajectories as numpy arrays."""
    import jax

    from rfvjax.tasks.khepera import sim

    ev = sim.evaluate_jit(sim.make_world(everything), spec, _stacked(best, conditions), config, key, record=True)
    return ev, jax.tree.map(np.asarray, ev.trajectory)


def _analyse_conditions(res, ev, tr, everything, held_out, conditions, runs, light_seen=LIGHT_SEEN) -> None:
    """Adds to ``res`` the turns and semantics of every run's best, and picks each condition's
    best controller: the one that is best when run alone, not the luckiest in a batch (under
    fresh noise, where the GA's noise was redrawn)."""
    for k, cond in enumerate(conditions):
        rows = range(k * runs, (k + 1) * runs)
        analyses = [_analyse(everything, {n: tr[n][i] for n in tr}, held_out, light_seen) for i in rows]
        # NaN (a diverged rollout, were there one) is the worst, never the best.
        i = int(np.argmax(np.nan_to_num(np.asarray(res[cond][_run_figure(res[cond])], float), nan=-np.inf)))
        res[cond].update({
            "best_run": i, "best_controller": analyses[i],
            "held_out_turns_correct_mean": float(np.mean([a["held_out_turns_correct"] for a in analyses])),
            "semantics_per_run": [a["semantics"] for a in analyses],
            "fitness_all_scenarios_best": float(ev.per_scenario[k * runs + i].mean()),
        })


def _figures(out, res, curves, tr, everything, conditions, *, runs, generations, eval_steps,
             light_seen=LIGHT_SEEN) -> None:
    """``fitness_curves.png``, and the best controllers' ``trajectory.png`` and ``internal_unit.png``
    on :data:`FIGURE_SCENARIO`."""
    import matplotlib.pyplot as plt

    from rfvjax.tasks.khepera import plot

    fig, ax = plt.subplots(figsize=(7, 4))
    g = np.arange(1, generations + 1)
    for cond in conditions:
        c = curves[cond]
        line, = ax.plot(g, np.median(c, axis=0), label=f"rfvjax {CONDITIONS[cond]} (median of {runs} runs)")
        ax.fill_between(g, c.min(0), c.max(0), alpha=0.2, color=line.get_color())
        ax.axhline(PAPER_TABLE2[CONDITIONS[cond]]["mean"], color=line.get_color(), ls=":", lw=1,
                   label=f"paper {CONDITIONS[cond]} mean")
    ax.set(xlabel="generation", ylabel="best fitness so far", ylim=(0, 1), title="Khepera light-signal task")
    ax.legend(fontsize=8)
    savefig(fig, out / "fitness_curves.png")

    e = [sc.name for sc in everything].index(FIGURE_SCENARIO)
    sc = everything[e]
    rows = [k * runs + res[c]["best_run"] for k, c in enumerate(conditions)]
    fig = plot.plot_scenario(sc, [tr["pose"][r, e, :, :2] for r in rows], labels=[CONDITIONS[c] for c in conditions],
                             alive=[tr["alive"][r, e] for r in rows],
                             title=f"best controllers on held-out scenario {sc.name}, {eval_steps} steps")
    savefig(fig, out / "trajectory.png")
    fig, axes = plt.subplots(len(conditions), 1, figsize=(8, 2.6 * len(conditions)), squeeze=False)
    for ax, c, r in zip(axes[:, 0], conditions, rows):
        leaves = res[c]["best_controller"]["scenarios"][sc.name]["leaves"]
        plot.plot_internal(tr["h"][r, e, :, 0], lamp_seen=tr["inputs"][r, e, :, 4] > light_seen, intersections=leaves,
                           ax=ax, title=f"{CONDITIONS[c]}: internal unit on {sc.name} (corr. with 'lamp seen' "
                                        f"{res[c]['best_controller']['semantics']:.2f} over held-out scenarios)")
    fig.tight_layout()
    savefig(fig, out / "internal_unit.png")
