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
* :func:`wrong_turn`: :func:`light_memory` with the flag's meaning swapped (always the wrong way).

These are tuned for the H-tree (12 cm corridors, 8 mm steps, quadratic IR curve) and stay as
they were. :func:`for_arena` gives each arena's set: for ``"paper"`` (:mod:`.paper_arena`: 19 cm
corridors, 14.4 mm steps, the steep Khepera IR curve) the same four behaviours with thresholds
and gains for that physics (:data:`PAPER_GAINS`), memory ``(flag, turn steps left, heading)``
(braitenberg: the same rule with larger gains, so that it reacts within the 4 cm the IR reaches):

* the turn at a wall ahead is three steps on the spot at wheel speed 0.9636, which turns the
  deadbeat robot by exactly 90 degrees (the turn rate is ``2 u v_max dt / b``), then one step of
  following that ignores the front reading (one step old, it still sees the wall), and the flag
  is cleared when it ends;
* the robot stops 4-5 cm off the crossing corridor's centre line (its IR reaches 4 cm, a step is
  14.4 mm and readings are one step old), so corridor following steers away from a wall it reads
  (a target heading ``AWAY`` off the corridor's axis, at most ``STEER`` per step) and back to
  the axis once the wall is out of reach, holding the heading it integrated since the last
  turn: in 19 cm corridors the side sensors read 0 near the centre line, so readings alone
  cannot keep it straight.
"""

from __future__ import annotations

import jax.numpy as jnp

import math
import types

__all__ = ["MEMORY0", "braitenberg", "light_memory", "memoryless", "wrong_turn", "for_arena", "PAPER_GAINS"]

MEMORY0 = jnp.zeros((2,), jnp.float32)  # (flag, turning)
LIGHT_SEEN = 0.02  # mean light above which a lamp counts as seen
WALL_AHEAD = 0.1  # front proximity that starts a turn


def braitenberg(x, memory):
    L, C, R = x[0], x[1], x[2]
    s = 2.0 * (L - R) + 3.0 * C
    return jnp.stack([0.5 + s, 0.5 - s]), memory


def _follow(x, memory, remember: bool, wrong: bool = False):
    L, C, R, G = x[0], x[1], x[2], x[4]
    flag, was_turning = memory[0], memory[1] > 0.5
    seen = (G > LIGHT_SEEN).astype(x.dtype)
    flag = jnp.maximum(flag, seen) if remember else seen
    turning = C > WALL_AHEAD
    side = jnp.where(flag > 0.5, 1.0, -1.0) * (-1.0 if wrong else 1.0)  # +1 = left
    s = 3.0 * (L - R)
    motors = jnp.where(turning, jnp.stack([-side, side]) * 0.6, jnp.stack([1.0 + s, 1.0 - s]))
    flag = jnp.where(was_turning & ~turning, 0.0, flag)  # the turn is over: forget the signal
    return motors, jnp.stack([flag, turning.astype(x.dtype)])


def light_memory(x, memory):
    return _follow(x, memory, True)


def memoryless(x, memory):
    return _follow(x, memory, False)



def wrong_turn(x, memory):
    """:func:`light_memory` with the flag's meaning swapped: it turns the wrong way at every
    intersection (what a wrong route scores)."""
    return _follow(x, memory, True, wrong=True)


# --- the paper arena's set (see the module docstring) ----------------------------------------

PAPER_GAINS = {
    "light_seen": 0.02,  # mean light above which a lamp counts as seen (as for the H-tree)
    "wall_ahead": 0.001,  # front proximity that starts a turn: any reading (IR reaches 4 cm)
    "side_wall": 0.01,  # side proximity that counts as a wall to steer away from
    "turn": 0.9636,  # wheel speed of the turn on the spot: 3 steps = 90 degrees
    "turn_steps": 3,
    "away": math.radians(15.0),  # heading off the corridor axis while a side wall is read
    "steer": math.radians(10.0),  # largest heading change per step while following
    "rate": 0.144 * 0.1 / 0.053,  # heading change per step per unit of wheel-speed difference (rad)
    "braitenberg": (0.5, 4.0, 6.0),  # base speed, side gain, front gain (H-tree: 0.5, 2, 3)
}


def _paper_braitenberg(x, memory):
    base, gs, gc = PAPER_GAINS["braitenberg"]
    s = gs * (x[0] - x[2]) + gc * x[1]
    return jnp.stack([base + s, base - s]), memory


def _paper_follow(x, memory, remember: bool, wrong: bool = False):
    g = PAPER_GAINS
    L, C, R, G = x[0], x[1], x[2], x[4]
    flag, left, theta = memory[0], memory[1], memory[2]
    seen = (G > g["light_seen"]).astype(x.dtype)
    flag = jnp.maximum(flag, seen) if remember else seen
    side = jnp.where(flag > 0.5, 1.0, -1.0) * (-1.0 if wrong else 1.0)  # +1 = left
    start = (left == 0) & (C > g["wall_ahead"])
    # The turn's steps, then one step of following: its reading is still the one from the turn.
    left = jnp.where(start, side * (g["turn_steps"] + 1), left)
    spin = jnp.sign(left)
    turning = jnp.abs(left) > 1
    # Corridor following: a target heading away from a wall read on one side, the axis otherwise.
    target = g["away"] * (jnp.where(R > g["side_wall"], 1.0, 0.0) - jnp.where(L > g["side_wall"], 1.0, 0.0))
    dth = jnp.clip(target - theta, -g["steer"], g["steer"])
    diff = dth / g["rate"]  # right wheel minus left wheel
    follow = jnp.stack([1.0 - jnp.maximum(diff, 0.0), 1.0 + jnp.minimum(diff, 0.0)])
    motors = jnp.where(turning, jnp.stack([-spin, spin]) * g["turn"], follow)
    theta = jnp.where(turning, theta, theta + dth)
    left_after = left - spin
    flag = jnp.where((left != 0) & (left_after == 0), 0.0, flag)  # the turn is over: forget the signal
    return motors, jnp.stack([flag, left_after, theta]).astype(x.dtype)


def _paper_light_memory(x, memory):
    return _paper_follow(x, memory, True)


def _paper_memoryless(x, memory):
    return _paper_follow(x, memory, False)


def _paper_wrong_turn(x, memory):
    return _paper_follow(x, memory, True, wrong=True)


_ARENAS = {
    "htree": types.SimpleNamespace(MEMORY0=MEMORY0, braitenberg=braitenberg, light_memory=light_memory,
                                   memoryless=memoryless, wrong_turn=wrong_turn),
    "paper": types.SimpleNamespace(MEMORY0=jnp.zeros((3,), jnp.float32), braitenberg=_paper_braitenberg,
                                   light_memory=_paper_light_memory, memoryless=_paper_memoryless,
                                   wrong_turn=_paper_wrong_turn),
}


def for_arena(arena: str) -> types.SimpleNamespace:
    """The hand-written controllers tuned for an arena (``"paper"`` or ``"htree"``): a namespace
    with ``MEMORY0``, ``braitenberg``, ``light_memory``, ``memoryless`` and ``wrong_turn``."""
    if arena not in _ARENAS:
        raise ValueError(f"unknown arena {arena!r}; expected one of {', '.join(_ARENAS)}")
    return _ARENAS[arena]
