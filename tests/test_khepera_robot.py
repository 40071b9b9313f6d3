"""The Khepera sensor model against its references: mj_ray for the ray caster, the documented
proximity and light curves for the sensors."""

import math

import mujoco
import numpy as np
import pytest

from conftest import khepera_family
from rfvjax.tasks.khepera import mjcf, robot

FAMILY = khepera_family()


def test_planar_ray_caster_equals_mj_ray():
    sc = FAMILY[0]
    m = mjcf.model(sc)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    p = rng.uniform(sc.bounds[:2], sc.bounds[2:], (400, 2))
    th = rng.uniform(-np.pi, np.pi, 400)
    v = np.stack([np.cos(th), np.sin(th)], 1)
    t = robot.cast(p, v, robot.wall_boxes(sc.walls, sc.wall_thickness))
    ref = np.array([mujoco.mj_ray(m, d, np.array([*pi, 0.02]), np.array([*vi, 0.0]), None, 1, 1, np.zeros(1, np.int32))
                    for pi, vi in zip(p, v)])
    ref = np.where(ref < 0, np.inf, ref)
    assert np.isfinite(ref).sum() > 300
    np.testing.assert_allclose(t, ref, rtol=0, atol=1e-9)

def test_sensor_curves_match_the_documented_model():
    # Proximity: a C rangefinder facing a wall at known distances, through the documented curve.
    sc = FAMILY[0]
    m = mjcf.model(sc)
    d = mujoco.MjData(m)
    front = 0.055  # face of the wall ahead of J1 (0.06 minus half the thickness)
    for gap in (0.0005, 0.01, 0.025, 0.049, 0.07):
        d.qpos[:] = [0.0, front - 0.0245 - gap, math.pi / 2]  # S2/S3 sit 24.5 mm ahead of the centre
        mujoco.mj_forward(m, d)
        p = robot.proximity(d.sensordata.copy())
        want = max(0.0, 1 - gap / 0.05) ** 2
        assert p[2] == pytest.approx(want, abs=1e-9) and p[3] == pytest.approx(want, abs=1e-9)
    # Light: one lamp in front of a sensor at known distances and angles.
    xy, ax = np.zeros((1, 2)), np.array([[1.0, 0.0]])
    on, vis = np.array([True]), np.array([True])
    for dist, deg, want in ((0.1, 0, 0.6), (0.05, 30, math.cos(math.radians(45)) * 0.8), (0.1, 59, None),
                            (0.1, 61, 0.0), (0.26, 0, 0.0), (0.01, 0, 0.96)):
        lamp = np.array([[dist * math.cos(math.radians(deg)), dist * math.sin(math.radians(deg))]])
        got = robot.light(xy, ax, lamp, on, vis)[0]
        want = math.cos(1.5 * math.radians(deg)) * (1 - dist / 0.25) if want is None else want
        assert got == pytest.approx(want, abs=1e-9)
    assert robot.light(xy, ax, np.array([[0.1, 0.0]]), on, np.array([False]))[0] == 0.0  # hidden
    assert robot.light(xy, ax, np.array([[0.1, 0.0]]), np.array([False]), vis)[0] == 0.0  # off
    two = robot.light(xy, ax, np.array([[0.01, 0.0], [0.02, 0.0]]), np.array([True, True]), np.array([True, True]))
    assert two[0] == 1.0  # clipped


def test_paper_arena_ir_curve_through_a_c_rangefinder():
    # The steep Khepera curve of the paper arena (1 up to 2 cm, 0 from 4 cm), read through MuJoCo's
    # rangefinder with the arena's cutoff; the H-tree keeps its own (the module constants).
    from rfvjax.tasks.khepera import paper_arena

    sc = paper_arena.family(["LLL"])[0]
    m = mjcf.model(sc)
    d = mujoco.MjData(m)
    front = 0.095  # face of J1's front wall (0.1 minus half the thickness)
    for gap, want in ((0.005, 1.0), (0.02, 1.0), (0.025, 0.5 * (1 + math.cos(math.pi / 4))), (0.03, 0.5),
                      (0.039, 0.5 * (1 + math.cos(math.pi * 0.95))), (0.041, 0.0), (0.07, 0.0)):
        d.qpos[:] = [0.0, front - 0.0245 - gap, math.pi / 2]
        mujoco.mj_forward(m, d)
        p = robot.proximity(d.sensordata.copy(), np, sc.robot)
        assert p[2] == pytest.approx(want, abs=1e-9) and p[3] == pytest.approx(want, abs=1e-9), gap
    assert robot.HTREE == robot.Params(robot.MAX_SPEED, "quadratic", robot.IR_RANGE, 0.0)
    assert robot.KHEPERA.max_speed * mjcf.CONTROL_PERIOD == pytest.approx(0.0144)  # Evorobot's 14.4 mm a step
    with pytest.raises(ValueError, match="ir_curve"):
        robot.Params(ir_curve="linear")
    with pytest.raises(ValueError, match="ir_full < ir_range"):
        robot.Params(ir_curve="khepera", ir_range=0.04, ir_full=0.04)
