"""Delaunay-simplex membership of the Recurrent Fuzzy Voronoi model, in jitted JAX.

Kavka, Schoenauer and Roggero, "Evolution of Voronoi based Fuzzy Recurrent Controllers",
GECCO 2005, eq. 7 and Fig. 3: the membership of input ``x`` in rule ``k`` is the barycentric
coordinate of ``x`` with respect to site ``P_k`` in the Delaunay simplex that contains ``x``,
and 0 when ``P_k`` is not a vertex of that simplex.

How it is computed. The Delaunay simplex containing ``x`` is the optimal basis of the linear
programme (paraboloid lifting)

    min  sum_i lam_i c(p_i)   s.t.  sum_i lam_i p_i = x,  sum_i lam_i = 1,  lam >= 0,

with ``c(p) = |p|^2`` and the optimal ``lam`` are the barycentric coordinates. We solve it with
a small revised simplex method on a fixed-capacity tableau, so shapes never depend on how many
sites are active:

* ``n + 1`` *virtual vertices* of a bounding simplex around the unit cube make the problem
  feasible for every query in the cube. A lexicographic cost first minimises the total weight on
  virtual vertices and only then the lifted cost, so inside the convex hull of the real sites the
  answer is exactly their Delaunay triangulation, whatever the size of the bounding simplex.
* Outside the hull some weight stays on virtual vertices; we renormalise the real-site weights.
  The result is continuous, non-negative and sums to 1 over the real sites (see
  :func:`membership`).
* **The out-of-hull rule** is a choice (:data:`OUT_OF_HULL`, a :class:`rfvjax.controller.ControllerSpec` field
  stored in rule files). The paper says only that "a very large triangle containing all points
  in the domain is defined in such a way that there are no open Voronoi regions".
  ``"least-virtual"`` (above) keeps the sites' own triangulation inside the hull,
  so scipy's ``Delaunay(sites)`` is its oracle there. ``"large-simplex"`` (the default) is that
  sentence taken literally: the sites are triangulated *together with* the bounding simplex's n + 1 vertices
  (lifted like sites: no first cost level), which carry no rule, and the real-site weights are
  renormalised. Its oracle is scipy's ``Delaunay`` of the sites plus those vertices
  (:func:`rfvjax.testing.scipy_large_simplex_membership`), on the whole cube; the sites' own
  Delaunay triangulation no longer applies near the hull's boundary, inside it too, because a
  flat boundary simplex whose circumsphere holds a bounding vertex is replaced. Both rules are
  continuous partitions of unity that give 1 at a site and 0 at the other sites. The default was
  chosen by measurement (``benchmarks/out_of_hull_study.py``): on reduced protocols it gave
  better plant controllers (mean RMS 0.091 against 0.133 over 10 runs, Mann-Whitney p = 0.03)
  and better plain Khepera controllers (best 0.40 against 0.29 over 2 runs), and the same
  Table 3 behaviour.
* Degenerate site sets are normal here (a-priori rules on unit-cube corners are co-spherical), so
  the lifting gets a *symbolic* perturbation: a third cost level ``q(p) = p^T Q p`` with a fixed
  generic ``Q``, consulted only where the lifted costs tie within tolerance. It depends only on a
  site's coordinates, so every query sees one consistent triangulation: memberships stay
  continuous and padded and compacted site sets give identical results, while sites in general
  position keep exactly their Delaunay triangulation. **A stated tie-break:** the a-priori
  Khepera rules (paper Table 3) put four sites on the corners of a square in (G, y1); of its two
  Delaunay triangulations this perturbation picks the diagonal from (G, y1) = (1, 0) to
  (0, 1), for both out-of-hull rules, which makes the flag latch y1' = min(1, y1 + G) as the
  paper's text describes (the other diagonal gives max(G, y1)). The tests pin it
  (``test_table3_flag_latch_is_the_stated_tie_break``); a solver change must keep it. Dantzig pricing
  switches to Bland's rule after two non-improving pivots to rule out cycling. Duplicate sites
  are solved once and share their weight equally.
* Only the right-hand side depends on ``x``, so an optimal basis for one query is dual feasible
  for every query of the same site set. Batched cold queries start a dual simplex from the basis
  of an *anchor* (solved queries near each site and at the cube's corners: the site anchor
  whose basis is the least infeasible at the query, or the corner anchor of its orthant if
  that one is less so), pivoting cheaply on a tableau and then re-pricing the
  final basis exactly to verify it (:func:`solve_from_anchors`); rollouts start from the
  previous step's basis (:func:`solve_dual`), which typically needs no pivot at all. A solve
  is *converged* only when its basis is both primal and dual feasible: the dual simplex keeps
  dual feasibility only up to its tolerances, and a lane that lost it is solved cold instead.

* **Prepared queries walk a cached triangulation.** The optimal bases over all queries are the
  cells of one regular triangulation, and a dual pivot is a step into the cell across a facet.
  :func:`prepare` discovers every cell once, breadth first by those pivots, and keeps each
  cell's basis, fresh inverse, dual-feasibility test and neighbours in fixed-capacity tables
  (:mod:`~rfvjax.delaunay.triangulation`); :func:`query` then walks from the cell of the
  query's grid box, stepping across the facet of the most negative weight (the dual simplex's
  own row choice), ~0.1-1.7 steps a query instead of ~1.4-4.6 LP pivots that price every site.
  A walk is accepted by the LP's own tests (primal feasible, exact prices dual feasible), so it
  ends in the LP's simplex; weights come from the cell's fresh inverse, equal to the LP path's
  to rounding (~1e-6), not bit for bit. Queries whose walk fails, and every query of a
  triangulation that outgrew its capacity, are LP solves. :func:`membership` and the closed
  loops do not use it: their numbers are unchanged.

* A query's result does not depend on the batch it is solved in, bit for bit: sums and small
  products add in a fixed order (:mod:`rfvjax.ordered`), a lone query is solved as two, and the
  compacted batch solvers resume a lane's pivots exactly, so every lane follows the pivot path
  it would follow alone.

* ``jax.vmap`` over single queries is the batched search: the search has a vmap rule
  (``jax.custom_batching.custom_vmap``) that folds the vmapped axis into its query axis, so
  the solver's loops and branches are not batched lane by lane (that ran 5-10x slower). The
  rule sits around the search only, which has no gradient; memberships stay differentiable
  through the readout. ``jax.vmap`` over trajectories (:func:`membership_trajectory`) has a
  rule of its own too: every lane goes through its blocks at its own pace instead of each
  block waiting for the lane with the most basis changes, with each lane's lone bits.

Everything here is pure and traceable; jit and vmap are the caller's.

Modules, one concept each: :mod:`~rfvjax.delaunay.lp` (the programme and its types),
:mod:`~rfvjax.delaunay.basis` (inverses, pivots, pricing tests), :mod:`~rfvjax.delaunay.simplex`
(primal, dual and batched dual solvers), :mod:`~rfvjax.delaunay.compaction` (lane compaction
under vmap), :mod:`~rfvjax.delaunay.anchors` (cold queries), :mod:`~rfvjax.delaunay.readout`
(memberships from a basis), :mod:`~rfvjax.delaunay.tracking` (trajectories) and
:mod:`~rfvjax.delaunay.api` (the checked public calls).
"""

from rfvjax.delaunay.anchors import Anchors, build_anchors, solve_from_anchors
from rfvjax.delaunay.api import (Prepared, membership, membership_info, membership_trajectory, outside_hull, prepare,
                                query, query_info)
from rfvjax.delaunay.basis import refactor
from rfvjax.delaunay.lp import (DEFAULT_OUT_OF_HULL, LEGACY_OUT_OF_HULL, OUT_OF_HULL, Info, LPState, SiteSet, build,
                               check_out_of_hull)
from rfvjax.delaunay.readout import basic_weights, grouped, weights
from rfvjax.delaunay.simplex import recover, recover_batch, solve_dual, solve_dual_batch, solve_primal
from rfvjax.delaunay.tracking import track
from rfvjax.delaunay.triangulation import Triangulation

__all__ = [
    "OUT_OF_HULL",
    "DEFAULT_OUT_OF_HULL",
    "LEGACY_OUT_OF_HULL",
    "check_out_of_hull",
    "SiteSet",
    "LPState",
    "Anchors",
    "Info",
    "build",
    "build_anchors",
    "solve_primal",
    "solve_dual",
    "solve_from_anchors",
    "refactor",
    "weights",
    "basic_weights",
    "grouped",
    "solve_dual_batch",
    "recover",
    "recover_batch",
    "membership",
    "membership_info",
    "Prepared",
    "prepare",
    "query",
    "query_info",
    "membership_trajectory",
    "outside_hull",
    "track",
    "Triangulation",
]
