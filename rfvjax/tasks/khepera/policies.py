"""Hand-written controllers for the light-signal task: baselines, and proof the task is real.

Each is ``policy(inputs (5,) [L, C, R, B, G], memory (2,)) -> (motors (2,), memory)``, for
:func:`rfvjax.tasks.khepera.sim.run_policy`, with ``MEMORY0`` as the initial memory.

* :func:`braitenberg`: obstacle avoidance only (steer away from the nearer side, turn right at
  a wall ahead). It never bumps, but it ignores the lamps.
* :func:`light_memory`: corridor following, a flag set when a lamp is seen, a turn on the spot
  towards the flag's side (left when set) when a wall is ahead, and the flag cleared when the
  turn ends: the behaviour the paper's a-priori rules describe (its Table 3).
* :func:`memoryless`: the same, but the "flag" is the light seen now; the lamp is out of sight
  at the intersection, so it always turns right.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["MEMORY0", "braitenberg", "light_memory", "memoryless"]

MEMORY0 = jnp.zeros((2,), jnp.float32)  # (flag, turning)
LIGHT_SEEN = 0.02  # mean light above which a lamp counts as seen
WALL_AHEAD = 0.1  # front proximity that starts a turn


def braitenberg(x, memory):
    L, C, R = x[0], x[1], x[2]
    s = 2.0 * (L - R) + 3.0 * C
    return jnp.stack([0.5 + s, 0.5 - s]), memory


def _follow(x, memory, remember: bool):
    L, C, R, G = x[0], x[1], x[2], x[4]
    flag, was_turning = memory[0], memory[1] > 0.5
    seen = (G > LIGHT_SEEN).astype(x.dtype)
    flag = jnp.maximum(flag, seen) if remember else seen
    turning = C > WALL_AHEAD
    side = jnp.where(flag > 0.5, 1.0, -1.0)  # +1 = left
    s = 3.0 * (L - R)
    motors = jnp.where(turning, jnp.stack([-side, side]) * 0.6, jnp.stack([1.0 + s, 1.0 - s]))
    flag = jnp.where(was_turning & ~turning, 0.0, flag)  # the turn is over: forget the signal
    return motors, jnp.stack([flag, turning.astype(x.dtype)])


def light_memory(x, memory):
    return _follow(x, memory, True)


def memoryless(x, memory):
    return _follow(x, memory, False)
