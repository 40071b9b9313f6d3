"""Command line: ``rfvjax demo`` (more experiments join as they land)."""

from __future__ import annotations

import argparse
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="rfvjax", description="Recurrent Fuzzy Voronoi controllers in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="a short tour: memberships, a recurrent rollout, batched warm starts")
    demo.add_argument("--out", default="results/demo", help="output folder (default: results/demo)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--rules", type=int, default=6, help="random rules besides the 4 corners (0..12)")
    args = ap.parse_args(argv)
    if args.command == "demo":
        if not 0 <= args.rules <= 12:
            ap.error("--rules must be between 0 and 12")
        return _demo(args)
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
