"""The simulated Khepera I: geometry, motors and the sensor model (paper section 5.2).

Facts from the Khepera I and Olivier Michel's Khepera simulator, used as given:

* Round body, 55 mm across; two wheels 53 mm apart. Motor speed -10 .. 10 units, one unit being
  8 mm/s, so full speed is 0.08 m/s.
* Eight infrared sensors (x forward, y left, mm; direction in degrees)::

      S0 (9.5, 23, +90)  S1 (18, 17.5, +45)  S2 (24.5, 5.5, 0)  S3 (24.5, -5.5, 0)
      S4 (18, -17.5, -45)  S5 (9.5, -23, -90)  S6 (-23, -9.5, 180)  S7 (-23, 9.5, 180)

  Each reads proximity (reflected IR, reach about 5 cm, strongly nonlinear) and ambient light.

The model here, every reading normalised to [0, 1]:

* **Proximity** ``p(r) = (1 - r / 0.05)^2`` for a wall ``r`` metres along the sensor's axis
  (one ray per sensor, as a MuJoCo ``rangefinder`` casts it), 0 beyond: 1 = touching. The square makes
  the reading fall steeply, as the real sensor's does.
* **Light** ``l = sum over lamps that are on and not hidden behind a wall of
  cos(1.5 alpha) (1 - dist / 0.25)``, clipped to [0, 1], for lamps within 25 cm of the sensor
  and within 60 degrees of its axis (``alpha`` is the angle between them; ``cos(1.5 alpha)``
  reaches 0 at 60 degrees): 1 = bright. Whether a wall hides a lamp is one ray from the robot's
  centre to the lamp, shared by the eight sensors.
* **Controller inputs** (the paper's five): mean proximity of the two left (S0, S1), two front
  (S2, S3), two right (S4, S5) and two back (S6, S7) sensors, and mean light over all eight.
* **Motors**: the two controller outputs, clipped to [-1, 1], are the wheel speeds as a fraction
  of full speed (1 = 10 units forward).

Per-arena settings (:class:`Params`): the full speed and the proximity curve belong to an arena's
scenarios (scenario files of version 2 carry them), not to this module. :data:`HTREE` is the model
above (the module constants, used by the H-tree family and by every version-1 scenario file);
:data:`KHEPERA` is the model of the paper arena (:mod:`.paper_arena` gives the sources):

* full speed 0.144 m/s (Evorobot's Khepera, 14.4 mm per 0.1 s step);
* the real sensor's steep curve ``p(r) = 1`` up to ``ir_full`` = 2 cm, a half cosine down to 0
  at ``ir_range`` = 4 cm, 0 beyond (0.85 at 2.5 cm, 0.5 at 3 cm, 0.15 at 3.5 cm).

Functions take an array module ``xp`` (NumPy or jax.numpy) so that the JAX simulation and the
native-MuJoCo reference share one definition.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rfvjax.ordered import fmean, fsum

__all__ = ["Params", "HTREE", "KHEPERA", "IR_CURVES", "wall_boxes", "box_frame", "cast", "RADIUS", "WHEEL_BASE",
           "MAX_SPEED", "IR_RANGE", "LIGHT_RANGE", "LIGHT_HALF_ANGLE",
           "SENSORS", "SENSOR_POS", "SENSOR_DIR", "proximity", "light", "inputs", "INPUT_NAMES"]

RADIUS = 0.0275  # body radius, m
WHEEL_BASE = 0.053  # distance between the wheels, m
MAX_SPEED = 0.08  # full speed, 10 units of 8 mm/s, m/s
IR_RANGE = 0.05  # proximity reach, m
LIGHT_RANGE = 0.25  # a lamp farther than this is not seen, m
LIGHT_HALF_ANGLE = math.radians(60.0)

# (x, y) in mm and direction in degrees, robot frame (x forward, y left).
SENSORS = ((9.5, 23.0, 90.0), (18.0, 17.5, 45.0), (24.5, 5.5, 0.0), (24.5, -5.5, 0.0),
           (18.0, -17.5, -45.0), (9.5, -23.0, -90.0), (-23.0, -9.5, 180.0), (-23.0, 9.5, 180.0))
SENSOR_POS = np.array([(x / 1000, y / 1000) for x, y, _ in SENSORS])  # (8, 2) m
SENSOR_DIR = np.radians([a for _, _, a in SENSORS])  # (8,) rad
INPUT_NAMES = ("L", "C", "R", "B", "G")
IR_CURVES = ("quadratic", "khepera")


@dataclasses.dataclass(frozen=True)
class Params:
    """The robot settings that differ between arenas (hashable: the simulation compiles them in).

    Attributes:
      max_speed: full wheel speed, m/s (motor command 1).
      ir_curve: ``"quadratic"``: ``(1 - r / ir_range)^2``; ``"khepera"``: 1 up to ``ir_full``,
        a half cosine down to 0 at ``ir_range`` (see the module docstring).
      ir_range: distance at which proximity reaches 0 (the rangefinders' cutoff), m.
      ir_full: ``"khepera"`` only: distance up to which proximity reads 1, m.
    """

    max_speed: float = MAX_SPEED
    ir_curve: str = "quadratic"
    ir_range: float = IR_RANGE
    ir_full: float = 0.0

    def __post_init__(self):
        if self.ir_curve not in IR_CURVES:
            raise ValueError(f"ir_curve: expected one of {', '.join(IR_CURVES)}, got {self.ir_curve!r}")
        if not (self.max_speed > 0 and self.ir_range > 0 and 0 <= self.ir_full < self.ir_range):
            raise ValueError("robot settings need max_speed > 0, ir_range > 0 and 0 <= ir_full < ir_range")


HTREE = Params()  # the module constants: the H-tree family and every version-1 scenario
KHEPERA = Params(max_speed=0.144, ir_curve="khepera", ir_range=0.04, ir_full=0.02)  # the paper arena


def proximity(reading, xp=np, params: Params = HTREE):
    """Normalised proximity from distances along the sensor axes (m; a miss is ``inf`` or, as a
    MuJoCo rangefinder reports it, negative): (8,) -> (8,), with ``params``' curve."""
    R = params.ir_range
    r = xp.where(reading < 0, R, xp.minimum(reading, R))
    if params.ir_curve == "quadratic":
        return (1.0 - r / R) ** 2
    x = xp.clip((r - params.ir_full) / (R - params.ir_full), 0.0, 1.0)
    return 0.5 * (1.0 + xp.cos(math.pi * x))


def light(sensor_xy, sensor_dir, lamps, lamp_on, visible, xp=np):
    """Normalised ambient light of each sensor.

    Args (any leading batch axes, shared by all arguments):
      sensor_xy: (..., S, 2) sensor positions, world frame.
      sensor_dir: (..., S, 2) unit sensor axes, world frame.
      lamps: (..., N, 2) lamp positions. lamp_on: (..., N) bool. visible: (..., N) bool, not
        hidden by a wall.

    Returns:
      (..., S) light readings in [0, 1].
    """
    v = lamps[..., None, :, :] - sensor_xy[..., :, None, :]  # (..., S, N, 2)
    # Fixed-order sums (rfvjax.ordered): a robot's readings must not depend on its batch.
    dist = xp.sqrt(fsum(v * v, -1, xp))
    cos = fsum(v * sensor_dir[..., :, None, :], -1, xp) / xp.maximum(dist, 1e-9)
    alpha = xp.arccos(xp.clip(cos, -1.0, 1.0))
    gain = xp.where(alpha < LIGHT_HALF_ANGLE, xp.cos(1.5 * alpha), 0.0) * xp.maximum(0.0, 1.0 - dist / LIGHT_RANGE)
    return xp.clip(fsum(xp.where((lamp_on & visible)[..., None, :], gain, 0.0), -1, xp), 0.0, 1.0)


def inputs(prox, lum, xp=np):
    """The paper's five controller inputs [L, C, R, B, G] from (8,) proximity and light readings."""
    pairs = fmean(prox.reshape(prox.shape[:-1] + (4, 2)), -1, xp)
    return xp.concatenate([pairs, fmean(lum, -1, xp)[..., None]], axis=-1)


def wall_boxes(walls, thickness):
    """Wall centre lines (W, 4) -> (centre (W, 2), unit axis (W, 2), half sizes (W, 2)) of the
    boxes the MJCF builds: half-length along the line, half the thickness across it."""
    walls = np.asarray(walls, np.float64)
    a, b = walls[:, :2], walls[:, 2:]
    L = np.linalg.norm(b - a, axis=1)
    return (a + b) / 2, (b - a) / L[:, None], np.stack([L / 2, np.full_like(L, thickness / 2)], 1)


def box_frame(vec, u, xp=np):
    """Vectors ``vec`` (..., W, 2) in each wall box's frame: axis 0 along the wall (its unit
    direction ``u``, (W, 2)), axis 1 across it (``u`` rotated by +90 degrees)."""
    return xp.stack([vec[..., 0] * u[:, 0] + vec[..., 1] * u[:, 1], -vec[..., 0] * u[:, 1] + vec[..., 1] * u[:, 0]], -1)


def cast(origin, direction, boxes, xp=np):
    """Planar ray casting against wall boxes (the walls are vertical boxes and every ray runs at
    mid-height, so the 3-D ray test reduces to 2-D slabs).

    Args:
      origin: (R, 2) ray origins. direction: (R, 2) ray directions (any length).
      boxes: :func:`wall_boxes` of the walls.

    Returns:
      (R,) smallest t >= 0 with ``origin + t direction`` on a wall surface, ``inf`` when the ray
      misses every wall: for unit directions, the distance in metres.
    """
    c, u, h = boxes
    o = box_frame(origin[:, None, :] - c[None], u, xp)  # (R, W, 2)
    v = box_frame(direction[:, None, :], u, xp)
    parallel = xp.abs(v) < 1e-12
    inv = 1.0 / xp.where(parallel, 1.0, v)
    t1, t2 = (-h - o) * inv, (h - o) * inv
    inside_slab = xp.abs(o) <= h
    lo = xp.where(parallel, xp.where(inside_slab, -xp.inf, xp.inf), xp.minimum(t1, t2))
    hi = xp.where(parallel, xp.where(inside_slab, xp.inf, -xp.inf), xp.maximum(t1, t2))
    t_in, t_out = xp.max(lo, axis=-1), xp.min(hi, axis=-1)
    hit = (t_out >= t_in) & (t_out >= 0)
    # From inside a box the ray hits its far side, as MuJoCo's mj_ray does.
    t = xp.where(hit, xp.where(t_in >= 0, t_in, t_out), xp.inf)
    return xp.min(t, axis=-1)
