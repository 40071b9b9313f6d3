"""Khepera scenarios: the eight-scenario family, the JSON files and their validation, and the
turns read off a trajectory."""

import itertools
import math
import json

import numpy as np
import pytest

from conftest import khepera_family
from rfvjax.tasks.khepera import robot
from rfvjax.tasks.khepera import scenario as S

FAMILY = khepera_family()


def test_family_is_the_papers_task():
    assert [sc.name for sc in FAMILY] == ["".join(p) for p in itertools.product("LR", repeat=3)]
    assert set(S.TRAIN) | set(S.HELD_OUT) == {sc.name for sc in FAMILY} and len(S.TRAIN) == 4
    for sc in FAMILY:
        assert FAMILY[0].same_walls(sc)
        assert [t[0].upper() for t in sc.turns] == list(sc.name)
        assert list(sc.lamp_on) == [t == "left" for t in sc.turns]
        # Each lamp is out of sight (beyond 25 cm) at its own and every other intersection.
        gap = np.linalg.norm(sc.lamps[:, None] - sc.intersections[None], axis=-1)
        assert gap.min() > robot.LIGHT_RANGE + robot.RADIUS
        # Geodesic distance: 0 at the target, the corridor route's length at the start (the route
        # is 0.6 + 0.72 + 0.6 + 0.36 m between centres; the raster shortcut corners slightly).
        assert S.geodesic(sc, sc.target[None])[0] == pytest.approx(0.0, abs=0.02)
        assert 1.95 < sc.path_length < 2.28
        assert sc.path_length < sc.max_distance
    # A wrong first turn leads away from the target: 20 cm into the wrong branch is farther
    # than the junction itself.
    lll = FAMILY[0]
    assert S.geodesic(lll, np.array([[0.2, 0.0]]))[0] > S.geodesic(lll, np.array([[0.0, 0.0]]))[0] + 0.15

def test_scenario_files_round_trip_and_bad_files_are_refused(tmp_path):
    sc = FAMILY[2]
    S.save(tmp_path / "s.json", sc)
    back = S.load(tmp_path / "s.json")
    assert back.same_walls(sc) and back.name == sc.name and back.turns == sc.turns
    np.testing.assert_array_equal(back.lamps, sc.lamps)
    np.testing.assert_array_equal(back.start, sc.start)
    good = S.to_dict(sc)

    def bad(message, **change):
        d = json.loads(json.dumps(good))
        for k, v in change.items():
            d[k] = v
        with pytest.raises(S.ScenarioError, match=message):
            S.from_dict(d)

    bad("unknown key 'lamp'", lamp=[])
    bad("start.pos: the robot .* inside or against walls", start={"pos": [0.0, 0.055], "heading": 90.0})
    bad("target .* outside the arena bounds", target=[5.0, 0.0])
    bad("intersections\\[0\\].turn: expected 'left' or 'right'", intersections=[{"pos": [0, 0], "turn": "up"}])
    bad("walls: at least one wall", walls=[])
    bad("walls\\[0\\]: has 3 entries", walls=[[0, 0, 1]])
    bad("target: not reachable", target=[1.15, 0.0])  # outside the maze's corridors
    (tmp_path / "nan.json").write_text(json.dumps(good).replace('"wall_thickness": 0.01', '"wall_thickness": NaN'))
    with pytest.raises(S.ScenarioError, match="NaN is not allowed"):
        S.load(tmp_path / "nan.json")
    (tmp_path / "dup.json").write_text('{"format": 1, "format": 2}')
    with pytest.raises(S.ScenarioError, match="duplicate key"):
        S.load(tmp_path / "dup.json")
    with pytest.raises(ValueError, match="unknown scenario 'XYZ'"):
        S.family(["XYZ"])

def test_passages_and_turns_on_a_drawn_path():
    sc = khepera_family(["LRL"])[0]
    up = np.stack([np.zeros(40), np.linspace(-0.6, 0.0, 40)], 1)  # the stem, to junction 1
    west = np.stack([np.linspace(0.0, -0.72, 50), np.zeros(50)], 1)  # left, to junction 2
    north = np.stack([np.full(30, -0.72), np.linspace(0.0, 0.3, 30)], 1)  # right
    xy = np.concatenate([up, west, north])
    p = S.passages(sc, xy)
    assert p[0] is not None and p[1] is not None and p[2] is None
    assert p[0][0] < p[0][1] < p[1][0] < p[1][1]
    assert S.turns_taken(sc, xy) == ["left", "right", None]
    wrong = np.concatenate([up, -west * [1, 0] + west * [0, 1]])  # right at junction 1
    assert S.turns_taken(sc, wrong)[0] == "right"


# --- the paper arena (format version 2) ------------------------------------------------------

from rfvjax.tasks.khepera import maze, paper_arena  # noqa: E402

PAPER = paper_arena.family()


def test_paper_arena_is_the_papers_task_with_side_sensors_at_zero():
    assert [sc.name for sc in PAPER] == [sc.name for sc in FAMILY]
    assert [sc.name for sc in maze.family(["LRL"], arena="paper")] == ["LRL"]
    with pytest.raises(ValueError, match="unknown arena"):
        maze.family(arena="maze")
    for sc in PAPER:
        assert PAPER[0].same_walls(sc) and sc.version == 2 and sc.robot == robot.KHEPERA
        assert [t[0].upper() for t in sc.turns] == list(sc.name) and list(sc.lamp_on) == [t == "left" for t in sc.turns]
        gap = np.linalg.norm(sc.lamps[:, None] - sc.intersections[None], axis=-1)
        assert gap.min() > robot.LIGHT_RANGE + robot.RADIUS  # every lamp out of sight at every junction
        assert sc.normaliser_distance == pytest.approx(math.hypot(2.0, 1.6))  # the bounds' diagonal
        assert 1.2 < sc.path_length < sc.normaliser_distance
    # A robot centred on a corridor's centre line reads 0 on every sensor (19 cm free, IR reach 4 cm):
    # along the stem and along J1-J2, whatever its heading along the corridor.
    sc = PAPER[0]
    boxes = robot.wall_boxes(sc.walls, sc.wall_thickness)
    for x, y, th in ((0.0, -0.3, 90.0), (0.0, -0.15, -90.0), (-0.3, 0.0, 180.0), (-0.3, 0.0, 0.0)):
        c, s = math.cos(math.radians(th)), math.sin(math.radians(th))
        rot = np.array([[c, -s], [s, c]])
        xy = np.array([x, y]) + robot.SENSOR_POS @ rot.T
        axis = np.stack([np.cos(robot.SENSOR_DIR + math.radians(th)), np.sin(robot.SENSOR_DIR + math.radians(th))], 1)
        p = robot.proximity(robot.cast(xy, axis, boxes), np, sc.robot)
        assert (p == 0).all(), (x, y, th, p)
    # The same spot in a 12 cm H-tree corridor reads 0.13 on the side sensors.
    ht = FAMILY[0]
    xy = np.array([0.0, -0.3]) + robot.SENSOR_POS @ np.array([[0.0, -1.0], [1.0, 0.0]]).T
    axis = np.stack([np.cos(robot.SENSOR_DIR + math.pi / 2), np.sin(robot.SENSOR_DIR + math.pi / 2)], 1)
    side = robot.proximity(robot.cast(xy, axis, robot.wall_boxes(ht.walls, ht.wall_thickness)))[[0, 5]]
    np.testing.assert_allclose(side, (1 - 0.032 / 0.05) ** 2, atol=1e-9)


def test_version_2_files_round_trip_and_version_1_files_still_load(tmp_path):
    sc = PAPER[2]
    S.save(tmp_path / "v2.json", sc)
    d = json.loads((tmp_path / "v2.json").read_text())
    assert d["version"] == 2 and d["robot"] == {"max_speed": 0.144, "ir_curve": "khepera", "ir_range": 0.04,
                                                 "ir_full": 0.02}
    assert d["target_radius"] == 0.1 and d["normaliser"] == "diagonal"
    back = S.load(tmp_path / "v2.json")
    assert back.same_walls(sc) and back.turns == sc.turns and back.robot == sc.robot
    assert (back.target_radius, back.normaliser) == (sc.target_radius, sc.normaliser)
    np.testing.assert_array_equal(back.target, sc.target)
    # The H-tree's scenarios are written as version 1, and a version-1 file means version 1's settings.
    S.save(tmp_path / "v1.json", FAMILY[2])
    v1 = json.loads((tmp_path / "v1.json").read_text())
    assert v1["version"] == 1 and "robot" not in v1
    old = S.load(tmp_path / "v1.json")
    assert old.version == 1 and old.robot == robot.HTREE and old.target_radius == 0 and old.normaliser == "max_geodesic"
    assert old.normaliser_distance == old.max_distance

    def bad(message, base, **change):
        d = json.loads(json.dumps(base))
        for k, v in change.items():
            if v is None:
                del d[k]
            else:
                d[k] = v
        with pytest.raises(S.ScenarioError, match=message):
            S.from_dict(d)

    bad("unknown key 'robot'", v1, robot=d["robot"])  # version 1 has no robot settings
    bad("missing key 'target_radius'", d, target_radius=None)
    bad("version: expected one of 1, 2, got 3", d, version=3)
    bad("robot.ir_curve: expected one of quadratic, khepera", d, robot=dict(d["robot"], ir_curve="linear"))
    bad("robot: .*ir_full < ir_range", d, robot=dict(d["robot"], ir_full=0.05))
    bad("target_radius: must be >= 0", d, target_radius=-0.1)
    bad("normaliser: expected one of max_geodesic, diagonal", d, normaliser="start")
