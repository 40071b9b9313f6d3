"""The paper arena: the default arena of the Khepera light-signal task (paper section 5.2).

The paper gives neither its arena nor its normalisation of d(t); this family is designed from its
text and the simulators it cites so that its figures (best 0.8723 / 0.8835) are reachable by a
real controller while the task still needs memory. The H-tree (:mod:`.maze`, ``arena="htree"``)
stays as a harder variant. Every choice, with its source ("ours" where the sources say nothing):

* **task**: three T-junctions per scenario, a lamp on = turn left at the next junction, off = right;
  all 2^3 combinations, trained on e = 4 (:data:`.maze.TRAIN`), s = 500 steps, a bump ends the
  trial. *Source:* paper, section 5.2.
* **layout**: an H-tree (complete binary tree of T-junctions, depth 3) of straight corridors: the
  eight scenarios share its walls (one MJX model) and differ in lamps and target. *Source:* ours (as
  the H-tree variant).
* **corridors**: pitch 20 cm, walls 1 cm: 19 cm free. A centred robot's side sensors (S0/S5 23 mm
  off its axis, S1/S4 at 45 degrees) are 72 mm and 110 mm from the walls, beyond the 4 cm IR reach:
  they read 0, as the paper's a-priori rules (Table 3) assume. *Source:* issue 12 ("about 20 cm"),
  checked in tests.
* **lengths**: start to J1 34 cm, J1-J2 60 cm, J2-J3 60 cm, J3-target 20 cm (:data:`STEM`,
  :data:`LEVELS` in cells, :data:`START_BEFORE`): the shortest for which every lamp is more than 25
  cm + the robot's radius from every junction, so the signal must be remembered. *Source:* ours.
* **lamps**: 32 cm before their junction (:data:`LAMP_BEFORE`), 1.5 cm from the centre line of the
  corridor's left wall. *Source:* ours (the H-tree's rule, a fixed distance instead of half a
  corridor).
* **light**: per sensor, over lamps that are on, within 25 cm and 60 degrees and not behind a wall:
  cos(1.5 alpha) (1 - d / 25 cm), mean of the eight as input G (:func:`.robot.light`, unchanged).
  *Source:* Michel's Khepera Simulator; Nolfi & Floreano's Khepera experiments.
* **proximity**: the steep response of the real Khepera's IR sensors: 1 up to 2 cm, a half cosine to
  0 at 4 cm, 0 beyond (``ir_curve="khepera"``; 0.85 at 2.5 cm). The H-tree keeps (1 - r / 5 cm)^2.
  *Source:* real Khepera (Nolfi & Floreano; K-Team): near 1 at 1.5-2.5 cm, about 0 beyond 4 cm; the
  exact shape is ours.
* **speed**: full speed 0.144 m/s, 14.4 mm per 0.1 s step (:data:`.robot.KHEPERA`). The H-tree keeps
  8 mm per step. *Source:* Evorobot (Nolfi).
* **warning**: a wall ahead is first read 2.6-4 cm from the front sensors (2.45 cm ahead of the
  centre, the body 3 mm beyond), and the controller acts on readings one step old: 0.6-1.6 steps of
  margin left. The hand-written controllers (:func:`.policies.for_arena`) never bump in the eight
  scenarios. *Source:* checked in tests.
* **target**: the centre of the last corridor's cell, 20 cm after J3; *arrival* = the robot's centre
  within :data:`TARGET_RADIUS` = 10 cm of it (half the pitch: anywhere across the corridor).
  *Source:* ours.
* **arrival**: ends the trial: that step and every one left are credited at the per-step maximum 1,
  the robot parked (:mod:`.sim`). Why: the per-step term v (1 - a) (1 - d) stays near 1 only for a
  robot driving on at full speed at d = 0. A robot that keeps earning in a target room must circle
  (a circle of radius r needs the inner wheel at (r - b/2) / (r + b/2): v <= 0.9 in a 25 cm circle)
  or bounce off walls (turns at v = 0, proximity): the room caps every controller near 0.9 before
  its journey is counted, below the paper's 0.8835 once the journey is. The paper: "d(t) = 0 implies
  that the target has been reached". *Source:* ours, from the paper's definition of d.
* **d(t)**: geodesic distance to the target through the corridors, divided by the diagonal of the
  arena's bounds (:data:`NORMALISER` ``"diagonal"``: the tree's cells plus one cell all round, 2.0 m
  x 1.6 m, 2.56 m), clipped to [0, 1]; the rule was fixed before any evolution. *Source:* ours (the
  paper gives no normaliser).
* **bound**: :func:`.sim.fitness_bound`: full speed along the geodesic route, the least proximity
  a place allows (0 on these corridors' centre lines), arrival at the earliest step the route
  allows, then 1. *Source:* ours.

Measured (native MuJoCo and MJX agree, ``tests/test_khepera_sim.py``): the hand-written memory
controller turns correctly at every junction of all eight scenarios, arrives after 134-142 steps
and scores about 0.89 on :data:`.maze.TRAIN` (the paper's best with a-priori rules is 0.8835);
the memoryless one and a controller that turns the wrong way at every junction score below 0.4;
the bound is about 0.95.
"""

from __future__ import annotations

import functools
import itertools
import json


from rfvjax.tasks.khepera import robot
from rfvjax.tasks.khepera.maze import _route, _tree_cells, _walls_and_bounds
from rfvjax.tasks.khepera.scenario import FORMAT, Scenario, from_dict

__all__ = ["CELL", "WALL", "STEM", "LEVELS", "START_BEFORE", "LAMP_BEFORE", "LAMP_SIDE", "TARGET_RADIUS", "NORMALISER",
           "ROBOT", "family"]

CELL = 0.20  # corridor pitch, m: 19 cm free between 1 cm walls
WALL = 0.01  # wall thickness, m
STEM, LEVELS = 2, (3, 3, 1)  # corridor lengths in cells: the stem below J1, then J1-J2, J2-J3, J3-target
LAMP_BEFORE = 0.32  # a lamp sits this far before its junction (along the corridor), m
LAMP_SIDE = 0.015  # ... and this far from the centre line of its corridor's left wall, m
START_BEFORE = 0.34  # the start is this far before J1 (2 cm behind lamp 1), m
TARGET_RADIUS = 0.10  # arrival radius, m
NORMALISER = "diagonal"
ROBOT = robot.KHEPERA


@functools.cache
def _family_dicts() -> dict:
    ext, bounds = _walls_and_bounds(_tree_cells(STEM, LEVELS), CELL, WALL)
    out = {}
    seg = [STEM, *LEVELS]
    for signals in itertools.product((True, False), repeat=3):
        name = "".join("L" if s else "R" for s in signals)
        lamps, inter, target = _route(signals, seg, CELL, lambda level: LAMP_BEFORE, LAMP_SIDE)
        out[name] = {
            "format": FORMAT, "version": 2, "name": name,
            "description": (f"paper arena, lamps {'/'.join('on' if s else 'off' for s in signals)}: turns "
                            f"{', '.join('left' if s else 'right' for s in signals)}."),
            "bounds": [round(b, 6) for b in bounds], "wall_thickness": WALL, "walls": ext,
            "lamps": lamps,
            "start": {"pos": [0.0, -START_BEFORE], "heading": 90.0},
            "target": target, "intersections": inter,
            "robot": {"max_speed": ROBOT.max_speed, "ir_curve": ROBOT.ir_curve, "ir_range": ROBOT.ir_range,
                      "ir_full": ROBOT.ir_full},
            "target_radius": TARGET_RADIUS, "normaliser": NORMALISER,
        }
    return out


def family(names=None) -> list[Scenario]:
    """The eight paper-arena scenarios (or those named), validated like files."""
    ds = _family_dicts()
    names = tuple(ds) if names is None else tuple(names)
    unknown = [n for n in names if n not in ds]
    if unknown:
        raise ValueError(f"unknown scenario {unknown[0]!r}; the family is {', '.join(ds)}")
    return [from_dict(json.loads(json.dumps(ds[n]))) for n in names]
