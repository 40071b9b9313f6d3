"""The same robots in native MuJoCo C: the trusted reference for the MJX simulation and the
baseline of ``benchmarks/bench_khepera.py``.

:class:`NativeRobots` steps many robots at once with ``mujoco.batch.Batch`` (C, on a thread
pool) on the MJCF of :mod:`.mjcf`, with MuJoCo's own ``rangefinder`` sensors for proximity.
Light, the fitness terms and the loop's timing follow :mod:`.sim` exactly (NumPy, float64):
readings are those ``mj_step`` computed at the start of the last step, a bump is any contact
(C creates contacts only for penetrating geoms, margin 0), fitness stops at the first bump, and
with a ``target_radius`` arrival ends the trial as in :mod:`.sim` (robot parked, 1 per step left).
"""

from __future__ import annotations

import numpy as np

from rfvjax.tasks.khepera import mjcf, robot
from rfvjax.tasks.khepera.geometry import geodesic
from rfvjax.tasks.khepera.scenario import Scenario, stack_lamps

__all__ = ["NativeRobots"]


class NativeRobots:
    """A batch of robots, robot ``i`` on ``scenarios[i]`` (which must share walls).

    Example::

        env = NativeRobots(scenarios)        # one robot per scenario
        x = env.reset()                      # (B, 5) inputs [L, C, R, B, G]
        for t in range(500):
            x = env.step(motors)             # motors (B, 2) in [-1, 1]
        env.fitness                          # (B,) accumulated / steps so far
    """

    def __init__(self, scenarios: list[Scenario], nthread: int = 1, **mjcf_kw):
        import mujoco
        from mujoco.batch import Batch

        self.scenarios = list(scenarios)
        first = self.scenarios[0]
        if any(not first.same_walls(sc) for sc in self.scenarios):
            raise ValueError("all scenarios of a NativeRobots batch must share walls")
        self.model = mjcf.model(first, rangefinders=True, **mjcf_kw)
        self.batch = Batch(self.model, nsim=len(self.scenarios), nthread=nthread)
        self._qpos, self._qvel, self._ctrl = (self.batch.bind(k) for k in ("qpos", "qvel", "ctrl"))
        self._sens, self._ncon = self.batch.bind("sensordata"), self.batch.bind("ncon")
        self._site_xpos, self._site_xmat = self.batch.bind("site_xpos"), self.batch.bind("site_xmat")
        name = lambda n: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
        self._centre, self._sensors = name("centre"), [name(f"S{i}") for i in range(8)]
        self._boxes = robot.wall_boxes(first.walls, first.wall_thickness)
        self._lamps, self._on = stack_lamps(self.scenarios)
        self._dmax = np.array([sc.normaliser_distance for sc in self.scenarios])
        if any(sc.robot != first.robot or sc.target_radius != first.target_radius for sc in self.scenarios):
            raise ValueError("all scenarios of a NativeRobots batch must share robot settings and target_radius")
        self.params, self._radius = first.robot, first.target_radius
        self._target = np.stack([sc.target for sc in self.scenarios])
        # Robots grouped by scenario object, so that each distance field is sampled once a step.
        ids = {}
        for i, sc in enumerate(self.scenarios):
            ids.setdefault(id(sc), (sc, []))[1].append(i)
        self._groups = [(sc, np.array(rows)) for sc, rows in ids.values()]

    def reset(self) -> np.ndarray:
        """Puts every robot at its start, computes its first readings; returns inputs (B, 5)."""
        self.batch.reset()
        self._qpos[:] = np.stack([sc.start for sc in self.scenarios])
        self._qvel[:] = 0.0
        self.batch.forward()
        self.t = 0
        self.acc = np.zeros(len(self.scenarios))
        self.alive = self._ncon == 0
        self.arrived = np.zeros(len(self.scenarios), bool)
        return self._read()

    def _read(self) -> np.ndarray:
        self.prox = robot.proximity(np.asarray(self._sens, np.float64), np, self.params)
        xy = self._site_xpos[:, self._sensors, :2]
        axis = self._site_xmat[:, self._sensors].reshape(-1, 8, 3, 3)[..., :2, 2]
        centre = self._site_xpos[:, self._centre, None, :2]
        vec = self._lamps - centre  # (B, N, 2)
        seen = robot.cast(np.broadcast_to(centre, vec.shape).reshape(-1, 2), vec.reshape(-1, 2), self._boxes) >= 1.0
        self.lum = robot.light(xy, axis, self._lamps, self._on, seen.reshape(self._on.shape))
        self.inputs = robot.inputs(self.prox, self.lum)
        return self.inputs

    def step(self, motors: np.ndarray) -> np.ndarray:
        """One control step: fitness terms, wheel commands, one ``mj_step``; returns new inputs."""
        motors = np.clip(np.asarray(motors, np.float64), -1.0, 1.0)
        xy = np.array(self._qpos[:, :2])
        d = np.empty(len(xy))
        for sc, rows in self._groups:
            d[rows] = geodesic(sc, xy[rows])
        d = np.clip(d / self._dmax, 0.0, 1.0)
        v = np.clip(motors.mean(axis=1), 0.0, 1.0)
        term = v * (1 - self.prox.max(axis=1)) * (1 - d)
        if self._radius > 0:
            near = np.sum((xy - self._target) ** 2, axis=1) <= self._radius ** 2
            self.arrived |= self.alive & near
            term = np.where(self.arrived, 1.0, term)
            motors = np.where(self.arrived[:, None], 0.0, motors)
        self.acc += np.where(self.alive, term, 0.0)
        self._ctrl[:, :2] = motors * self.params.max_speed
        self._ctrl[:, 2] = 0.0
        self.batch.step()
        self.alive &= (self._ncon == 0) | self.arrived
        self.t += 1
        return self._read()

    @property
    def pose(self) -> np.ndarray:
        return np.array(self._qpos)

    @property
    def fitness(self) -> np.ndarray:
        return self.acc / max(self.t, 1)
