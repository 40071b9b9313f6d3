"""Command line: ``rfvjax demo``, ``rfvjax plant``, ``rfvjax scenarios``, ``rfvjax khepera`` and ``rfvjax rules``."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import inspect
import io
import re
import sys
import time
from pathlib import Path

from rfvjax.jsonio import DataFileError

# What a command reports in one line (``rfvjax <command>: <message>``, exit status 1) instead of
# a traceback: a bad input file (rule file, scenario, checkpoint: each error is a DataFileError
# naming the file) or one that cannot be read or written. Anything else is a bug and keeps its
# traceback.
BAD_FILE_ERRORS = (DataFileError, OSError)


def _demo(args) -> int:
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np

    from rfvjax import controller as C
    from rfvjax import plots
    from rfvjax.delaunay import membership_info, membership_trajectory

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    print(f"rfvjax demo on {jax.devices()[0].platform}; results go to {out.resolve()}")

    # A 2-D rule base: the square's corners plus random sites.
    K = 16
    sites = np.zeros((K, 2), np.float32)
    n_rules = 4 + args.rules
    sites[:n_rules] = np.vstack([[[0, 0], [1, 0], [0, 1], [1, 1]], rng.random((args.rules, 2))])
    active = np.arange(K) < n_rules
    grid = np.stack(np.meshgrid(np.linspace(0, 1, 100), np.linspace(0, 1, 100)), -1).reshape(-1, 2)
    mu, info = membership_info(jnp.asarray(sites), jnp.asarray(active), jnp.asarray(grid, jnp.float32))
    print(f"[1/3] memberships of {len(grid):,} grid points in {n_rules} rules: "
          f"max |sum - 1| = {float(jnp.abs(mu.sum(-1) - 1).max()):.1e}, all converged: {bool(info.converged.all())}")
    fig = plots.plot_membership_surface(sites, active, k=4, resolution=100)
    fig.savefig(out / "membership.png", dpi=120)

    # A recurrent controller: one input, one internal unit acting as a leaky memory.
    spec = C.ControllerSpec(n_inputs=1, n_outputs=1, n_internal=1, capacity=8)
    corners = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    coeffs = jnp.zeros((8, 2, 3)).at[:4, 0, 2].set(1.0).at[:4, 1, 1].set(0.2).at[:4, 1, 2].set(0.8)
    ctrl = C.Controller(jnp.zeros((8, 2)).at[:4].set(corners), coeffs, jnp.arange(8) < 4, jnp.zeros(8, bool))
    T = 120
    xs = (jnp.arange(T) % 60 < 20).astype(jnp.float32)[:, None]
    ys, hs, conv = jax.jit(lambda c, x: C.rollout(spec, c, x))(ctrl, xs)
    print(f"[2/3] recurrent rollout of {T} steps: output follows a leaky memory of the input "
          f"(peak {float(ys.max()):.3f}), all converged: {bool(conv.all())}")
    fig = plots.plot_rollout(ys, hs, ref=xs[:, 0], labels=["y", "h"], ref_label="input x")
    fig.savefig(out / "rollout.png", dpi=120)

    # Batched, warm-started memberships along trajectories of a population of site sets.
    P, Tq = 20, 500
    pop = rng.random((P, K, 2)).astype(np.float32)
    t = np.linspace(0, 4 * np.pi, Tq)
    xq = 0.5 + 0.35 * np.stack([np.cos(t), np.sin(1.3 * t)], -1)
    xq = np.broadcast_to(xq, (P, Tq, 2)).astype(np.float32)
    f = jax.jit(jax.vmap(membership_trajectory))
    jax.block_until_ready(f(jnp.asarray(pop), jnp.ones((P, K), bool), jnp.asarray(xq)))
    t1 = time.perf_counter()
    mu_t, info_t = jax.block_until_ready(f(jnp.asarray(pop), jnp.ones((P, K), bool), jnp.asarray(xq)))
    rate = P * Tq / (time.perf_counter() - t1)
    print(f"[3/3] {P} site sets x {Tq} warm-started steps: {rate:,.0f} memberships/s, "
          f"{float(info_t.pivots.mean()):.2f} pivots per step")
    print(f"done in {time.perf_counter() - t0:.1f} s; figures: {out / 'membership.png'}, {out / 'rollout.png'}")
    return 0


def _scenarios(args) -> int:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np

    from rfvjax.experiments.common import savefig
    from rfvjax.tasks.khepera import plot, policies, scenario, sim

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        scs = [scenario.load(f) for f in args.files] if args.files else scenario.family(arena=args.arena)
        world = sim.make_world(scs)
    except (*BAD_FILE_ERRORS, ValueError) as e:  # ValueError: make_world refuses files that cannot share a world
        return _fail("scenarios", e)
    # The hand-written controllers are tuned per arena: files take those of the arena asked for.
    hand = policies.for_arena(args.arena)
    print(f"{len(scs)} scenario(s); running the hand-written '{args.policy}' controller ({args.arena} arena's) for "
          f"{args.steps} steps; results go to {out.resolve()}")
    config = sim.TaskConfig(steps=args.steps)
    fit, bumped, tr = jax.tree.map(np.asarray, sim.run_policy_jit(world, getattr(hand, args.policy), hand.MEMORY0,
                                                                  config))
    print("| scenario | fitness | bumped | turns taken | expected |\n|---|---|---|---|---|")
    for e, sc in enumerate(scs):
        name = sc.name or f"scenario{e}"
        if not args.files:
            scenario.save(out / f"{name}.json", sc)
        turns = scenario.turns_taken(sc, tr["pose"][e, :, :2])
        print(f"| {name} | {fit[e]:.3f} | {'yes' if bumped[e] else 'no'} | {', '.join(str(t) for t in turns)} | "
              f"{', '.join(sc.turns)} |")
        savefig(plot.plot_scenario(sc, [tr["pose"][e]], labels=[args.policy], alive=[tr["alive"][e]]),
                out / f"{name}.png")
    print(f"wrote {'the scenario files and ' if not args.files else ''}one top-down PNG per scenario to {out}")
    return 0


def _khepera(args) -> int:
    from rfvjax.experiments import khepera

    protocol = khepera.FULL if args.full else khepera.REDUCED
    try:
        khepera.run(args.out, runs=args.runs or protocol["runs"],
                    generations=args.generations or protocol["generations"], seed=args.seed, pop_size=args.pop_size,
                    chunk=args.chunk, apriori=args.apriori, conditions=args.conditions, steps=args.steps,
                    eval_steps=args.eval_steps, resume=args.resume, progress=not args.no_progress, arena=args.arena,
                    out_of_hull=args.out_of_hull, sensor_noise=args.sensor_noise, noise=args.noise,
                    noise_check=args.noise_check, simulator_noise=args.simulator_noise,
                    apriori_consequents=args.apriori_consequents)
    except BAD_FILE_ERRORS as e:
        return _fail("khepera", e)
    return 0


def _plant(args) -> int:
    from rfvjax.evolution import FinetuneConfig, MutationSchedule
    from rfvjax.experiments import plant

    ft = None
    if args.finetune:
        ft = FinetuneConfig(steps=args.ft_steps, learning_rate=args.ft_lr, top=args.ft_top, every=args.ft_every,
                            sites=args.ft_sites, site_learning_rate=args.ft_site_lr)
    try:
        plant.run(args.out, runs=args.runs, generations=args.generations, seed=args.seed, pop_size=args.pop_size,
                  chunk=args.chunk, finetune=ft, resume=args.resume, progress=not args.no_progress,
                  out_of_hull=args.out_of_hull, train_references=args.train_references,
                  schedule=None if args.shrink_mutation is None else MutationSchedule(args.shrink_mutation))
    except BAD_FILE_ERRORS as e:
        return _fail("plant", e)
    return 0


# The rule files of an `rfvjax khepera` results folder, in the order `rfvjax rules FOLDER` prints them.
_BEST_FILES = ("best_plain.json", "best_apriori.json")


def _rule_files(path: Path) -> list[Path]:
    """A rule file, or the best controllers of a results folder (those of :data:`_BEST_FILES` it has)."""
    if not path.is_dir():
        return [path]
    found = [path / f for f in _BEST_FILES if (path / f).is_file()]
    if not found:
        raise DataFileError(f"{path}: a folder without {' or '.join(_BEST_FILES)} (not an `rfvjax khepera` "
                            "results folder)")
    return found


def _results_arena(path: Path):
    """The arena a results folder's controllers were evolved in (its ``summary.json``), or None
    for a rule file or a folder without a summary. A summary without the key predates the paper
    arena: the H-tree."""
    from rfvjax.jsonio import read_json

    summary = path / "summary.json"
    if not (path.is_dir() and summary.is_file()):
        return None
    d = read_json(summary)
    protocol = d.get("protocol") if isinstance(d, dict) else None
    if not isinstance(protocol, dict):
        raise DataFileError(f"{summary}: no 'protocol' object (not an `rfvjax khepera` summary)")
    return protocol.get("arena") or "htree"


def _trajectory_scenario(what: str, arena: str):
    """``--trajectory``: a scenario of the Khepera family of ``arena`` by name, or a scenario file."""
    from rfvjax.tasks.khepera import maze, scenario

    names = maze.TRAIN + maze.HELD_OUT
    if what in names:
        return maze.family([what], arena=arena)[0]
    if Path(what).suffix.lower() == ".json" or Path(what).exists():
        return scenario.load(what)
    raise DataFileError(f"--trajectory {what!r}: neither a scenario of the Khepera family ({', '.join(sorted(names))}) "
                        "nor a scenario file")


def _rules(args) -> int:
    from rfvjax import describe, rules

    try:
        loaded = []
        for f in _rule_files(Path(args.file)):
            spec, ctrl = rules.load(f)
            loaded.append((f, spec, ctrl, describe.names_of(f, spec)))  # valid: rules.load has checked it
    except BAD_FILE_ERRORS as e:
        return _fail("rules", e)
    if args.trajectory is None:
        print("\n\n".join(f"{f}:\n{describe.rule_text(spec, ctrl, names)}" for f, spec, ctrl, names in loaded))
        return 0

    import jax
    import jax.numpy as jnp
    import numpy as np

    from rfvjax.controller import Controller, normalize_inputs
    from rfvjax.experiments import khepera
    from rfvjax.tasks.khepera import sim, turns_taken

    khepera_shape = (5, 2, 1)  # [L, C, R, B, G] -> motors v1, v2, one internal unit (sim.make_spec)
    for f, spec, _, _ in loaded:
        if (spec.n_inputs, spec.n_outputs, spec.n_internal) != khepera_shape:
            return _fail("rules", DataFileError(
                f"{f}: --trajectory runs Khepera scenarios only, for controllers with 5 inputs, 2 outputs and 1 "
                f"internal unit; this one has {spec.n_inputs}, {spec.n_outputs} and {spec.n_internal}"))
    # The simulator's spec (its inputs are already in [0, 1]); rules act on normalised inputs, so
    # a file's own bounds do not change what its rules do here. One capacity for all: one batch.
    sim_spec = sim.make_spec(capacity=max(spec.capacity for _, spec, _, _ in loaded))
    try:
        # A family name means the arena asked for, else the one the results folder's controllers
        # were evolved in, else the experiment's default.
        arena = args.arena or _results_arena(Path(args.file)) or _defaults(khepera.run)["arena"]
        sc = _trajectory_scenario(args.trajectory, arena)
        world = sim.make_world([sc])
        ctrls = [rules.load(f, spec=sim_spec)[1] for f, _, _, _ in loaded]
    except (*BAD_FILE_ERRORS, ValueError) as e:  # ValueError: make_world refuses an arena MJX cannot serve
        return _fail("rules", e)
    pop = Controller(*(jnp.stack([jnp.asarray(getattr(c, k)) for c in ctrls]) for k in Controller._fields))
    where = f"{sc.name} ({arena} arena)" if args.trajectory == sc.name else sc.name or args.trajectory
    print(f"compiling and running {len(ctrls)} robot(s) on {where} for {args.steps} steps...",
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    ev = sim.evaluate_jit(world, sim_spec, pop, sim.TaskConfig(steps=args.steps), record=True)
    tr = jax.tree.map(lambda a: np.asarray(a)[:, 0], ev.trajectory)  # the one scenario
    print(f"simulated in {time.perf_counter() - t0:.0f} s; computing the memberships...", file=sys.stderr, flush=True)
    norm = jax.vmap(lambda x, h: normalize_inputs(sim_spec, x, h))
    figs = []
    for i, ((f, spec, ctrl, names), c) in enumerate(zip(loaded, ctrls)):
        # The path ends at the first bump: the fitness stops there, and a robot against a wall is
        # not where the rules are meant to be read. alive[t] is the state before step t.
        T = max(int(tr["alive"][i].sum()), 1)
        # Step t's query is I = x(t) : h(t - 1), the internal unit fed back (0 before the first step).
        h_prev = np.concatenate([np.zeros((1, 1), tr["h"].dtype), tr["h"][i, :T - 1]])
        I = np.asarray(norm(jnp.asarray(tr["inputs"][i, :T]), jnp.asarray(h_prev)))
        stats = describe.firing(sim_spec, c, I)
        bumped = bool(np.asarray(ev.bumped)[i, 0])
        bump = f"bumped after {T} steps" if bumped else "no bump"
        want = ", ".join(sc.turns)
        took = ", ".join("not reached" if t is None else str(t) for t in turns_taken(sc, tr["pose"][i, :T, :2]))
        print(f"{f}:\n{describe.rule_text(spec, ctrl, names)}\n\n"
              f"On {where}, {args.steps} steps: fitness {float(ev.fitness[i]):.4f}, {bump}; "
              f"turns taken: {took or 'none'} (wanted: {want}). Firing over the {stats['steps']} steps before "
              f"{'the bump' if bumped else 'the end'}:\n{describe.firing_table(stats)}"
              + ("\n" if i < len(loaded) - 1 else ""))
        figs.append((f, stats))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from rfvjax.experiments.common import savefig

        fig, axes = plt.subplots(len(figs), 1, figsize=(9, 3.2 * len(figs)), squeeze=False)
        for ax, (f, stats) in zip(axes[:, 0], figs):
            describe.plot_firing(stats, ax=ax, title=f"{Path(f).name} on {where}: membership of each rule")
        fig.tight_layout()
        try:
            savefig(fig, Path(args.plot))
        except OSError as e:
            return _fail("rules", e)
        print(f"wrote {args.plot}")
    return 0


def _fail(command: str, error: Exception) -> int:
    """One line on stderr for a bad input file (no traceback); the exit status of every such error."""
    print(f"rfvjax {command}: {error}", file=sys.stderr)
    return 1


def _use_all_cores() -> None:
    """One XLA host device per core and the settings that make MJX batch-invariant
    (:func:`rfvjax.xla.configure`); before any device is touched. A user's own XLA_FLAGS win."""
    from rfvjax import xla

    xla.configure(devices="cores")


# mujoco.mjx imports its optional Warp (GPU) backend and prints these when Warp is not
# installed; rfvjax never uses Warp, so its commands leave them out.
_WARP_NOTICE = re.compile(r"Failed to import (warp|mujoco_warp): No module named '[\w.]+'\n?")


def _import_mjx_quietly() -> None:
    """Imports ``mujoco.mjx`` with the Warp notices above filtered out of what it prints;
    anything else it prints, and any error, comes through."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            importlib.import_module("mujoco.mjx")
    finally:
        sys.stdout.write(_without_warp_notices(buf.getvalue()))


def _without_warp_notices(text: str) -> str:
    return "".join(line for line in text.splitlines(keepends=True) if not _WARP_NOTICE.fullmatch(line))


def _defaults(fn) -> dict:
    """The keyword defaults of ``fn``: the commands take theirs from the experiments' ``run``."""
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not p.empty}


def _unit_fraction(name):
    """An argparse type: a number in [0, 1)."""

    def parse(v):
        try:
            x = float(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {v!r}") from None
        if not 0 <= x < 1:
            raise argparse.ArgumentTypeError(f"{name} must be in [0, 1), got {x}")
        return x

    return parse


def _positive(name, cast=int):
    """An argparse type: a number of type ``cast`` that must be positive (>= 1 for ints)."""
    what = "an integer" if cast is int else "a number"

    def parse(v):
        try:
            x = cast(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {what}, got {v!r}") from None
        if not (x >= 1 if cast is int else x > 0):
            raise argparse.ArgumentTypeError(f"{name} must be {'>= 1' if cast is int else '> 0'}, got {x}")
        return x

    return parse


def _positive_option(parser, flag: str, default, what: str = "", cast=int) -> None:
    """Adds ``flag``: a positive number (:func:`_positive`) whose help states its default."""
    parser.add_argument(flag, type=_positive(flag, cast), default=default,
                        help=f"{what} (default {default})" if what else f"default {default}")


def _out_of_hull_option(parser) -> None:
    from rfvjax.delaunay import DEFAULT_OUT_OF_HULL, OUT_OF_HULL

    parser.add_argument("--out-of-hull", choices=list(OUT_OF_HULL), default=DEFAULT_OUT_OF_HULL,
                        help="how memberships extend beyond the sites' convex hull (part of every controller; "
                             f"default: {DEFAULT_OUT_OF_HULL})")


def _cache_option(parser) -> None:
    from rfvjax.xla import CACHE_ENV

    g = parser.add_mutually_exclusive_group()
    g.add_argument("--compile-cache", metavar="DIR",
                   help=f"keep compiled programs in DIR, so that a later run skips their compiles (default: "
                        f"${CACHE_ENV} if set, else ~/.cache/rfvjax/xla; {CACHE_ENV}=off leaves it off)")
    g.add_argument("--no-compile-cache", action="store_true", help="compile everything afresh and keep nothing")


def _start_compile_cache(args) -> None:
    """Turns on the compile cache the options ask for (:func:`rfvjax.xla.compile_cache`) and says
    where it is, on stderr; before anything compiles."""
    from rfvjax import xla

    if args.no_compile_cache:
        return
    where = xla.compile_cache(args.compile_cache)
    if where is not None:
        print(f"compile cache: {where} ({xla.cache_size(where) / 1e6:.0f} MB; --no-compile-cache to leave it off)",
              file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    """The ``rfvjax`` argument parser; the experiments' defaults come from their ``run``."""
    import dataclasses

    from rfvjax.evolution.finetune import FinetuneConfig
    from rfvjax.experiments import khepera, plant
    from rfvjax.tasks import plant as plant_task

    ap = argparse.ArgumentParser(prog="rfvjax", description="Recurrent Fuzzy Voronoi controllers in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="a short tour: memberships, a recurrent rollout, batched warm starts")
    demo.add_argument("--out", default="results/demo", help="output folder (default: results/demo)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--rules", type=int, default=6, help="random rules besides the 4 corners (0..12)")
    _cache_option(demo)
    pl_run = _defaults(plant.run)
    pl = sub.add_parser("plant", help="the paper's plant-control experiment (Table 1)",
                        description="Evolves RFV controllers for the recurrent plant of the paper's section 5.1 "
                                    f"(defaults: the paper's protocol, {pl_run['runs']} runs x "
                                    f"{pl_run['generations']} generations).")
    _positive_option(pl, "--runs", pl_run["runs"], "independent runs")
    _positive_option(pl, "--generations", pl_run["generations"])
    _positive_option(pl, "--pop-size", pl_run["pop_size"])
    pl.add_argument("--seed", type=int, default=pl_run["seed"])
    pl.add_argument("--out", default=pl_run["out"], help=f"output folder (default: {pl_run['out']})")
    _positive_option(pl, "--chunk", pl_run["chunk"], "generations per compiled call")
    pl.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    pl.add_argument("--no-progress", action="store_true", help="no progress bar")
    _out_of_hull_option(pl)
    _cache_option(pl)
    n_refs = len(plant_task.TRAINING_EXCITATIONS)
    pl.add_argument("--train-references", type=int, default=0, metavar="N", choices=range(n_refs + 1),
                    help=f"also train on N other references, 0 to {n_refs} (default 0: the paper's reference alone; "
                         "the table stays the paper reference's RMS)")
    pl.add_argument("--shrink-mutation", type=float, default=None, metavar="F",
                    help="tuned GA (beyond the paper): mutation scales shrink geometrically to F times theirs "
                         "by the last generation, 0 < F <= 1 (default: fixed, as in the paper)")
    ftd = {f.name: f.default for f in dataclasses.fields(FinetuneConfig)}
    ft = pl.add_argument_group("hybrid: Lamarckian fine-tuning with Adam (beyond the paper)")
    ft.add_argument("--finetune", action="store_true", help="enable fine-tuning (of the consequents)")
    ft.add_argument("--ft-sites", action="store_true", help="with --finetune: move the sites too")
    _positive_option(ft, "--ft-every", ftd["every"], "generations between")
    _positive_option(ft, "--ft-steps", ftd["steps"], "Adam steps")
    _positive_option(ft, "--ft-top", ftd["top"], "individuals per run")
    _positive_option(ft, "--ft-lr", ftd["learning_rate"], "learning rate", cast=float)
    _positive_option(ft, "--ft-site-lr", ftd["site_learning_rate"], "learning rate of the sites (unit cube)",
                     cast=float)
    sc = sub.add_parser("scenarios", help="write the Khepera scenario family and plot a hand-written controller in it",
                        description="Writes the eight Khepera scenarios as JSON files (or loads yours) and a "
                                    "top-down PNG of each, with the trajectory of a hand-written controller.")
    sc.add_argument("files", nargs="*", help="scenario files to check and plot (default: the generated family)")
    sc.add_argument("--out", default="results/scenarios", help="output folder (default: results/scenarios)")
    sc.add_argument("--policy", default="light_memory",
                    choices=["light_memory", "memoryless", "braitenberg", "wrong_turn"])
    sc.add_argument("--arena", choices=list(khepera.ARENAS), default=khepera.ARENAS[0],
                    help=f"the generated family's arena, and whose hand-written controllers run "
                         f"(default: {khepera.ARENAS[0]})")
    _positive_option(sc, "--steps", 500, "control steps")
    _cache_option(sc)
    kh_run, red, full = _defaults(khepera.run), khepera.REDUCED, khepera.FULL
    kh = sub.add_parser("khepera", help="the paper's evolutionary-robotics experiment (Table 2)",
                        description="Evolves RFV controllers for the Khepera light-signal task of the paper's "
                                    "section 5.2, without and with the a-priori rules of its Table 3. By default a "
                                    f"reduced protocol ({red['runs']} runs x {red['generations']} generations, a few "
                                    f"minutes); --full runs the paper's {full['runs']} runs x {full['generations']} "
                                    "generations.")
    kh.add_argument("--full", action="store_true",
                    help=f"the paper's protocol: {full['runs']} runs x {full['generations']} generations")
    kh.add_argument("--runs", type=_positive("--runs"),
                    help=f"independent runs per condition (default {red['runs']}; {full['runs']} with --full)")
    kh.add_argument("--generations", type=_positive("--generations"),
                    help=f"default {red['generations']}; {full['generations']} with --full")
    _positive_option(kh, "--pop-size", kh_run["pop_size"])
    kh.add_argument("--seed", type=int, default=kh_run["seed"])
    kh.add_argument("--out", default=kh_run["out"], help=f"output folder (default: {kh_run['out']})")
    kh.add_argument("--apriori", metavar="RULEFILE", help="a-priori rules (default: the paper's Table 3, shipped)")
    kh.add_argument("--conditions", nargs="+", choices=list(khepera.CONDITIONS), default=list(kh_run["conditions"]),
                    help="which conditions to run (default: " + " ".join(kh_run["conditions"]) + ")")
    _positive_option(kh, "--steps", kh_run["steps"], "control steps per scenario")
    _positive_option(kh, "--eval-steps", kh_run["eval_steps"], "steps of the final evaluation on all eight scenarios")
    _positive_option(kh, "--chunk", kh_run["chunk"], "generations per compiled call")
    kh.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_*.npz")
    kh.add_argument("--no-progress", action="store_true", help="no progress bar")
    kh.add_argument("--arena", choices=list(khepera.ARENAS), default=kh_run["arena"],
                    help=f"paper: 19 cm corridors, arrival ends the trial; htree: the harder 12 cm H-tree "
                         f"(default: {kh_run['arena']})")
    _out_of_hull_option(kh)
    _cache_option(kh)
    kh.add_argument("--apriori-consequents", choices=list(khepera.APRIORI_CONSEQUENTS),
                    default=kh_run["apriori_consequents"],
                    help="'frozen' keeps the a-priori rules whole; 'evolve' fixes only their sites and lets "
                         "mutation change their coefficients (ours: the other reading of the paper's \"fixed "
                         f"Voronoi sites\") (default: {kh_run['apriori_consequents']})")
    kh.add_argument("--sensor-noise", type=_unit_fraction("--sensor-noise"), default=kh_run["sensor_noise"],
                    metavar="STD",
                    help="evolve under Gaussian noise of this std on every normalised sensor reading, one frozen "
                         "realisation per training scenario (default 0: none, the paper states none); the bests "
                         "are also re-evaluated without it and under fresh noise")
    kh.add_argument("--simulator-noise", action="store_true",
                    help="evolve under the noise of the simulator the paper used (Michel's Khepera Simulator 2.0: "
                         "+-10%% on proximity, +-5%% on light, +-10%% on each move's length, +-5%% on its turn), "
                         "frozen or redrawn as --noise says; alone or with --sensor-noise")
    kh.add_argument("--noise", choices=list(khepera.NOISE_MODES), default=kh_run["noise"],
                    help="with --sensor-noise or --simulator-noise: 'frozen', one realisation for the whole run, "
                         "or 'redrawn', new noise every generation (each run's best then picked again under fresh "
                         "draws) "
                         f"(default: {kh_run['noise']})")
    kh.add_argument("--noise-check", type=_unit_fraction("--noise-check"), default=kh_run["noise_check"],
                    metavar="STD",
                    help="without --sensor-noise or --simulator-noise: also score each run's best under sensor "
                         f"noise of this std, {khepera.FRESH_DRAWS} fresh draws "
                         f"(default {kh_run['noise_check']:g}; 0: skip)")
    ru = sub.add_parser("rules", help="print a rule base as if-then text; with --trajectory, how much each rule fires",
                        description="Prints the rules of a rule file (or of the best controllers of an `rfvjax "
                                    "khepera` results folder) as if-then text with the input and output names. "
                                    "With --trajectory, runs each controller in a Khepera scenario and prints each "
                                    "rule's share of the membership weight along the path.")
    ru.add_argument("file", metavar="FILE", help="a rule file, or a results folder (its best_plain.json and "
                                                 "best_apriori.json)")
    ru.add_argument("--trajectory", metavar="SCENARIO",
                    help="a Khepera scenario: a name of the family (LLL, LLR, ..., RRR) or a scenario file")
    _positive_option(ru, "--steps", kh_run["eval_steps"], "control steps of the trajectory, as in the experiment's "
                                                         "final evaluation")
    ru.add_argument("--arena", choices=list(khepera.ARENAS),
                    help="the arena of a scenario named in --trajectory (default: a results folder's own, from its "
                         f"summary.json; else {kh_run['arena']}, the experiment's)")
    ru.add_argument("--plot", metavar="PNG", help="with --trajectory: a figure of each rule's membership over time")
    _cache_option(ru)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.command == "khepera":
        if args.pop_size < 2:
            ap.error("--pop-size must be >= 2")
        if len(set(args.conditions)) != len(args.conditions):
            ap.error("--conditions must not repeat a condition")
        if args.noise == "redrawn" and not (args.sensor_noise or args.simulator_noise):
            ap.error("--noise redrawn needs --sensor-noise > 0 or --simulator-noise")
        _use_all_cores()
        _import_mjx_quietly()
        _start_compile_cache(args)
        return _khepera(args)
    if args.command == "scenarios":
        _import_mjx_quietly()
        _start_compile_cache(args)
        return _scenarios(args)
    if args.command == "plant":
        if args.pop_size < 2:
            ap.error("--pop-size must be >= 2")
        if args.ft_top > args.pop_size:
            ap.error("--ft-top cannot exceed --pop-size")
        if args.ft_sites and not args.finetune:
            ap.error("--ft-sites needs --finetune")
        if args.shrink_mutation is not None and not 0 < args.shrink_mutation <= 1:
            ap.error("--shrink-mutation must be in (0, 1]")
        _use_all_cores()
        _start_compile_cache(args)
        return _plant(args)
    if args.command == "rules":
        if args.plot and not args.trajectory:
            ap.error("--plot needs --trajectory")
        if args.trajectory:
            from rfvjax import xla

            xla.configure()  # MJX batch-invariant: the fitness is the experiment's bits
            _import_mjx_quietly()
            _start_compile_cache(args)
        return _rules(args)
    if args.command == "demo":
        if not 0 <= args.rules <= 12:
            ap.error("--rules must be between 0 and 12")
        _start_compile_cache(args)
        return _demo(args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
