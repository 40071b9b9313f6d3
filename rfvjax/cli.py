"""Command line: ``rfvjax demo``, ``rfvjax plant``, ``rfvjax scenarios`` and ``rfvjax khepera``."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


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
        scs = [scenario.load(f) for f in args.files] if args.files else scenario.family()
        world = sim.make_world(scs)
    except (scenario.ScenarioError, ValueError, OSError) as e:
        print(f"rfvjax scenarios: {e}", file=sys.stderr)
        return 1
    print(f"{len(scs)} scenario(s); running the hand-written '{args.policy}' controller for {args.steps} steps; "
          f"results go to {out.resolve()}")
    config = sim.TaskConfig(steps=args.steps)
    fit, bumped, tr = jax.tree.map(np.asarray, sim.run_policy_jit(world, getattr(policies, args.policy),
                                                                  policies.MEMORY0, config))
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

    runs = args.runs or (khepera.FULL if args.full else khepera.REDUCED)["runs"]
    generations = args.generations or (khepera.FULL if args.full else khepera.REDUCED)["generations"]
    try:
        khepera.run(args.out, runs=runs, generations=generations, seed=args.seed, pop_size=args.pop_size,
                    chunk=args.chunk, apriori=args.apriori, conditions=args.conditions, steps=args.steps,
                    eval_steps=args.eval_steps, resume=args.resume, progress=not args.no_progress)
    except (ValueError, OSError) as e:  # a bad rule file or checkpoint: say so, no traceback
        print(f"rfvjax khepera: {e}", file=sys.stderr)
        return 1
    return 0


def _use_all_cores() -> None:
    """One XLA host device per core, so batched runs are sharded over the cores (XLA:CPU runs
    one program mostly on one core), and the settings that make MJX batch-invariant
    (:mod:`rfvjax.xla`). XLA reads them when jax first creates its backend, so this must run
    before any device is touched; a user's own XLA_FLAGS settings win."""
    from rfvjax import xla

    xla.configure(devices=os.cpu_count() or 1)


def _plant(args) -> int:
    from rfvjax.evolution import FinetuneConfig
    from rfvjax.experiments import plant

    ft = None
    if args.finetune:
        ft = FinetuneConfig(steps=args.ft_steps, learning_rate=args.ft_lr, top=args.ft_top, every=args.ft_every)
    plant.run(args.out, runs=args.runs, generations=args.generations, seed=args.seed, pop_size=args.pop_size,
              chunk=args.chunk, finetune=ft, resume=args.resume, progress=not args.no_progress)
    return 0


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="rfvjax", description="Recurrent Fuzzy Voronoi controllers in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="a short tour: memberships, a recurrent rollout, batched warm starts")
    demo.add_argument("--out", default="results/demo", help="output folder (default: results/demo)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--rules", type=int, default=6, help="random rules besides the 4 corners (0..12)")
    pl = sub.add_parser("plant", help="the paper's plant-control experiment (Table 1)",
                        description="Evolves RFV controllers for the recurrent plant of the paper's section 5.1 "
                                    "(defaults: the paper's protocol, 50 runs x 1200 generations).")
    pl.add_argument("--runs", type=_positive("--runs"), default=50, help="independent runs (default 50)")
    pl.add_argument("--generations", type=_positive("--generations"), default=1200, help="default 1200")
    pl.add_argument("--pop-size", type=_positive("--pop-size"), default=50, help="default 50")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--out", default="results/plant", help="output folder (default: results/plant)")
    pl.add_argument("--chunk", type=_positive("--chunk"), default=20, help="generations per compiled call")
    pl.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    pl.add_argument("--no-progress", action="store_true", help="no progress bar")
    ft = pl.add_argument_group("hybrid: Lamarckian fine-tuning of the consequents with Adam (beyond the paper)")
    ft.add_argument("--finetune", action="store_true", help="enable fine-tuning")
    ft.add_argument("--ft-every", type=_positive("--ft-every"), default=100, help="generations between (default 100)")
    ft.add_argument("--ft-steps", type=_positive("--ft-steps"), default=20, help="Adam steps (default 20)")
    ft.add_argument("--ft-top", type=_positive("--ft-top"), default=5, help="individuals per run (default 5)")
    ft.add_argument("--ft-lr", type=_positive("--ft-lr", float), default=0.01, help="learning rate (default 0.01)")
    sc = sub.add_parser("scenarios", help="write the Khepera scenario family and plot a hand-written controller in it",
                        description="Writes the eight Khepera scenarios as JSON files (or loads yours) and a "
                                    "top-down PNG of each, with the trajectory of a hand-written controller.")
    sc.add_argument("files", nargs="*", help="scenario files to check and plot (default: the generated family)")
    sc.add_argument("--out", default="results/scenarios", help="output folder (default: results/scenarios)")
    sc.add_argument("--policy", default="light_memory", choices=["light_memory", "memoryless", "braitenberg"])
    sc.add_argument("--steps", type=_positive("--steps"), default=500, help="control steps (default 500)")
    kh = sub.add_parser("khepera", help="the paper's evolutionary-robotics experiment (Table 2)",
                        description="Evolves RFV controllers for the Khepera light-signal task of the paper's "
                                    "section 5.2, without and with the a-priori rules of its Table 3. By default a "
                                    "reduced protocol (2 runs x 25 generations, a few minutes); --full runs the "
                                    "paper's 10 runs x 200 generations.")
    kh.add_argument("--full", action="store_true", help="the paper's protocol: 10 runs x 200 generations")
    kh.add_argument("--runs", type=_positive("--runs"), help="independent runs per condition (default 2; 10 with --full)")
    kh.add_argument("--generations", type=_positive("--generations"), help="default 25; 200 with --full")
    kh.add_argument("--pop-size", type=_positive("--pop-size"), default=50, help="default 50")
    kh.add_argument("--seed", type=int, default=0)
    kh.add_argument("--out", default="results/khepera", help="output folder (default: results/khepera)")
    kh.add_argument("--apriori", metavar="RULEFILE", help="a-priori rules (default: the paper's Table 3, shipped)")
    kh.add_argument("--conditions", nargs="+", choices=["plain", "apriori"], default=["plain", "apriori"],
                    help="which conditions to run (default both)")
    kh.add_argument("--steps", type=_positive("--steps"), default=500, help="control steps per scenario (default 500)")
    kh.add_argument("--eval-steps", type=_positive("--eval-steps"), default=800,
                    help="steps of the final evaluation on all eight scenarios (default 800)")
    kh.add_argument("--chunk", type=_positive("--chunk"), default=5, help="generations per compiled call")
    kh.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_*.npz")
    kh.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.command == "khepera":
        if args.pop_size < 2:
            ap.error("--pop-size must be >= 2")
        if len(set(args.conditions)) != len(args.conditions):
            ap.error("--conditions must not repeat a condition")
        _use_all_cores()
        return _khepera(args)
    if args.command == "scenarios":
        return _scenarios(args)
    if args.command == "plant":
        if args.pop_size < 2:
            ap.error("--pop-size must be >= 2")
        if args.ft_top > args.pop_size:
            ap.error("--ft-top cannot exceed --pop-size")
        _use_all_cores()
        return _plant(args)
    if args.command == "demo":
        if not 0 <= args.rules <= 12:
            ap.error("--rules must be between 0 and 12")
        return _demo(args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
