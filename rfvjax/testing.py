"""Trusted references for tests and benchmark baselines, written independently of the library.

* :func:`scipy_membership_and_simplex`: memberships from ``scipy.spatial.Delaunay`` (barycentric
  coordinates in scipy's simplex), the oracle for :mod:`rfvjax.delaunay` inside the hull;
* :func:`python_closed_loop`: the plant of the paper's section 5.1 driven by an RFV controller,
  in plain Python with scipy memberships, the oracle for :mod:`rfvjax.tasks.plant`.

Both are the "obvious NumPy/SciPy implementation" the benchmarks compare against. They share no
code with the library on purpose: a reference that reused it could not catch its bugs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["scipy_membership", "scipy_membership_and_simplex", "scipy_query", "scipy_large_simplex_membership",
           "python_closed_loop"]


def scipy_membership(sites: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Memberships (Q, K) of the queries ``x`` (Q, n) in the rules at ``sites`` (K, n); NaN outside the hull."""
    return scipy_membership_and_simplex(sites, x)[0]


def scipy_membership_and_simplex(sites: np.ndarray, x: np.ndarray):
    """(memberships (Q, K), scipy's simplex index per query, -1 outside the hull)."""
    from scipy.spatial import Delaunay

    return scipy_query(Delaunay(sites), x)


def scipy_query(tri, x: np.ndarray):
    """:func:`scipy_membership_and_simplex` on a prebuilt ``scipy.spatial.Delaunay`` of the
    sites: the baseline of a rule base prepared once and queried many times."""
    K, n = tri.points.shape
    s = tri.find_simplex(x)
    T = tri.transform[s]
    b = np.einsum("qij,qj->qi", T[:, :n, :], x - T[:, n, :])
    bc = np.c_[b, 1.0 - b.sum(1)]
    mu = np.zeros((len(x), K))
    np.put_along_axis(mu, tri.simplices[s], bc, 1)
    mu[s < 0] = np.nan  # outside the hull: scipy has no answer
    return mu, s


def python_closed_loop(sites, coeffs, active, yr, lo=-2.5, hi=2.5, large_simplex: bool = False):
    """Plant + RFV controller (inputs [y_r(t+1), y_p(t)], one internal unit) in plain Python.

    Returns y_p(1) .. y_p(T). Memberships from scipy's Delaunay of the active sites; the query
    must lie in their hull (scipy has no answer outside it). With ``large_simplex``, from the
    Delaunay of the sites together with the large simplex of :func:`scipy_large_simplex_membership`
    (the ``"large-simplex"`` rule), defined everywhere. ``lo``, ``hi``: the normalisation range of
    both plant inputs (the task's, restated here rather than imported).
    """
    from scipy.spatial import Delaunay

    sites = np.asarray(sites, np.float64)[np.asarray(active, bool)]
    coeffs = np.asarray(coeffs, np.float64)[np.asarray(active, bool)]
    n = sites.shape[1]
    K = len(sites)
    if large_simplex:
        margin = 2.0
        side = n * (1.0 + margin) + margin
        v0 = -margin * np.ones(n)
        tri = Delaunay(np.vstack([sites, v0, v0 + side * np.eye(n)]))
        coeffs = np.concatenate([coeffs, np.zeros((n + 1,) + coeffs.shape[1:])])  # the vertices carry no rule
    else:
        tri = Delaunay(sites)
    yp, yp_prev, h = 0.0, 0.0, 0.0
    out = np.empty(len(yr))
    clip = lambda v: min(max(v, 0.0), 1.0)  # noqa: E731
    for t in range(len(yr)):
        I = np.array([clip((yr[t] - lo) / (hi - lo)), clip((yp - lo) / (hi - lo)), clip(h)])
        s = int(tri.find_simplex(I))
        if s < 0:
            raise ValueError(f"query {I} is outside the hull of the sites")
        T = tri.transform[s]
        b = T[:n] @ (I - T[n])
        w = np.append(b, 1.0 - b.sum())
        rules = tri.simplices[s]
        if large_simplex:
            w = np.where(rules < K, np.maximum(w, 0.0), 0.0)
            w = w / w.sum()
        O = w @ (coeffs[rules, :, 0] + coeffs[rules, :, 1:] @ I)
        u, h = float(O[0]), float(O[1])
        yp, yp_prev = yp * yp_prev * (yp + 2.5) / (1 + yp * yp + yp_prev * yp_prev) + u, yp
        out[t] = yp
    return out


def scipy_large_simplex_membership(sites: np.ndarray, x: np.ndarray, margin: float = 2.0) -> np.ndarray:
    """Memberships (Q, K) under the paper's "very large triangle": scipy's Delaunay of the sites
    together with the vertices of the simplex ``{z >= -margin, sum(z + margin) <= n (1 + margin)
    + margin}`` around the unit cube (restated here, not imported), whose vertices carry no rule;
    the sites' barycentric weights are renormalised to sum to 1. Defined on the whole cube."""
    from scipy.spatial import Delaunay

    K, n = sites.shape
    side = n * (1.0 + margin) + margin
    v0 = -margin * np.ones(n)
    pts = np.vstack([sites, v0, v0 + side * np.eye(n)])
    tri = Delaunay(pts)
    s = tri.find_simplex(x)
    if np.any(s < 0):
        raise ValueError("a query lies outside the large simplex")
    T = tri.transform[s]
    b = np.einsum("qij,qj->qi", T[:, :n, :], x - T[:, n, :])
    bc = np.c_[b, 1.0 - b.sum(1)]
    full = np.zeros((len(x), K + n + 1))
    np.put_along_axis(full, tri.simplices[s], bc, 1)
    mu = np.maximum(full[:, :K], 0.0)
    return mu / mu.sum(1, keepdims=True)
