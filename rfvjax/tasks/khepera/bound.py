"""Upper bounds on the Khepera fitness: what no controller can pass on a scenario.

:func:`fitness_bound` is computed from the arena alone (the route, the robot's full speed, the
arrival rule, and the least proximity a robot can read where it can be: :func:`proximity_floor`),
without simulating; :mod:`.planned` measures from below what the simulation really allows, so
that the two bracket the optimum.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from rfvjax.tasks.khepera import mjcf
from rfvjax.tasks.khepera.geometry import bilinear, geodesic_field

__all__ = ["fitness_bound", "step_bounds", "proximity_floor", "box_distance", "SPACING", "HEADINGS", "A_MARGIN"]

SPACING = 0.01  # m: the grid of places proximity_floor samples
HEADINGS = 576  # headings sampled at each place (every 0.625 degrees; 1152 moves the H-tree bound by 1e-5)
# Taken off every sampled a_min: between samples a can dip lower (a search on a 1 mm grid with
# 0.1-degree headings near the H-tree's target found 0.0408 where the samples read 0.0439), so
# the bound keeps three times the largest such gap found as a margin. Sampled, not proven.
A_MARGIN = 0.01


def fitness_bound(scenarios, steps: int = 500, *, proximity: bool = True, spacing: float = SPACING,
                  headings: int = HEADINGS) -> np.ndarray:
    """An upper bound on each scenario's fitness, whatever the controller: (E,) in [0, 1], the
    mean over steps of :func:`step_bounds`."""
    return np.array([step_bounds(sc, steps, proximity=proximity, spacing=spacing, headings=headings).mean()
                     for sc in scenarios])


def step_bounds(sc, steps: int = 500, *, proximity: bool = True, spacing: float = SPACING,
                headings: int = HEADINGS) -> np.ndarray:
    """The most any controller can earn at each step of scenario ``sc``: (steps,) in [0, 1].

    The route bound (``proximity=False``) takes v = 1 and a = 0 and lets the geodesic distance
    fall as fast as the robot can drive (its arena's full speed, one control period per step)
    from the start's, never below 0: d is measured through the corridors, so it shrinks by at
    most one step's travel per step (on the raster, whose corridors run along its axes). Without
    arrival (the H-tree) it then credits 1 for every step after arrival: full speed at d = 0,
    which the dead-end target forbids.

    With ``proximity=True`` (the default) it also charges the least proximity penalty of the
    places the robot can be. The term of step t is ``v (1 - a) (1 - d)`` with ``a`` read at the
    pose before the step's move (sensors are read where ``mj_step`` computes them) and ``d`` at
    the pose after it. That earlier pose is somewhere the body clears the walls (else the robot
    has bumped) and at least the route's left after t steps (``c_t``) from the target; the
    move changes d by at most one step's travel. So the term is at most ``(1 - d) (1 - a)`` with
    ``a`` no less than :func:`proximity_floor`'s ``a_min`` there, less :data:`A_MARGIN`, and
    ``d`` lowered by one step's travel plus the field's change within a grid cell
    (``sqrt(2) spacing``), never below ``c_t``. The bound is the largest such product over the
    sampled places: a sampled estimate with a margin, not a proof. In a 12 cm corridor the side
    sensors read 0.13 on the centre line, so this charges the H-tree's corridor steps (junctions
    have places that read 0), and at the dead-end target it credits the best trade of d against
    the end wall's readings, not 1.

    With arrival (``target_radius`` > 0) both credit 1 from the earliest step at which the robot
    can be within the radius (the route less the largest geodesic distance of a point within the
    radius of the target) to the last: what the protocol credits.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    t = np.arange(steps)  # d is read before each step's move, from the start's position at t = 0
    norm = sc.normaliser_distance
    left = sc.path_length - sc.robot.max_speed * mjcf.CONTROL_PERIOD * t
    if proximity:
        xy, a_min, _ = proximity_floor(sc, spacing, headings)
        origin, field = sc.distance_field
        g = bilinear(origin, field, xy, np)
        slack = np.sqrt(2.0) * spacing + sc.robot.max_speed * mjcf.CONTROL_PERIOD
        credit = 1.0 - np.maximum(a_min - A_MARGIN, 0.0)
        term = np.empty(steps)
        for k, c in enumerate(left):
            ok = g + slack >= c  # places whose cell holds a point at least c from the target
            if not ok.any():
                raise RuntimeError(f"scenario {sc.name}: no sampled place is {c:.3f} m from the target")
            near = np.maximum(g[ok] - slack, c)
            term[k] = np.max((1.0 - np.clip(near / norm, 0.0, 1.0)) * credit[ok])
    else:
        term = 1.0 - np.clip(left / norm, 0.0, 1.0)
    if sc.target_radius > 0:
        term = np.where(left <= _arrival_geodesic(sc), 1.0, term)
    return term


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


def box_distance(p: np.ndarray, boxes) -> np.ndarray:
    """Distance from points p (N, 2) to the wall boxes of :func:`.robot.wall_boxes`: (N, W), 0 inside."""
    from rfvjax.tasks.khepera.robot import box_frame

    c, u, h = boxes
    o = box_frame(p[:, None, :] - c[None], u)
    return np.linalg.norm(np.maximum(np.abs(o) - h, 0.0), axis=-1)


_FLOOR_CACHE: dict = {}


def proximity_floor(sc, spacing: float = SPACING, headings: int = HEADINGS):
    """The least proximity penalty ``a`` a robot can read at each place of scenario ``sc``'s arena.

    Returns (xy (N, 2), a_min (N,), heading (N,)): the nodes of a ``spacing`` grid over the
    arena's bounds that are connected to the start and where the robot's body clears every wall
    (a body that penetrates one has bumped, and a bump ends the trial); at each, the smallest
    over ``headings`` evenly spaced headings of the largest of the eight proximity readings (the
    fitness's ``a``), and the heading that reads it. The readings come from the same ray casts
    and curve as the simulation (:func:`.robot.cast`, :func:`.robot.proximity`). Sampled, not
    exact: between nodes and headings ``a`` may dip lower, which :func:`step_bounds` covers with
    :data:`A_MARGIN` (docs/khepera.md gives the sampling figures). Depends only on the walls,
    the start and the robot, so it is cached across the scenarios of a family.
    """
    from rfvjax.tasks.khepera import robot
    from rfvjax.tasks.khepera.scenario import ROBOT_RADIUS

    walls = np.asarray(sc.walls, np.float64)
    start = tuple(map(float, sc.start[:2]))
    key = (walls.tobytes(), float(sc.wall_thickness), tuple(map(float, sc.bounds)), start, sc.robot, spacing,
           headings)
    if key in _FLOOR_CACHE:
        return _FLOOR_CACHE[key]
    boxes = robot.wall_boxes(walls, sc.wall_thickness)
    lo_x, lo_y, hi_x, hi_y = sc.bounds
    gx = np.arange(lo_x, hi_x + spacing / 2, spacing)
    gy = np.arange(lo_y, hi_y + spacing / 2, spacing)
    xy = np.stack(np.meshgrid(gx, gy, indexing="xy"), -1).reshape(-1, 2)
    xy = xy[box_distance(xy, boxes).min(-1) >= ROBOT_RADIUS]
    # Only the places connected to the start: free space outside the maze is never reached.
    from_start = SimpleNamespace(bounds=sc.bounds, walls=walls, wall_thickness=sc.wall_thickness,
                                 start=sc.start, target=np.asarray(sc.start[:2], np.float64))
    origin, field = geodesic_field(from_start, fill_unreached=False)[:2]
    with np.errstate(invalid="ignore"):
        xy = xy[np.isfinite(bilinear(origin, field, xy, np))]
    theta = 2 * np.pi * np.arange(headings) / headings
    cos, sin = np.cos(theta), np.sin(theta)
    # Sensor sites and axes in the world frame for every heading: (headings, 8, 2).
    sx, sy = robot.SENSOR_POS[:, 0], robot.SENSOR_POS[:, 1]
    offset = np.stack([cos[:, None] * sx - sin[:, None] * sy, sin[:, None] * sx + cos[:, None] * sy], -1)
    phi = theta[:, None] + robot.SENSOR_DIR
    axis = np.stack([np.cos(phi), np.sin(phi)], -1)
    # A sensor sees at most ir_range along its axis from a site within this of the centre: walls
    # farther than that from a whole tile of nodes cannot change a reading there.
    reach = float(np.linalg.norm(robot.SENSOR_POS, axis=1).max()) + sc.robot.ir_range
    tile = 0.1
    a_min, best = np.empty(len(xy)), np.empty(len(xy))
    cell = np.floor((xy - [lo_x, lo_y]) / tile).astype(np.int64)
    cid = cell[:, 0] * 100_000 + cell[:, 1]
    for c in np.unique(cid):
        idx = np.flatnonzero(cid == c)
        centre = np.array([lo_x, lo_y]) + (cell[idx[0]] + 0.5) * tile
        near = box_distance(centre[None], boxes)[0] <= reach + tile / np.sqrt(2)
        p = xy[idx]
        if not near.any():
            a_min[idx], best[idx] = 0.0, 0.0
            continue
        sub = tuple(b[near] for b in boxes)

        def worst(nodes, h):  # (len(nodes), len(h)): the largest reading at each heading
            origin = (p[nodes, None, None, :] + offset[h][None]).reshape(-1, 2)
            direction = np.broadcast_to(axis[h][None], (len(nodes), len(h)) + axis.shape[1:]).reshape(-1, 2)
            prox = robot.proximity(robot.cast(origin, direction, sub), np, sc.robot)
            return prox.reshape(len(nodes), len(h), 8).max(-1)

        # A first pass over every 10th heading settles the places where one of them reads 0 (the
        # least possible), which in wide corridors is most of them; the rest get every heading.
        coarse = np.arange(0, headings, 10)
        w = worst(np.arange(len(p)), coarse)
        a_min[idx], best[idx] = w.min(-1), theta[coarse[w.argmin(-1)]]
        rest = np.flatnonzero(w.min(-1) > 0)
        if len(rest):
            w = worst(rest, np.arange(headings))
            a_min[idx[rest]], best[idx[rest]] = w.min(-1), theta[w.argmin(-1)]
    _FLOOR_CACHE[key] = (xy, a_min, best)
    return xy, a_min, best
