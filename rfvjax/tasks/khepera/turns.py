"""Which way a robot turned at a scenario's intersections, from its recorded trajectory."""

from __future__ import annotations

import numpy as np

from rfvjax.tasks.khepera.maze import CELL
from rfvjax.tasks.khepera.scenario import Scenario

__all__ = ["passages", "turns_taken"]


def passages(sc: Scenario, xy: np.ndarray, radius: float = CELL) -> list:
    """When the robot passed each intersection, from its trajectory xy (T, 2).

    At intersection ``i`` the robot *arrives* at its first sample within ``radius`` (after it
    left intersection ``i-1``) and *leaves* at the next sample farther than ``1.5 radius`` (or, at
    the last one of a scenario with a ``target_radius``, at its arrival at the target).

    Returns one ``(arrive, leave)`` step pair per intersection, None from the first one not
    passed on.
    """
    xy = np.asarray(xy, np.float64)
    out, t = [], 0
    for i, j in enumerate(sc.intersections):
        near = np.flatnonzero(np.linalg.norm(xy[t:] - j, axis=1) < radius)
        far = np.flatnonzero(np.linalg.norm(xy[t + near[0]:] - j, axis=1) > 1.5 * radius) if len(near) else []
        if not len(far) and len(near) and i == len(sc.intersections) - 1 and sc.target_radius > 0:
            # A robot that arrived after the last intersection (and parked there) has left it.
            far = np.flatnonzero(np.linalg.norm(xy[t + near[0]:] - sc.target, axis=1) <= sc.target_radius)
        if not len(far):
            break
        a = t + near[0]
        out.append((int(a), int(a + far[0])))
        t = a + far[0]
    return out + [None] * (len(sc.intersections) - len(out))


def turns_taken(sc: Scenario, xy: np.ndarray, radius: float = CELL) -> list:
    """Which way the robot turned at each intersection, from its trajectory xy (T, 2).

    The turn is the sign of the cross product of (junction - position just before arriving)
    and (position on leaving - junction), see :func:`passages`. Returns one entry per
    intersection: "left", "right", "straight" or None (not reached).
    """
    xy = np.asarray(xy, np.float64)
    out, prev = [], 0
    for j, p in zip(sc.intersections, passages(sc, xy, radius)):
        if p is None:
            out.append(None)
            continue
        a, b = p
        u, v = j - xy[max(a - 1, prev)], xy[b] - j
        u = j - xy[prev] if np.linalg.norm(u) < 1e-9 else u
        c = u[0] * v[1] - u[1] * v[0]
        cos = abs(c) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12)
        out.append("straight" if cos < 0.5 else ("left" if c > 0 else "right"))
        prev = b
    return out
