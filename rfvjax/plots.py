"""Matplotlib figures shared by the CLI and the notebooks.

* :func:`plot_sites_2d`: the active sites of a 2-D rule base, their Delaunay triangulation and
  (optionally) their Voronoi cells clipped to the unit square.
* :func:`plot_membership_surface`: the membership of one rule over the unit square with the
  triangulation overlaid (Kavka, Schoenauer, Roggero, GECCO 2005, Fig. 3).
* :func:`plot_rollout`: output (and internal unit) time series of a rollout.

Every function takes NumPy or JAX arrays, draws with the object API (no global ``pyplot``
state is touched except to create a figure when no ``ax`` is given, never ``plt.show``) and
returns the :class:`matplotlib.figure.Figure`, so it works under the Agg backend: save with
``fig.savefig(path, dpi=120)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.tri import Triangulation

__all__ = ["plot_sites_2d", "plot_membership_surface", "plot_rollout"]

_EDGE = dict(color="0.25", lw=0.8, alpha=0.8)


def _active_sites(sites, active):
    """(K, 2) sites and (K,) mask as NumPy, and the original indices of the active ones."""
    sites = np.asarray(sites, dtype=float)
    if sites.ndim != 2 or sites.shape[1] != 2:
        raise ValueError(f"expected 2-D sites of shape (K, 2), got {sites.shape}")
    active = np.ones(len(sites), bool) if active is None else np.asarray(active, dtype=bool)
    if active.shape != (len(sites),):
        raise ValueError(f"active must have shape ({len(sites)},), got {active.shape}")
    idx = np.flatnonzero(active)
    return sites, idx


def _unique(pts):
    """Distinct points and, for each, one representative index into ``pts``."""
    _, first = np.unique(np.round(pts, 12), axis=0, return_index=True)
    first = np.sort(first)
    return pts[first], first


def _triangulation(pts, triangles=None):
    """Delaunay triangulation of ``pts`` (qhull), or None when the points span no triangle."""
    if len(pts) < 3:
        return None
    try:
        tri = Triangulation(pts[:, 0], pts[:, 1], triangles)
        return tri if len(tri.triangles) else None
    except (ValueError, RuntimeError):  # collinear or otherwise degenerate point sets
        return None


def _voronoi_edges(pts):
    """Segments of the Voronoi diagram of ``pts`` clipped to the unit square.

    Mirroring the points across the four sides makes every original cell bounded and exactly
    clipped by the square, so no ray handling is needed.
    """
    from scipy.spatial import Voronoi

    if len(pts) < 2:
        return []
    mirrored = [pts]
    for axis in (0, 1):
        for wall in (0.0, 1.0):
            m = pts.copy()
            m[:, axis] = 2.0 * wall - m[:, axis]
            mirrored.append(m)
    try:
        vor = Voronoi(np.concatenate(mirrored))
    except Exception:  # qhull errors on degenerate inputs: simply skip the cells
        return []
    n = len(pts)
    segs = []
    for (p, q), ridge in zip(vor.ridge_points, vor.ridge_vertices):
        if -1 in ridge or (p >= n and q >= n):
            continue
        a, b = vor.vertices[ridge]
        if np.all((a > -1e-9) & (a < 1 + 1e-9)) and np.all((b > -1e-9) & (b < 1 + 1e-9)):
            segs.append((a, b))
    return segs


def _frame(ax, title=None):
    ax.plot([0, 1, 1, 0, 0], [0, 0, 1, 1, 0], color="k", lw=1.0)
    ax.set_xlim(-0.05, 1.05)
    ax.set_ylim(-0.05, 1.05)
    ax.set_aspect("equal")
    ax.set_xlabel("$I_1$")
    ax.set_ylabel("$I_2$")
    if title:
        ax.set_title(title)


def _new_ax(ax, **kw):
    if ax is None:
        fig, ax = plt.subplots(**kw)
        return fig, ax
    return ax.figure, ax


def plot_sites_2d(sites, active=None, ax=None, labels=True, voronoi=True, title=None):
    """Active sites of a 2-D rule base with their Delaunay triangulation.

    Args:
      sites: (K, 2) site coordinates in the unit square (e.g. ``ctrl.sites``).
      active: (K,) bool mask (default: all active). Inactive sites are not drawn.
      ax: axes to draw into; a new figure is made when None.
      labels: annotate each site with its rule index k (its row in ``sites``).
      voronoi: also draw the Voronoi cells, clipped to the unit square (dashed).
      title: optional axes title.

    Returns:
      The Figure.
    """
    sites, idx = _active_sites(sites, active)
    fig, ax = _new_ax(ax, figsize=(4.8, 4.8))
    pts, _ = _unique(sites[idx])
    if voronoi:
        for a, b in _voronoi_edges(pts):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:blue", lw=0.8, ls="--", alpha=0.6)
    tri = _triangulation(pts)
    if tri is not None:
        ax.triplot(tri, **_EDGE)
    elif len(pts) >= 2:  # collinear sites: the "triangulation" is a chain of segments
        ax.plot(*pts[np.lexsort(pts.T[::-1])].T, **_EDGE)
    ax.scatter(sites[idx, 0], sites[idx, 1], s=30, color="tab:red", zorder=3, label="sites")
    if labels:
        for k in idx:
            ax.annotate(str(k), sites[k], xytext=(4, 4), textcoords="offset points", fontsize=9)
    _frame(ax, title if title is not None else f"{len(idx)} active sites")
    return fig


_JIT = []


def _membership():
    """``jax.jit(membership)``, made once: repeated plots of one shape compile once (JAX's
    compilation cache is shared with any other ``jax.jit(membership)`` of the same shapes)."""
    if not _JIT:
        import jax

        from rfvjax.delaunay import membership

        _JIT.append(jax.jit(membership))
    return _JIT[0]


def _model_triangles(mu, idx_of, tol=1e-6):
    """Simplices the membership actually uses: index triples of the grid points' supports."""
    support = mu > tol
    rows = support[support.sum(axis=1) == 3]
    if not len(rows):
        return np.zeros((0, 3), int)
    tris = np.unique(np.nonzero(rows)[1].reshape(-1, 3), axis=0)  # sorted rule indices
    return idx_of[tris]


def plot_membership_surface(sites, active, k, resolution=101, ax=None, cmap="viridis", title=None):
    """Membership of rule ``k`` over the unit square, triangulation overlaid (paper Fig. 3).

    The memberships come from one batched :func:`rfvjax.delaunay.membership` call on a
    ``resolution x resolution`` grid. The overlaid triangulation is qhull's Delaunay
    triangulation of the active sites unless the model's own (tie-broken, see
    :mod:`rfvjax.delaunay`) triangulation differs from it on the grid, as it may for
    co-circular sites: then the simplices the grid queries actually used are drawn.

    Args:
      sites: (K, 2) sites in the unit square.
      active: (K,) bool mask.
      k: rule index (a row of ``sites``).
      resolution: grid points per axis.
      ax: axes to draw into; a new figure is made when None.

    Returns:
      The Figure.
    """
    sites_np, idx = _active_sites(sites, active)
    K = len(sites_np)
    if not 0 <= k < K:
        raise ValueError(f"rule index k={k} out of range for {K} sites")
    if not np.all(np.isfinite(sites_np)) or np.any((sites_np < 0) | (sites_np > 1)):
        raise ValueError("sites must be finite and lie in the unit square")  # jit skips this check
    g = np.linspace(0.0, 1.0, int(resolution))
    X, Y = np.meshgrid(g, g)  # rows: I_2, columns: I_1
    grid = np.stack([X, Y], axis=-1)
    mask = np.zeros(K, bool)
    mask[idx] = True
    dtype = np.asarray(sites).dtype if np.issubdtype(np.asarray(sites).dtype, np.floating) else np.float32
    mu = np.asarray(_membership()(np.asarray(sites, dtype), mask, grid.astype(dtype)))  # (R, R, K)
    fig, ax = _new_ax(ax, figsize=(5.4, 4.6))
    im = ax.imshow(mu[..., k], origin="lower", extent=(0, 1, 0, 1), vmin=0.0, vmax=1.0, cmap=cmap,
                   interpolation="bilinear")
    fig.colorbar(im, ax=ax, label=f"$\\mu_{{{k}}}(I)$")
    ax.contour(X, Y, mu[..., k], levels=[0.25, 0.5, 0.75], colors="w", linewidths=0.6,
               linestyles=":", alpha=0.8)

    pts = sites_np[idx]
    upts, rep = _unique(pts)  # duplicate sites share one vertex (and split its weight)
    tri = _triangulation(upts)
    model = _model_triangles(mu.reshape(-1, K)[:, idx[rep]], np.arange(len(rep)))
    if len(model):
        qhull = set() if tri is None else {tuple(sorted(t)) for t in tri.triangles}
        if not {tuple(t) for t in model} <= qhull:
            tri = _triangulation(upts, model)
    if tri is not None:
        ax.triplot(tri, color="w", lw=1.0)
    elif len(upts) >= 2:
        ax.plot(*upts[np.lexsort(upts.T[::-1])].T, color="w", lw=1.0)
    ax.scatter(pts[:, 0], pts[:, 1], s=18, color="w", edgecolors="k", zorder=3)
    if mask[k]:
        ax.scatter([sites_np[k, 0]], [sites_np[k, 1]], s=60, color="tab:red", edgecolors="k", zorder=4)
    _frame(ax, title if title is not None else f"membership of rule {k}")
    return fig


def _as_2d(a, name):
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name} must have shape (T,) or (T, d), got {a.shape}")
    return a


def plot_rollout(ys, hs=None, ref=None, ax=None, labels: Sequence[str] | None = None, t=None, title=None,
                 ref_label="reference"):
    """Time series of a rollout: outputs, optional reference, internal units on a second axes.

    Args:
      ys: (T, m) or (T,) outputs (``rollout``'s first result).
      hs: optional (T, r) internal values (its second result). Drawn on a second panel below
        when the function makes the figure, on a twin y-axis when ``ax`` is given.
      ref: optional (T,) or (T, m) reference / target curve(s), drawn dashed.
      ax: axes for the outputs; a new figure is made when None.
      labels: names for the m outputs, optionally followed by r names for the internal units
        (defaults ``y1..ym``, ``h1..hr``).
      t: optional (T,) time values (default: step index).
      title: optional title of the outputs' axes.
      ref_label: legend entry of the reference curve(s).

    Returns:
      The Figure.
    """
    ys = _as_2d(ys, "ys")
    T, m = ys.shape
    hs = None if hs is None else _as_2d(hs, "hs")
    r = 0 if hs is None else hs.shape[1]
    if hs is not None and len(hs) != T:
        raise ValueError(f"hs has {len(hs)} steps, ys has {T}")
    names = list(labels) if labels is not None else []
    names += [f"y{i + 1}" for i in range(len(names), m)]
    names += [f"h{i + 1}" for i in range(len(names) - m, r)]
    xlabel = "step" if t is None else "t"
    t = np.arange(T) if t is None else np.asarray(t)

    if ax is None:
        twin = False
        if hs is not None:
            fig, (ax, hax) = plt.subplots(2, 1, sharex=True, figsize=(7, 4.8), height_ratios=(3, 2),
                                         layout="constrained")
        else:
            fig, ax = plt.subplots(figsize=(7, 3.2), layout="constrained")
            hax = None
    else:
        fig = ax.figure
        twin = hs is not None
        hax = ax.twinx() if twin else None

    for i in range(m):
        ax.plot(t, ys[:, i], lw=1.5, label=names[i], color=f"C{i}")
    if ref is not None:
        ref = _as_2d(ref, "ref")
        single = ref.shape[1] == 1
        for i in range(ref.shape[1]):
            ax.plot(t, ref[:, i], ls="--", lw=1.2, color="k" if single else f"C{i}",
                    label=ref_label if single else f"{ref_label} {names[i] if i < m else i + 1}")
    ax.set_ylabel("output")
    ax.grid(alpha=0.3)
    if hax is not None:
        for j in range(r):
            hax.plot(t, hs[:, j], lw=1.2, ls="-." if twin else "-", color=f"C{m + j}", label=names[m + j])
        hax.set_ylabel("internal")
    if twin:  # one legend for both y-axes
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = hax.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, loc="best", fontsize=8)
    else:
        ax.legend(loc="best", fontsize=8)
        if hax is not None:
            hax.grid(alpha=0.3)
            hax.legend(loc="best", fontsize=8)
    (hax if hax is not None and not twin else ax).set_xlabel(xlabel)
    if title:
        ax.set_title(title)
    return fig
