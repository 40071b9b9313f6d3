"""Upper bounds on the Khepera fitness: what no controller can pass on a scenario.

:func:`fitness_bound` is computed from the arena alone (the route, the robot's full speed, the
arrival rule), without simulating; :mod:`.planned` measures from below what the simulation
really allows, so that the two bracket the optimum.
"""

from __future__ import annotations

import numpy as np

from rfvjax.tasks.khepera import mjcf

__all__ = ["fitness_bound"]


def fitness_bound(scenarios, steps: int = 500) -> np.ndarray:
    """An upper bound on each scenario's fitness, whatever the controller: (E,) in [0, 1].

    It takes v = 1 and a = 0 at every step and lets the geodesic distance fall as fast as the
    robot can drive (its arena's full speed, one control period per step) from the start's
    distance, never below 0. A real robot cannot do better: d is measured through the corridors,
    so it shrinks by at most one step's travel per step (on the raster, whose corridors run along
    its axes). Without arrival (the H-tree), d then stays 0 and each step earns 1. That over-credits
    the steps after arrival, but by less than it seems: a robot cannot drive on at full speed at
    the dead-end target, yet it can shuttle along the target's corridor (:mod:`.planned` measures
    what an arena allows against this bound; the figures are in docs/khepera.md). With
    arrival (``target_radius`` > 0) it credits only what the protocol allows: the earliest step
    at which the robot can be within the radius (the route less the largest geodesic distance of
    a point within the radius of the target) and 1 for that step and each one left.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    t = np.arange(steps)  # d is read before each step's move, from the start's position at t = 0
    out = []
    for sc in scenarios:
        per_step = sc.robot.max_speed * mjcf.CONTROL_PERIOD
        left = sc.path_length - per_step * t
        term = 1.0 - np.clip(left / sc.normaliser_distance, 0.0, 1.0)
        if sc.target_radius > 0:
            term = np.where(left <= _arrival_geodesic(sc), 1.0, term)
        out.append(np.mean(term))
    return np.array(out)


def _arrival_geodesic(sc) -> float:
    """The largest geodesic distance to the target of a raster node within ``target_radius`` plus
    one raster cell of it (the bilinear read-back mixes neighbouring nodes): a robot that has
    arrived reads at most this distance."""
    from rfvjax.tasks.khepera.geometry import RASTER, segment_distance
    from rfvjax.tasks.khepera.scenario import ROBOT_RADIUS

    origin, field = sc.distance_field
    ny, nx = field.shape
    xy = origin + RASTER * np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy"), -1)
    # Nodes where the robot's centre can be (less a raster cell of slack), within reach of the target.
    room = (segment_distance(xy, sc.walls) - sc.wall_thickness / 2).min(-1) > ROBOT_RADIUS - RASTER
    near = (np.linalg.norm(xy - sc.target, axis=-1) <= sc.target_radius + RASTER) & room
    return float(field[near].max())
