"""MJCF for a scenario: box walls, a planar Khepera with wheel-velocity actuators, IR rangefinders.

The robot is a planar body (slide x, slide y, hinge yaw: its ``qpos`` is the pose (x, y,
heading)) with no floor and no gravity. Two velocity actuators on sites at the wheels push along
the heading, so ``ctrl`` is each wheel's ground speed in m/s; a third, with zero gain, is a
lateral damper that stands in for the wheels' grip (no sideways slip). This works in MJX and
matches MuJoCo C, where a wheeled model rolling on a floor needs dt <= 2 ms and costs about 5x
more per simulated second.

Choices made for MJX on CPU (mujoco-mjx 3.17):

* **One physics step per control step**, ``timestep`` = the control period (0.1 s by default):
  every extra substep would multiply the cost of the 400M-step protocol.
* **Euler integration with deadbeat gains**: the wheel gain ``kv``, the yaw inertia and the
  lateral damping are set from the timestep so that one Euler step brings the body exactly to
  the commanded wheel speeds (``2 kv dt / m = 1`` forward, ``2 kv (b/2)^2 dt / I = 1`` in yaw,
  ``c dt / m = 1`` sideways). ``implicitfast`` would allow any gain, but it divides contact
  impulses by ``1 + dt kv / m`` as well, and a stiff wheel servo then drives the robot through
  a wall.
* The collision body is a **sphere** (MJX has no cylinder-box collision) and contacts are
  frictionless (``condim`` 1 on every geom, one constraint row each).
* ``iterations`` 3 and ``ls_iterations`` 5: the defaults make MJX about 30x slower than C
  here; 1 iteration lets robots sink into walls.
* Collision tests and their constraint rows dominate an MJX step when every wall is a
  candidate (32 walls: 18 us of a 27 us robot-step on the 2-core CPU). MJX collides only the
  :data:`MAX_PAIRS` pairs nearest by bounding sphere (``max_geom_pairs``, which C ignores):
  5.8 us. :func:`broadphase_misses` checks that this never drops a wall the robot touches.
  Cutting walls into short boxes ranks pairs better but costs more in kinematics than it saves.
* MJX's rangefinders cost 8 us per robot-step (8 rays against every geom); rfvjax casts the same
  rays itself in 2-D (:func:`robot.cast`, equal to ``mj_ray``) for a fraction of that.
* A ``<material>`` exists because MJX ray casting fails without one. Lamps are sites (rays
  ignore sites), so they neither block light nor trigger proximity sensors.
"""

from __future__ import annotations

import math

from rfvjax.tasks.khepera import robot
from rfvjax.tasks.khepera.scenario import Scenario

__all__ = ["CONTROL_PERIOD", "WALL_HEIGHT", "MASS", "MAX_PAIRS", "xml", "model", "broadphase_misses"]

CONTROL_PERIOD = 0.1  # s; one MuJoCo step per control step
WALL_HEIGHT = 0.04  # m
MASS = 0.08  # kg, about a Khepera I
MAX_PAIRS = 6  # robot-wall pairs MJX collides per step (see broadphase_misses)


def _f(v) -> str:
    return repr(float(v))  # shortest text that reads back exactly; NumPy scalars would print as np.float64(...)


def xml(sc: Scenario, timestep: float = CONTROL_PERIOD, iterations: int = 3, ls_iterations: int = 5,
        rangefinders: bool = True, max_pairs: int = MAX_PAIRS) -> str:
    """The MJCF text of ``sc``'s arena with the robot at its start pose (keyframe ``start``).

    With ``rangefinders`` the eight IR sensors are MuJoCo rangefinders (the native reference);
    the MJX simulation leaves them out and casts the same rays itself (:func:`robot.cast`).
    """
    z = WALL_HEIGHT / 2
    walls = []
    for i, (x0, y0, x1, y1) in enumerate(sc.walls):
        L = math.hypot(x1 - x0, y1 - y0)
        ang = math.degrees(math.atan2(y1 - y0, x1 - x0))
        walls.append(f'    <geom name="wall{i}" type="box" pos="{_f((x0 + x1) / 2)} {_f((y0 + y1) / 2)} {_f(z)}" '
                     f'size="{_f(L / 2)} {_f(sc.wall_thickness / 2)} {_f(z)}" euler="0 0 {_f(ang)}" material="wall"/>')
    lamps = [f'    <site name="lamp{i}" pos="{_f(x)} {_f(y)} {_f(z)}" size="0.01" '
             f'rgba="{"1 .9 0 1" if on else ".5 .5 .5 1"}"/>'
             for i, ((x, y), on) in enumerate(zip(sc.lamps, sc.lamp_on))]
    sensors, ranges = [], []
    for i, (x, y, a) in enumerate(robot.SENSORS):
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        sensors.append(f'      <site name="S{i}" pos="{_f(x / 1000)} {_f(y / 1000)} 0" '
                       f'zaxis="{c:.9f} {s:.9f} 0" size="0.002"/>')
        ranges.append(f'    <rangefinder name="S{i}" site="S{i}" cutoff="{_f(sc.robot.ir_range)}"/>')
    sensor = f"  <sensor>\n{chr(10).join(ranges)}\n  </sensor>" if rangefinders else ""
    half = robot.WHEEL_BASE / 2
    kv = MASS / (2 * timestep)  # deadbeat gains, see the module docstring
    inertia = 2 * kv * half * half * timestep
    lateral = MASS / timestep
    no_slip = f"0 0 {_f(-lateral)}"  # the damper's bias parameters
    x, y, th = sc.start
    return f"""<mujoco model="khepera-{sc.name or 'scenario'}">
  <option timestep="{_f(timestep)}" gravity="0 0 0" integrator="Euler" iterations="{iterations}"
          ls_iterations="{ls_iterations}"/>
  <default><geom condim="1"/></default>
  <custom>
    <numeric name="max_geom_pairs" data="{max_pairs}"/>
    <numeric name="max_contact_points" data="{max_pairs}"/>
  </custom>
  <asset><material name="wall" rgba=".55 .55 .6 1"/></asset>
  <worldbody>
{chr(10).join(walls)}
{chr(10).join(lamps)}
    <site name="target" pos="{_f(sc.target[0])} {_f(sc.target[1])} {_f(z)}" size="0.015" rgba="0 .8 0 1"/>
    <body name="robot" pos="0 0 {_f(z)}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="heading" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{_f(MASS)}" diaginertia="{_f(inertia)} {_f(inertia)} {_f(inertia)}"/>
      <geom name="body" type="sphere" size="{_f(robot.RADIUS)}" rgba=".2 .3 .8 1"/>
      <site name="wheel_left" pos="0 {_f(half)} 0"/>
      <site name="wheel_right" pos="0 {_f(-half)} 0"/>
      <site name="centre" pos="0 0 0"/>
{chr(10).join(sensors)}
    </body>
  </worldbody>
  <actuator>
    <velocity name="left" site="wheel_left" kv="{_f(kv)}" gear="1 0 0 0 0 0"/>
    <velocity name="right" site="wheel_right" kv="{_f(kv)}" gear="1 0 0 0 0 0"/>
    <general name="no_slip" site="centre" gear="0 1 0 0 0 0" gainprm="0" biastype="affine" biasprm="{no_slip}"/>
  </actuator>
{sensor}
  <keyframe><key name="start" qpos="{_f(x)} {_f(y)} {_f(th)}"/></keyframe>
</mujoco>
"""


def model(sc: Scenario, **kw):
    """The compiled ``mujoco.MjModel`` of :func:`xml`."""
    import mujoco

    return mujoco.MjModel.from_xml_string(xml(sc, **kw))


def broadphase_misses(sc: Scenario, k: int = MAX_PAIRS, n: int = 100_000, seed: int = 0) -> float:
    """Fraction of sampled robot positions touching a wall (within 2 mm) where that wall is not
    among the ``k`` pairs MJX's broad phase keeps (nearest by bounding-sphere gap, as
    ``mjx.collision`` ranks them). Positions are uniform in the bounds, kept if they touch."""
    import numpy as np

    from rfvjax.tasks.khepera.geometry import segment_distance

    lo_x, lo_y, hi_x, hi_y = sc.bounds
    p = np.random.default_rng(seed).uniform([lo_x, lo_y], [hi_x, hi_y], (n, 2))
    W = sc.walls
    c = (W[:, :2] + W[:, 2:]) / 2
    half = np.linalg.norm(W[:, 2:] - W[:, :2], axis=1) / 2
    rbound = np.sqrt(half ** 2 + (sc.wall_thickness / 2) ** 2 + (WALL_HEIGHT / 2) ** 2)  # a box's, as MuJoCo sets it
    touch = segment_distance(p, W) - sc.wall_thickness / 2 < robot.RADIUS + 0.002
    keep = touch.any(1)
    if not keep.any() or len(W) <= k:
        return 0.0
    gap = np.linalg.norm(p[keep, None] - c[None], axis=-1) - (rbound + robot.RADIUS)
    top = np.zeros(gap.shape, bool)
    np.put_along_axis(top, np.argsort(gap, axis=1)[:, :k], True, axis=1)
    return float((touch[keep] & ~top).any(1).mean())
