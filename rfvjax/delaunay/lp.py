"""The lifted linear programme of one site set: its columns, costs, tolerances and state types.

Columns are the K real sites followed by the n + 1 virtual vertices of a bounding simplex; the
three cost levels are the virtual weight, the paraboloid lifting and the symbolic tie-break
(see :mod:`rfvjax.delaunay`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.ordered import fsum, vecmat

__all__ = ["SiteSet", "LPState", "Info", "MAX_DUAL_PIVOTS", "OUT_OF_HULL", "DEFAULT_OUT_OF_HULL", "LEGACY_OUT_OF_HULL",
           "check_out_of_hull", "virtual_side",
           "tolerances", "build", "rhs"]

# Bounding simplex {z >= -MARGIN, sum(z + MARGIN) <= n (1 + MARGIN) + MARGIN} around [0, 1]^n.
# Moderate on purpose: its vertices enter the basis outside the hull and huge coordinates would
# cost precision in float32.
_MARGIN = 2.0


# How memberships are extended outside the convex hull of the active sites (see rfvjax.delaunay):
# "large-simplex" is the paper's literal construction, the Delaunay triangulation of the sites
# together with the bounding simplex's vertices, which carry no rule; "least-virtual" minimises
# the weight on those vertices first (inside the hull: exactly the sites' own Delaunay
# triangulation). Both renormalise the real-site weights. The default is chosen by the study in
# benchmarks/out_of_hull_study.py (benchmarks/RESULTS.md): better plant and Khepera controllers.
OUT_OF_HULL = ("large-simplex", "least-virtual")
DEFAULT_OUT_OF_HULL = "large-simplex"
# The only rule before it became a choice: what version 1 rule files and older checkpoints mean.
LEGACY_OUT_OF_HULL = "least-virtual"


def check_out_of_hull(rule) -> str:
    if rule not in OUT_OF_HULL:
        raise ValueError(f"out_of_hull must be one of {', '.join(map(repr, OUT_OF_HULL))}, got {rule!r}")
    return rule


# Pivot cap of every dual simplex solve (a lane that reaches it reports converged=False).
MAX_DUAL_PIVOTS = 100


def tolerances(dtype, levels: int = 3):
    """Tolerances: feasibility, pivot size, and one per cost level (virtual, lifted, tie-break).

    ``levels``: how many cost levels the site set has (``SiteSet.C.shape[0]``): 3, or 2 under
    "large-simplex", which has no virtual level; the per-level tuple then holds the last two.

    The lifted level's tolerance is the crux in float32: it must exceed the rounding noise of
    the reduced costs (so exact ties on co-spherical sites are seen as ties and go to the
    tie-break level the same way for every query) yet stay below the gaps of sites in general
    position (so the triangulation is still Delaunay's).
    """
    if jnp.dtype(dtype) == jnp.float64:
        return 1e-11, 1e-9, (1e-12, 1e-11, 1e-11)[3 - levels:]
    return 2e-6, 1e-5, (1e-6, 1e-5, 1e-5)[3 - levels:]


def _perturbation_matrix(n: int) -> np.ndarray:
    # A fixed, "generic" symmetric matrix: off-diagonal terms break the ties of grids and cube
    # corners (a separable tie-break would not), irrational-looking entries avoid new ties.
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    q = np.sin(1.0 + 1.7 * i + 2.3 * j + 0.9 * i * j) + np.cos(0.5 + 1.3 * (i + j))
    return 0.5 * (q + q.T)


class SiteSet(NamedTuple):
    """One site set prepared for the LP. Columns: K real sites, then n + 1 virtual vertices."""

    A: jax.Array  # (n+1, N) float: columns [p - 1/2; 1], N = K + n + 1
    # (L, N) float: lexicographic costs, L = 3 under "least-virtual" (virtual weight, lifting,
    # tie-break) and 2 under "large-simplex" (lifting, tie-break): its virtual level would be all
    # zero, and every pricing test would pass over it (1/3 of each pivot's price update).
    C: jax.Array
    allowed: jax.Array  # (N,) bool: may enter the basis (active, not a later duplicate)
    rep: jax.Array  # (K,) int32: index of the first identical active site
    share: jax.Array  # (K,) float: 1 / size of the duplicate group (0 if inactive)


class LPState(NamedTuple):
    """A simplex basis and what the solver needs to continue from it."""

    basis: jax.Array  # (n+1,) int32 column indices
    Binv: jax.Array  # (n+1, n+1) float
    xB: jax.Array  # (n+1,) float basic weights
    D: jax.Array  # (L, N) float reduced costs, one row per cost level of SiteSet.C
    converged: jax.Array  # () bool: optimal within the iteration cap
    pivots: jax.Array  # () int32: pivots of the last solve


class Info(NamedTuple):
    converged: jax.Array  # bool, same batch shape as the queries
    pivots: jax.Array  # int32, same batch shape as the queries


def virtual_side(n: int) -> float:
    """The edge length of the bounding simplex's right-angled corner (the unit cube's is 1)."""
    return n * (1.0 + _MARGIN) + _MARGIN


def _virtual_vertices(n: int, dtype) -> jax.Array:
    side = virtual_side(n)
    v0 = -_MARGIN * np.ones(n)
    return jnp.asarray(np.vstack([v0, v0 + side * np.eye(n)]), dtype)


def build(sites: jax.Array, active: jax.Array, out_of_hull: str = DEFAULT_OUT_OF_HULL) -> SiteSet:
    """Prepares a site set (K, n) with mask (K,) for :func:`solve_primal` / :func:`solve_dual`.

    ``out_of_hull`` (one of :data:`OUT_OF_HULL`, a Python string) only sets the costs: every
    solver and readout is the same for both rules.
    """
    check_out_of_hull(out_of_hull)
    K, n = sites.shape
    dtype = sites.dtype
    active = active.astype(bool)
    pts = jnp.concatenate([sites, _virtual_vertices(n, dtype)], axis=0)  # (N, n)
    # Coordinates centred on the cube's centre: the LP is the same, but the basis matrices are
    # far better conditioned (the all-ones row is then nearly orthogonal to the others), which
    # is what float32 accuracy hinges on for flat simplices.
    A = jnp.concatenate([pts.T - 0.5, jnp.ones((1, K + n + 1), dtype)], axis=0)
    # Lifting centred on the cube's centre: no reduced cost changes (the difference is affine)
    # but magnitudes, hence float32 rounding, stay small. The third level is a symbolic
    # perturbation of the lifting: it only decides exact (within tolerance) ties, so it never
    # moves a triangulation of sites in general position.
    u = sites - 0.5
    Q = jnp.asarray(_perturbation_matrix(n), dtype)
    if out_of_hull == "least-virtual":
        zeros = jnp.zeros((n + 1,), dtype)
        C = jnp.stack(
            [
                jnp.concatenate([jnp.zeros((K,), dtype), jnp.ones((n + 1,), dtype)]),
                jnp.concatenate([fsum(u * u, 1), zeros]),
                jnp.concatenate([fsum(vecmat(u, Q) * u, 1), zeros]),
            ]
        )
    else:
        # Virtual vertices lifted like sites: one Delaunay triangulation of all N points, whose
        # simplices near the hull's boundary may use a virtual vertex even inside the hull. There
        # is no virtual level (it would be all zero, its reduced costs exactly +0.0, and every
        # lexicographic test would pass over it), and the tie-break covers the vertices too.
        pu = pts - 0.5
        C = jnp.stack([fsum(pu * pu, 1), fsum(vecmat(pu, Q) * pu, 1)])
    same = jnp.all(sites[:, None, :] == sites[None, :, :], axis=-1) & active[:, None] & active[None, :]
    rep = jnp.argmax(same, axis=1).astype(jnp.int32)  # first identical active site
    count = jnp.sum(same, axis=1)
    share = jnp.where(active, 1.0 / jnp.maximum(count, 1), 0.0).astype(dtype)
    is_rep = active & (rep == jnp.arange(K))
    allowed = jnp.concatenate([is_rep, jnp.ones((n + 1,), bool)])
    return SiteSet(A=A, C=C, allowed=allowed, rep=rep, share=share)


def rhs(x: jax.Array) -> jax.Array:
    x = jnp.clip(x, 0.0, 1.0)  # the domain is the unit cube; sites live in it too
    return jnp.concatenate([x - 0.5, jnp.ones((1,), x.dtype)])
