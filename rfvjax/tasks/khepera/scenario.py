"""Scenario files for the Khepera light-signal task (paper section 5.2): schema and validation.

A scenario is an arena of straight wall segments, lamps that are on or off, a start pose, a
target point and the intersections where the robot must turn. It is plain JSON (version 1)::

    {
      "format": "rfvjax-khepera-scenario",
      "version": 1,
      "name": "LRL",                          # optional free text
      "description": "...",                   # optional free text
      "bounds": [xmin, ymin, xmax, ymax],     # metres; everything must lie inside
      "wall_thickness": 0.01,                 # metres, > 0
      "walls": [[x0, y0, x1, y1], ...],       # wall centre lines, metres, at least one
      "lamps": [{"pos": [x, y], "on": true}, ...],
      "start": {"pos": [x, y], "heading": 90.0},   # heading in degrees, 0 = +x, 90 = +y
      "target": [x, y],
      "intersections": [{"pos": [x, y], "turn": "left"}, ...]   # "left" or "right", in path order
    }

Every key is required except ``name`` and ``description``; any other key is an error.

**Version 2** (the paper arena, :mod:`.paper_arena`) has every key of version 1 and three more,
all required::

      "robot": {"max_speed": 0.144, "ir_curve": "khepera", "ir_range": 0.04, "ir_full": 0.02},
      "target_radius": 0.1,                   # metres; 0 = the trial never ends on arrival
      "normaliser": "max_geodesic"            # or "diagonal": the divisor of d(t)

``robot`` holds the per-arena robot settings (:class:`rfvjax.tasks.khepera.robot.Params`: full
speed in m/s, proximity curve ``"quadratic"`` or ``"khepera"``, its reach and, for
``"khepera"``, the distance up to which it reads 1). With ``target_radius`` > 0 a robot whose
centre comes within that distance of the target has *arrived*: the trial ends and each step
left is credited at the per-step maximum 1 (:mod:`.sim`). ``normaliser`` divides the geodesic
distance in ``d(t)``: ``"max_geodesic"``, the largest geodesic distance to the target in the
arena (version 1's rule), or ``"diagonal"``, the diagonal of ``bounds``. A version-1 file means
``robot`` = :data:`robot.HTREE <rfvjax.tasks.khepera.robot.HTREE>`, ``target_radius`` 0 and
``"max_geodesic"``, and :func:`to_dict` writes such a scenario as version 1. Loading
also checks the geometry: the robot must start clear of every wall, the target and lamps must
be inside the bounds and off the walls, and the target must be reachable from the start. The
geodesic distance to the target (for the fitness's ``d(t)``) is computed on load, on a 1 cm raster
of the free space, with :func:`scipy.sparse.csgraph.dijkstra` (:mod:`.geometry`).

The rest of the task's scenario code lives beside this module, one concept each:
:mod:`.geometry` (distances to walls, the geodesic field), :mod:`.maze` (the paper's eight
H-tree scenarios, ``TRAIN``, ``HELD_OUT``) and :mod:`.turns` (which way a trajectory turned).
This module also serves their public names (``S.family``, ``S.TRAIN``, ``S.turns_taken``, ...),
so ``from rfvjax.tasks.khepera import scenario as S`` keeps working; new code imports them from
their own modules.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rfvjax.jsonio import DataFileError, array, atomic_write, number, object_, read_json
from rfvjax.tasks.khepera import robot as _robot
from rfvjax.tasks.khepera.geometry import RASTER, geodesic, geodesic_field, segment_distance

# Names defined beside this module, still served from here (see the module docstring). They are
# looked up on first use (``__getattr__`` at the end): maze.py and turns.py import this module,
# so importing them at the top would be circular.
_ELSEWHERE = {"family": "maze", "TRAIN": "maze", "HELD_OUT": "maze", "CELL": "maze",
              "passages": "turns", "turns_taken": "turns"}

__all__ = ["FORMAT", "VERSION", "VERSIONS", "NORMALISERS", "ScenarioError", "Scenario", "from_dict", "to_dict", "load",
           "save",
           "ROBOT_RADIUS", "stack_lamps", "geodesic", "RASTER", *_ELSEWHERE]

FORMAT = "rfvjax-khepera-scenario"
VERSION = 2  # the newest; version 1 files still load (VERSIONS)
VERSIONS = (1, 2)
NORMALISERS = ("max_geodesic", "diagonal")
ROBOT_RADIUS = 0.0275  # the Khepera I's body, metres

_TOP = ("format", "version", "bounds", "wall_thickness", "walls", "lamps", "start", "target", "intersections")
_TOP2 = _TOP + ("robot", "target_radius", "normaliser")
_ROBOT_KEYS = ("max_speed", "ir_curve", "ir_range", "ir_full")


class ScenarioError(DataFileError):
    """A scenario file (or dict) is malformed or geometrically impossible; the message says where."""


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario. Arrays are float64 NumPy; lengths in metres, angles in radians."""

    name: str
    description: str
    bounds: tuple  # (xmin, ymin, xmax, ymax)
    wall_thickness: float
    walls: np.ndarray  # (W, 4) centre lines x0, y0, x1, y1
    lamps: np.ndarray  # (N, 2)
    lamp_on: np.ndarray  # (N,) bool
    start: np.ndarray  # (3,) x, y, heading
    target: np.ndarray  # (2,)
    intersections: np.ndarray  # (J, 2)
    turns: tuple  # (J,) "left" / "right"
    robot: _robot.Params = _robot.HTREE  # per-arena robot settings (version 2)
    target_radius: float = 0.0  # > 0: the trial ends on arrival within this distance (version 2)
    normaliser: str = "max_geodesic"  # the divisor of d(t), see normaliser_distance (version 2)

    @property
    def version(self) -> int:
        """The file version this scenario needs: 1 when it has version 1's settings."""
        v1 = self.robot == _robot.HTREE and self.target_radius == 0.0 and self.normaliser == "max_geodesic"
        return 1 if v1 else 2

    @functools.cached_property
    def _geo(self):
        return geodesic_field(self)

    @property
    def distance_field(self) -> tuple[np.ndarray, np.ndarray]:
        """(origin (2,), field (H, W)): geodesic distance to the target on a RASTER grid; cells
        the robot cannot occupy take their nearest free cell's value."""
        return self._geo[:2]

    @property
    def max_distance(self) -> float:
        """The largest geodesic distance to the target from anywhere in the maze (the normaliser
        of the fitness's ``d(t)``)."""
        return self._geo[2]

    @property
    def normaliser_distance(self) -> float:
        """The divisor of the fitness's ``d(t)``, metres: :attr:`max_distance` (``"max_geodesic"``)
        or the diagonal of the bounds (``"diagonal"``); d is clipped to [0, 1] after dividing."""
        if self.normaliser == "diagonal":
            lo_x, lo_y, hi_x, hi_y = self.bounds
            return float(math.hypot(hi_x - lo_x, hi_y - lo_y))
        return self.max_distance

    @property
    def path_length(self) -> float:
        """Geodesic distance from the start to the target, metres."""
        return float(geodesic(self, self.start[None, :2])[0])

    def same_walls(self, other: Scenario) -> bool:
        return (self.wall_thickness == other.wall_thickness and self.walls.shape == other.walls.shape
                and bool(np.all(self.walls == other.walls)))


def _point(v, where):
    return np.array([number(x, f"{where}[{i}]") for i, x in enumerate(array(v, where, 2, "x, y"))])


def _parse(d: Any) -> Scenario:
    object_(d, "scenario", ("format", "version"), _TOP2[2:] + ("name", "description"))
    if d["version"] not in VERSIONS or isinstance(d["version"], bool):
        raise ScenarioError(f"version: expected one of {', '.join(map(str, VERSIONS))}, got {d['version']!r}")
    version = d["version"]
    object_(d, "scenario", _TOP if version == 1 else _TOP2, ("name", "description"))
    if d["format"] != FORMAT:
        raise ScenarioError(f"format: expected {FORMAT!r}, got {d['format']!r}")
    extra = {}
    if version == 2:
        r = d["robot"]
        object_(r, "robot", _ROBOT_KEYS)
        if r["ir_curve"] not in _robot.IR_CURVES:
            raise ScenarioError(f"robot.ir_curve: expected one of {', '.join(_robot.IR_CURVES)}, "
                                f"got {r['ir_curve']!r}")
        try:
            params = _robot.Params(max_speed=number(r["max_speed"], "robot.max_speed"), ir_curve=r["ir_curve"],
                                   ir_range=number(r["ir_range"], "robot.ir_range"),
                                   ir_full=number(r["ir_full"], "robot.ir_full"))
        except ValueError as e:
            raise ScenarioError(f"robot: {e}") from None
        radius = number(d["target_radius"], "target_radius")
        if radius < 0:
            raise ScenarioError(f"target_radius: must be >= 0, got {radius}")
        if d["normaliser"] not in NORMALISERS:
            raise ScenarioError(f"normaliser: expected one of {', '.join(NORMALISERS)}, got {d['normaliser']!r}")
        extra = {"robot": params, "target_radius": radius, "normaliser": d["normaliser"]}
    for k in ("name", "description"):
        if k in d and not isinstance(d[k], str):
            raise ScenarioError(f"{k}: expected a string")
    lo_x, lo_y, hi_x, hi_y = [number(v, f"bounds[{i}]") for i, v in enumerate(array(d["bounds"], "bounds", 4))]
    if not (lo_x < hi_x and lo_y < hi_y):
        raise ScenarioError(f"bounds: expected xmin < xmax and ymin < ymax, got {d['bounds']}")
    th = number(d["wall_thickness"], "wall_thickness")
    if th <= 0:
        raise ScenarioError(f"wall_thickness: must be > 0, got {th}")
    walls = array(d["walls"], "walls")
    if not walls:
        raise ScenarioError("walls: at least one wall is needed")
    W = np.array([[number(v, f"walls[{i}][{j}]") for j, v in enumerate(array(w, f"walls[{i}]", 4, "x0, y0, x1, y1"))]
                  for i, w in enumerate(walls)])
    for i, w in enumerate(W):
        if np.hypot(w[2] - w[0], w[3] - w[1]) == 0:
            raise ScenarioError(f"walls[{i}]: has zero length")
    lamps, on = [], []
    for i, lamp in enumerate(array(d["lamps"], "lamps")):
        object_(lamp, f"lamps[{i}]", ("pos", "on"))
        if not isinstance(lamp["on"], bool):
            raise ScenarioError(f"lamps[{i}].on: expected true or false")
        lamps.append(_point(lamp["pos"], f"lamps[{i}].pos"))
        on.append(lamp["on"])
    object_(d["start"], "start", ("pos", "heading"))
    heading = math.radians(number(d["start"]["heading"], "start.heading"))
    start = np.append(_point(d["start"]["pos"], "start.pos"), heading)
    target = _point(d["target"], "target")
    inter, turns = [], []
    for i, it in enumerate(array(d["intersections"], "intersections")):
        object_(it, f"intersections[{i}]", ("pos", "turn"))
        if it["turn"] not in ("left", "right"):
            raise ScenarioError(f"intersections[{i}].turn: expected 'left' or 'right', got {it['turn']!r}")
        inter.append(_point(it["pos"], f"intersections[{i}].pos"))
        turns.append(it["turn"])

    def inside(p, where):
        if not (lo_x <= p[0] <= hi_x and lo_y <= p[1] <= hi_y):
            raise ScenarioError(f"{where} {p.tolist()} is outside the arena bounds {[lo_x, lo_y, hi_x, hi_y]}")

    def clear(p, where, radius):
        gap = segment_distance(p, W) - th / 2 - radius
        if gap.min() < 0:
            raise ScenarioError(f"{where} {p.tolist()} is inside or against walls[{int(np.argmin(gap))}] "
                                f"(clearance {gap.min() * 1000:.1f} mm)")

    inside(start[:2], "start.pos")
    clear(start[:2], "start.pos: the robot", ROBOT_RADIUS)
    inside(target, "target")
    clear(target, "target", 0.0)
    for i, p in enumerate(lamps):
        inside(p, f"lamps[{i}].pos")
    for i, p in enumerate(inter):
        inside(p, f"intersections[{i}].pos")
    sc = Scenario(name=d.get("name", ""), description=d.get("description", ""), bounds=(lo_x, lo_y, hi_x, hi_y),
                  wall_thickness=th, walls=W, lamps=np.array(lamps).reshape(-1, 2), lamp_on=np.array(on, bool),
                  start=start, target=target, intersections=np.array(inter).reshape(-1, 2), turns=tuple(turns),
                  **extra)
    if not sc._geo[3]:
        raise ScenarioError("target: not reachable from the start without crossing a wall")
    return sc


def from_dict(d: Any) -> Scenario:
    """Validates a parsed scenario; raises :class:`ScenarioError` naming the problem."""
    try:
        return _parse(d)
    except ScenarioError:
        raise
    except DataFileError as e:
        raise ScenarioError(str(e)) from None


def to_dict(sc: Scenario) -> dict:
    """The scenario as a file dict: version 1 when its settings are version 1's, else version 2."""
    r = lambda a: [float(v) for v in np.asarray(a).ravel()]  # noqa: E731
    d = _to_dict1(sc, r)
    if sc.version == 2:
        d["version"] = 2
        d["robot"] = {k: getattr(sc.robot, k) for k in _ROBOT_KEYS}
        d["target_radius"], d["normaliser"] = float(sc.target_radius), sc.normaliser
    return d


def _to_dict1(sc: Scenario, r) -> dict:
    return {"format": FORMAT, "version": 1, "name": sc.name, "description": sc.description,
            "bounds": list(sc.bounds), "wall_thickness": sc.wall_thickness, "walls": [r(w) for w in sc.walls],
            "lamps": [{"pos": r(p), "on": bool(o)} for p, o in zip(sc.lamps, sc.lamp_on)],
            "start": {"pos": r(sc.start[:2]), "heading": math.degrees(float(sc.start[2]))}, "target": r(sc.target),
            "intersections": [{"pos": r(p), "turn": t} for p, t in zip(sc.intersections, sc.turns)]}


def load(path) -> Scenario:
    d = read_json(path, ScenarioError)
    try:
        return from_dict(d)
    except ScenarioError as e:
        raise ScenarioError(f"{path}: {e}") from None


def save(path, sc: Scenario) -> None:
    """Writes the scenario atomically, one wall per line."""
    d = to_dict(sc)
    walls = d.pop("walls")
    text = json.dumps(d, indent=2)
    body = ",\n".join("    " + json.dumps(w) for w in walls)
    text = text[:-2] + f',\n  "walls": [\n{body}\n  ]\n}}\n'
    atomic_write(Path(path), text)


def stack_lamps(scenarios) -> tuple[np.ndarray, np.ndarray]:
    """Lamps of several scenarios as (E, N, 2) positions and (E, N) on flags, N the most any
    scenario has (at least 1): shorter lists are padded with lamps that are off."""
    N = max(1, max(len(sc.lamps) for sc in scenarios))
    lamps, on = np.zeros((len(scenarios), N, 2)), np.zeros((len(scenarios), N), bool)
    for i, sc in enumerate(scenarios):
        lamps[i, :len(sc.lamps)], on[i, :len(sc.lamps)] = sc.lamps, sc.lamp_on
    return lamps, on


# --- names served from beside this module -------------------------------------------------

def __getattr__(name):
    if name in _ELSEWHERE:
        return getattr(importlib.import_module(f"rfvjax.tasks.khepera.{_ELSEWHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_ELSEWHERE))
