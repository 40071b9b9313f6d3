"""The public entry points: checked, jitted memberships of query batches and trajectories."""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.delaunay.anchors import Anchors, build_anchors, solve_chunk
from rfvjax.delaunay.compaction import redo_flagged
from rfvjax.delaunay.lp import DEFAULT_OUT_OF_HULL, Info, SiteSet, build, check_out_of_hull
from rfvjax.delaunay.readout import basis_memberships, refined_xB
from rfvjax.delaunay.simplex import solve_primal
from rfvjax.delaunay.tracking import track
from rfvjax.delaunay.triangulation import Triangulation, default_capacity, discover, locate
from rfvjax.ordered import first, fsum, twice

__all__ = ["Prepared", "membership", "membership_info", "membership_trajectory", "outside_hull", "prepare", "query",
           "query_info"]


class Prepared(NamedTuple):
    """A rule base's sites made ready for many queries: :func:`prepare` once, then :func:`query`.

    What :func:`membership` builds on every call (the LP's data and one solved anchor query per
    site, the warm starts of cold queries), kept. A pytree of arrays: it passes through
    ``jax.jit`` and ``jax.vmap`` (a population of rule bases prepared at once).

    With ``tri`` (:func:`prepare`'s default) queries walk the cached triangulation
    (:mod:`~rfvjax.delaunay.triangulation`) and only queries whose walk fails go to the LP;
    without it (``capacity=0``, and inside :func:`membership`) every query is an LP solve.
    """

    ss: SiteSet
    anchors: Anchors
    tri: Triangulation | None = None

def membership_info(sites, active, x, *, chunk: int = 1024, out_of_hull: str = DEFAULT_OUT_OF_HULL):
    """Like :func:`membership`, also returning :class:`Info` (convergence flag, pivot counts)."""
    if not isinstance(chunk, (int, np.integer)) or chunk < 2:
        raise ValueError(f"chunk must be an int >= 2, got {chunk!r}")
    check_out_of_hull(out_of_hull)
    sites, active, x = _check(sites, active, x)
    return _membership_info(sites, active, x, chunk, out_of_hull)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _membership_info(sites, active, x, chunk, out_of_hull, outside=False):
    # Jitted here so that eager callers compile once per shape; inside a caller's jit it inlines.
    # ``outside`` reads the virtual weight off the optimal basis instead of the memberships.
    return _solve_queries(_prepare(sites, active, out_of_hull), x, chunk, outside)


def _prepare(sites, active, out_of_hull) -> Prepared:
    ss = build(sites, active, out_of_hull)
    return Prepared(ss, build_anchors(ss, sites, active))


class _Found(NamedTuple):
    """What the search for queries' optimal bases returns: enough to read memberships off."""

    basis: jax.Array  # (Q, n+1) int32
    Binv: jax.Array  # (Q, n+1, n+1)
    converged: jax.Array  # (Q,) bool
    pivots: jax.Array  # (Q,) int32


def _search_impl(prepared: Prepared, flat, chunk) -> _Found:
    """Optimal bases of queries ``flat`` (Q, n): walks (or LP solves, without a triangulation)
    ``chunk`` at a time (``lax.map``), then LP solves of the walks that failed."""
    ss, anchors, tri = prepared
    Q, n = flat.shape

    def lp(qs):
        st = solve_chunk(ss, anchors, qs)
        return _Found(st.basis, st.Binv, st.converged, st.pivots)

    def chunked(fn, qs):
        # fn over (Q', n) queries, ``chunk`` at a time: bounded memory for any batch.
        if qs.shape[0] <= chunk:
            return fn(qs)
        pad = (-qs.shape[0]) % chunk
        padded = jnp.concatenate([qs, jnp.broadcast_to(qs[-1:], (pad, n))]) if pad else qs
        out = jax.lax.map(fn, padded.reshape((-1, chunk, n)))
        return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[: qs.shape[0]], out)

    def walk(qs):
        return _Found(*locate(ss, tri, qs))

    def search(qs):
        if tri is None:
            return chunked(lp, qs)
        walked = chunked(walk, qs)
        # Queries whose walk failed (it ended in a cell whose exact prices fail the dual test,
        # or past its cap; every one on an incomplete triangulation) are solved by the LP, and
        # only they take its result: a query's answer does not depend on its batch. The failed
        # queries of the whole batch are gathered into one LP batch of 16 lanes where that holds
        # them, else into rounds of min(B, chunk) lanes (so 16 to 17 failures is a step from 16
        # LP lanes to chunk). Why: walks fail rarely but in most chunks (8 of 10,000 in-hull
        # queries, in 7 of 10 chunks, K = 32, n = 6), and each chunk solved an LP batch of
        # chunk/16 lanes. Two LP sizes, as before: a third (128) cost ~9 s of compile.
        B = qs.shape[0]
        last = min(B, chunk)
        small = [16] if 16 < last else []  # the one LP batch size below the rounds'

        def redo(M):
            # The LP's answer where the walk failed; lanes pulled in to fill a batch keep theirs.
            return lambda t: redo_flagged(t[:2], t[2], M, lambda u: (lp(u[1]), u[1]))

        failed = ~walked.converged  # the walk's flag: found
        bounds = jnp.asarray([0] + small, jnp.int32)
        j = jnp.searchsorted(bounds, jnp.sum(failed, dtype=jnp.int32))  # 0: none failed
        return jax.lax.switch(j, [lambda t: t[:2]] + [redo(M) for M in small] + [redo(last)], (walked, qs, failed))[0]

    if Q == 1:
        # A batch of one is squeezed away and compiled with other fusions (fused multiply-adds
        # round differently): a lone query is solved as two, so that it gets the bits it gets
        # in any batch.
        return first(search(twice(flat)))
    return search(flat)


@functools.cache
def _searcher(chunk: int):
    """:func:`_search_impl` for one chunk size, with a vmap rule of its own.

    Why: ``jax.vmap`` over single queries (what a JAX user writes first) would otherwise batch
    the solver's loops and branches lane by lane: every branch taken by every lane (a ``cond``
    under vmap runs both sides) and every loop run until the batch's slowest lane is done,
    5-10x slower than one batched call. The rule folds the vmapped axis into the query axis
    instead, so a vmapped call is the batched algorithm, bit for bit (a query's bits do not
    depend on its batch). A batch of rule bases (``prepared`` batched) is vmapped plainly.
    The search has no gradient (its outputs are a basis and a held-fixed inverse), so its
    inputs are cut from autodiff by the caller: ``custom_vmap`` has no reverse mode, and the
    memberships' gradients come from the readout outside it.
    """

    @jax.custom_batching.custom_vmap
    def search(prepared, flat):
        return _search_impl(prepared, flat, chunk)

    @search.def_vmap
    def rule(axis_size, in_batched, prepared, flat):
        prepared_batched, flat_batched = in_batched
        out_batched = _Found(True, True, True, True)
        if not any(jax.tree.leaves(prepared_batched)):
            B, Q, n = flat.shape  # only the queries are batched
            found = search(prepared, flat.reshape(B * Q, n))
            return jax.tree.map(lambda a: a.reshape((B, Q) + a.shape[1:]), found), out_batched
        axes = (jax.tree.map(lambda b: 0 if b else None, prepared_batched), 0 if flat_batched else None)
        return jax.vmap(lambda p, x: _search_impl(p, x, chunk), in_axes=axes)(prepared, flat), out_batched

    return search


def _solve_queries(prepared: Prepared, x, chunk, outside=False):
    ss = prepared.ss
    n = ss.A.shape[0] - 1
    batch = x.shape[:-1]
    flat = x.reshape((-1, n))
    found = _searcher(chunk)(jax.lax.stop_gradient(prepared), jax.lax.stop_gradient(flat))
    read = jax.vmap(lambda b, Bi, q: (_virtual_weight if outside else basis_memberships)(ss, b, Bi, q))
    if flat.shape[0] == 1:
        mu = first(read(*twice((found.basis, found.Binv, flat))))  # a lone lane run as two, as above
    else:
        mu = read(found.basis, found.Binv, flat)
    return mu.reshape(batch + mu.shape[1:]), Info(found.converged.reshape(batch), found.pivots.reshape(batch))


def _virtual_weight(ss, basis, Binv, x):
    K = ss.rep.shape[0]
    return fsum(jnp.where(basis >= K, jnp.maximum(refined_xB(ss, basis, Binv, x), 0.0), 0.0))


def outside_hull(sites, active, x, *, chunk: int = 1024):
    """How far queries ``x`` (..., n) lie outside the convex hull of the active sites: the least
    total weight that a convex combination of the sites and the bounding simplex's vertices must
    put on those vertices. Exactly 0 inside the hull (up to rounding, ~1e-6 in float32), growing
    towards 1 far from it; the same for every out-of-hull rule, since it is the hull's geometry.
    Returns (...,) floats. Where it is positive, memberships come from the out-of-hull rule
    alone: the fraction of a controller's steps with ``outside_hull > 1e-5`` says how much of
    its behaviour that rule decides."""
    if not isinstance(chunk, (int, np.integer)) or chunk < 2:
        raise ValueError(f"chunk must be an int >= 2, got {chunk!r}")
    sites, active, x = _check(sites, active, x)
    return _membership_info(sites, active, x, chunk, "least-virtual", True)[0]


def membership(sites, active, x, *, chunk: int = 1024, out_of_hull: str = DEFAULT_OUT_OF_HULL):
    """Memberships of queries ``x`` in the rules whose sites are ``sites``.

    Args:
      sites: (K, n) site coordinates in the unit cube ``[0, 1]^n``. K is a capacity.
      active: (K,) bool mask; inactive sites get membership exactly 0.
      x: (..., n) queries. Coordinates are clipped to the unit cube first.
      chunk: queries solved together per step of ``lax.map`` for large batches.
      out_of_hull: how memberships extend beyond the active sites' convex hull, one of
        ``"large-simplex"`` (the default) and ``"least-virtual"`` (see below).

    Returns:
      (..., K) memberships: non-negative, summing to 1, 1 at a site's own position.
      With ``"least-virtual"``, inside the convex hull of the active sites they are the
      barycentric coordinates in the Delaunay simplex containing the query (ties on
      co-spherical sites are split as the module docstring says). Outside the hull the query
      is written with the least possible weight on the bounding simplex's virtual vertices,
      and the real-site part of that combination is renormalised to sum to 1: a continuous
      extension that reduces to the hull's own memberships on its boundary.
      With ``"large-simplex"`` (the paper's "very large triangle"), the sites are triangulated
      together with the bounding simplex's vertices, which carry no rule, and the real-site
      weights of the simplex containing the query are renormalised; near the hull's boundary
      this triangulation differs from the sites' own, inside the hull too.

    Example:
      >>> import jax.numpy as jnp
      >>> sites = jnp.array([[0., 0.], [1., 0.], [0., 1.], [1., 1.]])
      >>> mu = membership(sites, jnp.ones(4, bool), jnp.array([0.25, 0.25]))
      >>> float(mu.sum())
      1.0
    """
    return membership_info(sites, active, x, chunk=chunk, out_of_hull=out_of_hull)[0]


def prepare(sites, active, *, out_of_hull: str = DEFAULT_OUT_OF_HULL, capacity: int | None = None) -> Prepared:
    """Makes a rule base's sites ready for many :func:`query` calls (checked like
    :func:`membership`'s): the LP's data, the solved anchors (near each site and the cube's corners), and the whole
    triangulation with each cell's neighbours (:mod:`~rfvjax.delaunay.triangulation`), which a
    query then walks instead of pricing every site at every pivot.

    ``query(prepare(...), x)`` gives :func:`membership`'s simplex for every query, and its
    memberships to rounding (each cell's inverse is computed fresh, where the LP's comes from
    its pivots; ~1e-6 in float32). ``capacity`` bounds the cells kept (default
    :func:`~rfvjax.delaunay.triangulation.default_capacity`, twice those of random sites); a
    triangulation that does not fit is dropped with a warning and queries use the LP.
    ``capacity=0`` keeps no triangulation: then ``query`` gives :func:`membership`'s
    memberships bit for bit.

    Example:
      >>> import jax.numpy as jnp
      >>> rb = prepare(jnp.array([[0., 0.], [1., 0.], [0., 1.], [1., 1.]]), jnp.ones(4, bool))
      >>> [round(float(v), 2) for v in query(rb, jnp.array([0.25, 0.25]))]
      [0.5, 0.25, 0.25, 0.0]
    """
    check_out_of_hull(out_of_hull)
    sites, active, _ = _check(sites, active, None)
    K, n = sites.shape
    if capacity is None:
        capacity = default_capacity(K, n)
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 0:
        raise ValueError(f"capacity must be an int >= 0 (0: no triangulation), got {capacity!r}")
    prepared = _prepare_jit(sites, active, out_of_hull, int(capacity))
    if prepared.tri is not None and not isinstance(prepared.tri.complete, jax.core.Tracer):
        if not bool(prepared.tri.complete):
            warnings.warn(f"the triangulation of these {K} sites in {n}-D does not fit capacity={capacity} "
                          f"(or met a hash collision): queries use the LP solver (slower, same simplices); "
                          f"pass a larger capacity to prepare", RuntimeWarning, stacklevel=2)
            prepared = prepared._replace(tri=None)
    return prepared


@functools.partial(jax.jit, static_argnums=(2, 3))
def _prepare_jit(sites, active, out_of_hull, capacity):
    prepared = _prepare(sites, active, out_of_hull)
    return prepared._replace(tri=discover(prepared.ss, capacity)) if capacity else prepared


def query_info(prepared: Prepared, x, *, chunk: int = 1024):
    """Like :func:`query`, also returning :class:`Info` (convergence flag, pivot counts)."""
    return _query_info(prepared, _query_args(prepared, x, chunk), chunk)


def _query_args(prepared, x, chunk):
    if not isinstance(prepared, Prepared):
        raise TypeError(f"prepared must come from rfvjax.delaunay.prepare, got {type(prepared).__name__}")
    if not isinstance(chunk, (int, np.integer)) or chunk < 2:
        raise ValueError(f"chunk must be an int >= 2, got {chunk!r}")
    if prepared.ss.A.ndim != 2:
        raise ValueError("prepared holds a batch of rule bases: query them under jax.vmap")
    x, values = _queries(x, prepared.ss.A.shape[0] - 1, prepared.ss.A.dtype, "the prepared sites")
    _finite("x", values)
    return x


@functools.partial(jax.jit, static_argnums=2)
def _query_info(prepared, x, chunk):
    return _solve_queries(prepared, x, chunk)


@functools.partial(jax.jit, static_argnums=2)
def _query(prepared, x, chunk):
    # A program of its own without the Info outputs: an eager query that returned them ran
    # 1.6x slower (12.5 ms against 7.7 ms for 10,000 walks, K = 32, n = 6), the same bits.
    # Inside a caller's jit either inlines and the unused outputs are dropped anyway.
    return _solve_queries(prepared, x, chunk)[0]


def query(prepared: Prepared, x, *, chunk: int = 1024):
    """Memberships (..., K) of queries ``x`` (..., n) in a rule base made ready by
    :func:`prepare`: :func:`membership`'s simplices, found by walking the prepared
    triangulation, without rebuilding per call. :class:`Info`'s ``pivots`` then counts the
    walk's steps (the LP's pivots for a query the walk could not place)."""
    return _query(prepared, _query_args(prepared, x, chunk), chunk)


def _check(sites, active, x):
    """Shape, dtype and finiteness checks at the public API (value checks outside jit only);
    ``x`` None checks the sites alone (:func:`prepare`)."""
    # Values are checked only for concrete inputs, decided before any jnp call: inside a trace
    # even jnp ops on constants give tracers.
    site_values = None if isinstance(sites, jax.core.Tracer) else np.asarray(sites, np.float64)
    sites = jnp.asarray(sites)
    if not jnp.issubdtype(sites.dtype, jnp.floating):
        sites = sites.astype(jnp.result_type(float))
    active = jnp.asarray(active)
    if sites.ndim != 2:
        raise ValueError(f"sites must have shape (K, n), got {sites.shape}")
    K, n = sites.shape
    if n < 1 or K < 1:
        raise ValueError(f"sites must have shape (K, n) with K, n >= 1, got {sites.shape}")
    if active.shape != (K,):
        raise ValueError(f"active must have shape ({K},) to match sites {sites.shape}, got {active.shape}")
    x, x_values = (None, None) if x is None else _queries(x, n, sites.dtype, f"sites {sites.shape}")
    _finite("sites", site_values)
    _finite("x", x_values)
    if site_values is not None and np.any((site_values < 0) | (site_values > 1)):
        raise ValueError("sites must lie in the unit cube [0, 1]^n (normalise inputs first)")
    return sites, active.astype(bool), x


def _queries(x, n, dtype, against):
    """Queries as a (..., n) array of ``dtype``, and their values as float64 NumPy when they
    are concrete (None inside a trace), for :func:`_finite`."""
    values = None if isinstance(x, jax.core.Tracer) else np.asarray(x, np.float64)
    x = jnp.asarray(x, dtype)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"x must have shape (..., {n}) to match {against}, got {x.shape}")
    return x, values


def _finite(name, values):
    if values is not None and not np.all(np.isfinite(values)):
        raise ValueError(f"{name} contains NaN or inf")


def membership_trajectory(sites, active, xs, *, block: int = 32, out_of_hull: str = DEFAULT_OUT_OF_HULL):
    """Memberships (T, K) along a trajectory xs (T, n), warm-started step to step.

    Gives the same memberships as :func:`membership` on each query, faster on smooth
    trajectories. Returns (mu, Info).
    """
    check_out_of_hull(out_of_hull)
    sites, active, xs = _check(sites, active, xs)
    if xs.ndim != 2:
        raise ValueError(f"xs must have shape (T, n), got {xs.shape}")
    return _membership_trajectory(sites, active, xs, block, out_of_hull)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _membership_trajectory(sites, active, xs, block, out_of_hull):
    ss = build(sites, active, out_of_hull)
    mu, _, info = track(ss, solve_primal(ss, xs[0]), xs, block)
    return mu, info
