"""Planned runs: a privileged driver that reads its own pose, to measure how much fitness an
arena really allows.

:func:`sim.fitness_bound` is an upper bound that no controller can pass, but it can be loose: on
the H-tree it credits full speed at the best place near the target for every step after
arrival. A bound informs only
when it is compared with what the simulation really allows, so this module drives the robot
along a route it is given (waypoints) in the same MJX closed loop and fitness as the
controllers: ``fitness(planned run) <= true optimum <= fitness_bound``.

The driver is not a controller of the task: it knows its scenario's route and reads its pose,
where an RFV controller reads five sensor values. Each step it turns towards the next waypoint
as far as one step allows and puts the rest of the wheel speed into moving forward
(``t = clip(e / rate, -1, 1)``, ``forward = 1 - |t|``, the largest mean speed that keeps both
wheels in [-1, 1]): so it turns on the spot while the heading error is at least one step's
turn, and it slows so as not to pass a waypoint within one step.

:func:`route_and_shuttle` gives the waypoints: the route's intersections, the target, then back
and forth along the target's corridor. On the H-tree the trial goes on after arrival, and a
robot earns most by driving at full speed along that corridor and turning on the spot at each
end (about 10 steps for half a turn), not by staying at the target.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.tasks.khepera import mjcf, robot
from rfvjax.tasks.khepera.sim import TaskConfig, World, run_driver

__all__ = ["route_and_shuttle", "run_waypoints", "run_waypoints_jit", "REACHED"]

_CFG = TaskConfig()
REACHED = 0.004  # m: a waypoint this close counts as reached


def route_and_shuttle(sc, near: float = -0.01, far: float = 0.7, legs: int = 24) -> np.ndarray:
    """(3 + 1 + legs, 2) waypoints for scenario ``sc``: its intersections, then ``near`` m from
    the target, then ``legs`` legs between ``far`` and ``near`` m from it along the line from the
    target to the last intersection (the target's corridor; a negative distance lies beyond the
    target, towards the corridor's end wall). Without a shuttle (``legs = 0``) the route ends
    at the target. More legs than a trial can drive are harmless: on the H-tree the 500 steps
    end during the third (each takes about 100 steps)."""
    if legs < 0:
        raise ValueError(f"legs must be >= 0, got {legs}")
    target = np.asarray(sc.target, float)
    cross = np.asarray(sc.intersections, float)
    axis = cross[-1] - target
    if not np.linalg.norm(axis) > 0:
        raise ValueError(f"scenario {sc.name!r}: its target lies on its last intersection")
    axis = axis / np.linalg.norm(axis)
    pts = list(cross) + [target + (near if legs else 0.0) * axis]
    for k in range(legs):
        pts.append(target + (far if k % 2 == 0 else near) * axis)
    return np.array(pts)


def run_waypoints(world: World, waypoints, config: TaskConfig = _CFG, key=None):
    """Drives each scenario's robot through its waypoints (E, P, 2) in the closed loop of
    :mod:`.sim` (:func:`.sim.run_driver`: same physics, sensors and fitness; jittable with
    ``config`` static). The robot stops at the last waypoint once it has reached it.

    Returns (fitness (E,), bumped (E,), trajectory dict of (E, T, ...) arrays read before each
    step, as the fitness reads them: ``pose``, ``motors``, ``alive``, ``d`` (normalised geodesic
    distance), ``a`` (largest proximity), ``waypoint`` (index of the one it drives to), and
    ``arrived`` where the arena has arrival).
    """
    E = world.start.shape[0]
    shape = jnp.shape(waypoints)
    if len(shape) != 3 or shape[0] != E or shape[2] != 2 or shape[1] < 1:
        raise ValueError(f"waypoints must be (E, P, 2) with E = {E} scenarios and P >= 1, got {shape}")
    speed = world.settings.robot.max_speed * mjcf.CONTROL_PERIOD  # m per step at full speed
    rate = 2.0 * speed / robot.WHEEL_BASE  # heading change per step, on the spot at full speed
    last = shape[1] - 1

    def drive(env, state):
        # The path rides in the state, one per robot: run_driver runs a lone scenario as two.
        path, w, done = state
        pose = env.d.qpos
        # The waypoint the last move reached is passed (tested here, before the step, so the
        # index recorded with a step is the one it drives to).
        reached = jnp.linalg.norm(path[w] - pose[:2]) < REACHED
        w = jnp.where(reached, jnp.minimum(w + 1, last), w)
        gap = path[w] - pose[:2]
        dist = jnp.linalg.norm(gap)
        done = done | ((w == last) & (dist < REACHED))  # then it stops, not spins on the spot
        err = jnp.arctan2(gap[1], gap[0]) - pose[2]
        err = jnp.arctan2(jnp.sin(err), jnp.cos(err))
        # As far towards the waypoint as one step turns (on the spot when |err| >= rate), the
        # rest of the wheel speed forward: the largest mean speed with both wheels in [-1, 1],
        # and no farther than the waypoint.
        turn = jnp.clip(err / rate, -1.0, 1.0)
        forward = jnp.minimum(1.0 - jnp.abs(turn), dist / speed)
        motors = jnp.where(done, 0.0, jnp.stack([forward - turn, forward + turn]))
        return motors, (path, w, done), (jnp.max(env.prox), w)

    state0 = (jnp.asarray(waypoints, world.start.dtype), jnp.zeros(E, jnp.int32), jnp.zeros(E, bool))
    fit, bumped, traj = run_driver(world, drive, state0, config, key, state_per_scenario=True)
    traj["a"], traj["waypoint"] = traj.pop("extra")
    return fit, bumped, traj


run_waypoints_jit = jax.jit(run_waypoints, static_argnames=("config",))
