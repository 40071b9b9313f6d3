"""Planned runs: a privileged driver that reads its own pose, to measure how much fitness an
arena really allows.

:func:`sim.fitness_bound` is an upper bound that no controller can pass, but it can be loose: on
the H-tree it credits full speed at d = 0 for every step after arrival. A bound informs only
when it is compared with what the simulation really allows, so this module drives the robot
along a route it is given (waypoints) in the same MJX closed loop and fitness as the
controllers: ``fitness(planned run) <= true optimum <= fitness_bound``.

The driver is not a controller of the task: it knows its scenario's route and reads its pose,
where an RFV controller reads five sensor values. Each step it turns towards the next waypoint
as far as one step allows and puts the rest of the wheel speed into moving forward
(``t = clip(e / rate, -1, 1)``, ``forward = 1 - |t|``, the largest mean speed that keeps both
wheels in [-1, 1]); it turns on the spot when the heading error is larger than ``SPIN``, and
slows so as not to pass a waypoint within one step.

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
from rfvjax.tasks.khepera.sim import TaskConfig, World, _init_env, _loop, _scenario_keys, _typed

__all__ = ["route_and_shuttle", "run_waypoints", "run_waypoints_jit", "SPIN", "REACHED"]

_CFG = TaskConfig()
SPIN = 0.6  # rad: a larger heading error turns on the spot
REACHED = 0.004  # m: a waypoint this close counts as reached


def route_and_shuttle(sc, near: float = -0.01, far: float = 0.7, legs: int = 24) -> np.ndarray:
    """(3 + 1 + legs, 2) waypoints for scenario ``sc``: its intersections, then ``near`` m from
    the target, then ``legs`` legs between ``far`` and ``near`` m from it along the line from the
    target to the last intersection (the target's corridor; a negative distance lies beyond the
    target, towards the corridor's end wall). Without a shuttle (``legs = 0``) the route ends
    at the target."""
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
    :mod:`.sim` (same physics, sensors and fitness; jittable with ``config`` static).

    Returns (fitness (E,), bumped (E,), trajectory dict of (E, T, ...) arrays read before each
    step, as the fitness reads them: ``pose``, ``motors``, ``alive``, ``d`` (normalised geodesic
    distance) and ``a`` (largest proximity)). The robot stays at the last waypoint once it has
    reached it.
    """
    E = world.start.shape[0]
    shape = jnp.shape(waypoints)
    if len(shape) != 3 or shape[0] != E or shape[2] != 2 or shape[1] < 1:
        raise ValueError(f"waypoints must be (E, P, 2) with E = {E} scenarios and P >= 1, got {shape}")
    speed = world.settings.robot.max_speed * mjcf.CONTROL_PERIOD  # m per step at full speed
    rate = 2.0 * speed / robot.WHEEL_BASE  # heading change per step, on the spot at full speed
    sid = jnp.arange(E, dtype=jnp.int32)
    env0 = jax.vmap(lambda s, k: _init_env(world, config, s, k))(sid, _scenario_keys(_typed(key), sid, E))
    _, advance = _loop(world, config, True)
    waypoints = jnp.asarray(waypoints, env0.d.qpos.dtype)
    last = waypoints.shape[1] - 1

    def one(env, w, path):
        pose = env.d.qpos
        gap = path[w] - pose[:2]
        dist = jnp.linalg.norm(gap)
        err = jnp.arctan2(gap[1], gap[0]) - pose[2]
        err = jnp.arctan2(jnp.sin(err), jnp.cos(err))
        turn = jnp.clip(err / rate, -1.0, 1.0)
        forward = jnp.where(jnp.abs(err) > SPIN, 0.0, jnp.minimum(1.0 - jnp.abs(turn), dist / speed))
        a = jnp.max(env.prox)
        env, rec = advance(env, jnp.stack([forward - turn, forward + turn]))
        reached = jnp.linalg.norm(path[w] - env.d.qpos[:2]) < REACHED
        return env, jnp.where(reached, jnp.minimum(w + 1, last), w), rec[:4] + (a,)

    def body(carry, _):
        env, w, rec = jax.vmap(one)(*carry, waypoints)
        return (env, w), rec

    (envT, _), recs = jax.lax.scan(body, (env0, jnp.zeros(E, jnp.int32)), None, length=config.steps)
    traj = dict(zip(("pose", "motors", "alive", "d", "a"), (jnp.moveaxis(r, 0, 1) for r in recs)))
    return envT.acc / config.steps, ~envT.alive, traj


run_waypoints_jit = jax.jit(run_waypoints, static_argnames=("config",))
