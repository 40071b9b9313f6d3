"""Geometry of a scenario's arena: distances to walls and the geodesic distance to the target.

The geodesic distance (for the fitness's ``d(t)``) is computed on a ``RASTER`` grid of the free
space with :func:`scipy.sparse.csgraph.dijkstra` (:func:`geodesic_field`, cached per scenario
as :attr:`Scenario.distance_field <rfvjax.tasks.khepera.scenario.Scenario.distance_field>`) and
read back between cells by :func:`bilinear`, in NumPy (:func:`geodesic`) or in JAX (``sim``).

Functions here take any object with a scenario's attributes (``bounds``, ``walls``,
``wall_thickness``, ``start``, ``target``); they do not import :mod:`.scenario`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RASTER", "segment_distance", "geodesic_field", "geodesic", "bilinear"]

RASTER = 0.01  # resolution of the geodesic distance field, metres


def segment_distance(p: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance from points p (..., 2) to wall centre lines (W, 4): (..., W)."""
    a, b = walls[:, :2], walls[:, 2:]
    ab = b - a
    t = np.einsum("...wk,wk->...w", p[..., None, :] - a, ab) / np.maximum(np.einsum("wk,wk->w", ab, ab), 1e-30)
    q = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(p[..., None, :] - q, axis=-1)


def geodesic_field(sc, fill_unreached: bool = True):
    """(origin (2,), field (H, W), max distance, start reached): the geodesic distance to the
    target of scenario ``sc`` on a RASTER grid, and whether the start connects to the target.
    Free space that does not connect to the target reads the max distance, or ``inf`` with
    ``fill_unreached=False`` (to tell the maze from what lies outside it)."""
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    lo_x, lo_y, hi_x, hi_y = sc.bounds
    nx, ny = int(math.ceil((hi_x - lo_x) / RASTER)) + 1, int(math.ceil((hi_y - lo_y) / RASTER)) + 1
    origin = np.array([lo_x, lo_y])
    xy = origin + RASTER * np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy"), -1)  # (ny, nx, 2)
    # A cell is free when a point robot there is clear of every wall by a little more than half a
    # raster cell, so that free cells on both sides of a wall never touch.
    free = (segment_distance(xy, sc.walls) - sc.wall_thickness / 2).min(-1) > 0.75 * RASTER
    idx = -np.ones(free.shape, np.int64)
    idx[free] = np.arange(free.sum())
    rows, cols, w = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # Cell (y, x) links to (y + dy, x + dx): slice both so that they line up.
        ya, xa = slice(0, ny - dy), slice(max(0, -dx), nx - max(0, dx))
        yb, xb = slice(dy, ny), slice(max(0, dx), nx - max(0, -dx))
        a, b = idx[ya, xa], idx[yb, xb]
        ok = (a >= 0) & (b >= 0)
        rows.append(a[ok]), cols.append(b[ok]), w.append(np.full(ok.sum(), RASTER * math.hypot(dx, dy)))
    n = int(free.sum())
    g = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    tj, ti = np.round((sc.target - origin) / RASTER).astype(int)[::-1]
    if not (0 <= tj < ny and 0 <= ti < nx and free[tj, ti]):
        # The nearest free cell stands in for a target placed within a raster cell of a wall.
        near = ndimage.distance_transform_edt(~free, return_indices=True)[1]
        tj, ti = near[:, min(max(tj, 0), ny - 1), min(max(ti, 0), nx - 1)]
    dist = dijkstra(g, directed=False, indices=int(idx[tj, ti]))
    field = np.full(free.shape, np.inf)
    field[free] = dist + np.linalg.norm(xy[tj, ti] - sc.target)
    # Blocked cells (against walls) copy their nearest free cell, so d(t) stays defined when the
    # robot touches a wall.
    near = ndimage.distance_transform_edt(~free, return_indices=True)[1]
    field = field[near[0], near[1]]
    # Free space that does not connect to the target (outside the maze) is "as far as it gets".
    finite = np.isfinite(field)
    dmax = float(field[finite].max())
    sj, si = np.round((sc.start[:2] - origin) / RASTER).astype(int)[::-1]
    start_reached = bool(finite[min(max(sj, 0), ny - 1), min(max(si, 0), nx - 1)])
    if fill_unreached:
        field[~finite] = dmax
    return origin, field, dmax, start_reached


def geodesic(sc, p: np.ndarray) -> np.ndarray:
    """Geodesic distance to the target of points p (N, 2), metres (bilinear on the raster)."""
    origin, field = sc.distance_field
    return bilinear(origin, field, np.asarray(p, np.float64), np)


def bilinear(origin, field, p, xp):
    """Bilinear interpolation of a RASTER grid ``field`` (H, W) with corner ``origin`` (2,) at
    points p (..., 2), with array module ``xp`` (``numpy`` or ``jax.numpy``); points outside the
    grid take its edge."""
    ny, nx = field.shape
    u = (p - origin) / RASTER
    i0 = xp.clip(xp.floor(u).astype(np.int32), 0, np.array([nx - 2, ny - 2]))
    f = xp.clip(u - i0, 0.0, 1.0)
    x0, y0 = i0[..., 0], i0[..., 1]
    v00, v10 = field[y0, x0], field[y0, x0 + 1]
    v01, v11 = field[y0 + 1, x0], field[y0 + 1, x0 + 1]
    fx, fy = f[..., 0], f[..., 1]
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy
