"""Populations of Khepera robots in MuJoCo MJX, driven by RFV controllers, and the paper's fitness.

Fitness (paper section 5.2, maximised, in [0, 1])::

    fitness = 1 / (e s) sum_scenarios sum_t v(t) (1 - a(t)) (1 - d(t))

with these normalisations:

* ``v(t)``: forward speed from both motors, ``clip((m_left + m_right) / 2, 0, 1)`` of the
  commands as fractions of full speed (turning on the spot or reversing earns nothing).
* ``a(t)``: the largest of the eight normalised proximity readings (1 = touching).
* ``d(t)``: geodesic distance from the robot to the target through the corridors, divided by
  the largest such distance in the maze (:attr:`Scenario.max_distance`), so it lies in [0, 1]
  and a wrong turn leads away from the target. (Dividing by the start's distance instead would
  make ``d(0) = 1`` and cap any controller near 0.6; the paper's best of 0.87 implies a
  normaliser well above the start's distance.)
  Version-2 scenarios may divide by the arena's diagonal instead
  (:attr:`Scenario.normaliser_distance <rfvjax.tasks.khepera.scenario.Scenario.normaliser_distance>`).
* Accumulation stops after the first bump (the robot's sphere penetrates a wall: an MJX
  contact with ``dist < 0``) or after ``s`` steps.
* **Arrival** (scenarios with ``target_radius`` > 0, the paper arena): the first step at which
  the robot, not bumped, has its centre within ``target_radius`` of the target ends the trial.
  That step and every one left are credited at the per-step maximum 1 (v = 1, a = 0, d = 0), the
  robot is parked (motors 0) and later contacts no longer count as bumps. Scenarios without a
  radius (the H-tree) run exactly as before.

Robot settings (full speed, proximity curve) are per arena (:class:`rfvjax.tasks.khepera.robot.Params`),
carried by the scenarios into the world as a static part (:class:`Settings`): the compiled
program bakes them in as constants, as it did the module constants.

Timing: a control step is one MuJoCo step of 0.1 s (:mod:`.mjcf`). Sensors are read where
``mj_step`` computes them, at the start of a physics step, so the controller acts on readings
one control period old, exactly as a native MuJoCo loop would. 500 steps are 50 s: the
shortest route is 2.1 m, 26 s at full speed.

Layout: a population of P controllers runs on E scenarios as one batch of P x E robots (robot
``b`` is controller ``b // E`` on scenario ``b % E``); MJX is vmapped over the batch and the
controllers' inference runs in the same ``lax.scan`` (:func:`rfvjax.controller.population_closed_loop`).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax import xla
from rfvjax.controller import Controller, ControllerSpec, population_closed_loop, population_outcome
from rfvjax.ordered import first, fmean, fsum, twice
from rfvjax.tasks.khepera import mjcf, robot
from rfvjax.tasks.khepera.bound import fitness_bound  # re-exported: sim.fitness_bound is the public name
from rfvjax.tasks.khepera.geometry import bilinear
from rfvjax.tasks.khepera.scenario import stack_lamps

__all__ = ["TaskConfig", "Settings", "World", "Env", "make_world", "make_spec", "contact_distances", "evaluate",
           "fitness_fn", "run_policy", "run_driver", "Evaluation", "evaluate_jit", "run_policy_jit", "fitness_bound",
           "simulator_sensor_noise", "simulator_motor_noise"]


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Static settings of an evaluation (hashable: jit treats it as a constant).

    Attributes:
      steps: control steps per scenario (the paper's s = 500).
      sensor_noise: std of Gaussian noise added to every normalised reading (0 = off). Ours.
      motor_noise: std of Gaussian noise added to both motor commands (0 = off). Ours.
      simulator_noise: the noise of the simulator the paper used (Michel's Khepera Simulator
        2.0, :func:`simulator_sensor_noise` and :func:`simulator_motor_noise`): uniform and
        mostly multiplicative, on every reading and every move. Applied before the Gaussian
        noise above when both are on.
    """

    steps: int = 500
    sensor_noise: float = 0.0
    motor_noise: float = 0.0
    simulator_noise: bool = False

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not (self.sensor_noise >= 0 and self.motor_noise >= 0):
            raise ValueError("sensor_noise and motor_noise must be >= 0")

    @property
    def noisy(self) -> bool:
        return self.sensor_noise > 0 or self.motor_noise > 0 or self.simulator_noise

    def without_noise(self) -> TaskConfig:
        """The same evaluation with every kind of noise off."""
        return dataclasses.replace(self, sensor_noise=0.0, motor_noise=0.0, simulator_noise=False)


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Settings:
    """The static part of a :class:`World`, shared by its scenarios: robot settings and whether
    arrival ends a trial. A pytree without leaves: jit compiles it in as constants."""

    robot: robot.Params = robot.HTREE
    arrival: bool = False


class World(NamedTuple):
    """The MJX model of the shared arena and the per-scenario data (leading axis E)."""

    mx: object  # mjx.Model
    start: jax.Array  # (E, 3) x, y, heading
    lamps: jax.Array  # (E, N, 2)
    lamp_on: jax.Array  # (E, N) bool
    origin: jax.Array  # (E, 2) of the distance raster
    field: jax.Array  # (E, H, W) geodesic distance to the target, m
    max_distance: jax.Array  # (E,) normaliser of d(t), m
    # (E,) its reciprocal, as data: d(t) is a multiplication by it. A division by a gathered
    # max_distance was constant-folded into another operation for small batches only (other bits).
    inv_max_distance: jax.Array
    site_ids: jax.Array  # (9,) int32: the robot's centre site, then sensor sites S0..S7
    boxes: tuple  # robot.wall_boxes of the shared walls: centres, axes, half sizes, each (W, 2)
    target: jax.Array  # (E, 2)
    target_radius2: jax.Array  # (E,) squared arrival radius, m^2 (used when settings.arrival)
    settings: Settings = Settings()


class Env(NamedTuple):
    """One robot's state in the closed loop."""

    d: object  # mjx.Data
    sid: jax.Array  # () int32 scenario index
    alive: jax.Array  # () bool: no bump yet
    acc: jax.Array  # () accumulated fitness terms
    prox: jax.Array  # (8,) normalised proximity, as the controller will see it
    lum: jax.Array  # (8,) normalised light
    key: jax.Array  # typed PRNG key (used only with noise)
    arrived: jax.Array  # () bool: the trial ended on arrival (only with settings.arrival)


class Evaluation(NamedTuple):
    fitness: jax.Array  # (P,) mean over scenarios
    per_scenario: jax.Array  # (P, E)
    bumped: jax.Array  # (P, E) bool
    trajectory: dict | None  # with record=True: arrays (P, E, T, ...), see :func:`evaluate`


# The World fields with an E (scenario) axis.
_PER_SCENARIO = ("start", "lamps", "lamp_on", "origin", "field", "max_distance", "inv_max_distance", "target",
                 "target_radius2")
_ROBOT_BODY = 1  # the robot is the first body after the world (checked in make_world)


def make_spec(capacity: int = 32, refactor_every: int = 64,
              out_of_hull: str = ControllerSpec.out_of_hull) -> ControllerSpec:
    """The paper's controller shape: 5 inputs [L, C, R, B, G] in [0, 1], 2 motors, 1 internal unit."""
    return ControllerSpec(n_inputs=5, n_outputs=2, n_internal=1, capacity=capacity, input_low=(0.0,) * 5,
                          input_high=(1.0,) * 5, refactor_every=refactor_every, out_of_hull=out_of_hull)


def make_world(scenarios, dtype=jnp.float32, **mjcf_kw) -> World:
    """Builds the MJX model of the scenarios' shared arena and stacks their data.

    All scenarios must have the same walls, bounds, robot settings and arrival rule (one model
    serves them all, as in the generated families); lamps are padded with lamps that are off.

    Warns when jax did not start under :func:`rfvjax.xla.configure`'s settings: ``mjx.step``
    then rounds differently, and a robot's path is chaotic, so a rule file can score far from
    the figure the commands gave it (up to 0.11 measured on the paper arena's 10 x 200 bests).
    """
    from mujoco import mjx

    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("make_world needs at least one scenario")
    if not xla.is_deterministic():
        warnings.warn("jax did not start under rfvjax's XLA settings, so MJX rounds differently and a controller's "
                      "fitness can differ from the commands' figures (a robot's path is chaotic): call "
                      "rfvjax.xla.configure() before jax creates any array", stacklevel=2)
    first = scenarios[0]
    for sc in scenarios[1:]:
        if not first.same_walls(sc) or sc.bounds != first.bounds:
            raise ValueError(f"scenarios evaluated together must share walls and bounds: {sc.name!r} differs "
                             f"from {first.name!r}")
        if sc.robot != first.robot or (sc.target_radius > 0) != (first.target_radius > 0):
            raise ValueError(f"scenarios evaluated together must share robot settings and the arrival rule: "
                             f"{sc.name!r} differs from {first.name!r}")
    miss = mjcf.broadphase_misses(first, mjcf_kw.get("max_pairs", mjcf.MAX_PAIRS), n=20_000)
    if miss > 0:
        raise ValueError(f"MJX's broad phase would drop a touching wall at {miss:.2%} of positions in this arena; "
                         "pass a larger max_pairs")
    m = mjcf.model(first, rangefinders=False, **mjcf_kw)
    mx = mjx.put_model(m)
    lamps, on = stack_lamps(scenarios)
    fields = [sc.distance_field for sc in scenarios]
    f = lambda a: jnp.asarray(np.asarray(a), dtype)  # noqa: E731
    return World(mx=mx, start=f([sc.start for sc in scenarios]), lamps=f(lamps), lamp_on=jnp.asarray(on),
                 origin=f([o for o, _ in fields]), field=f([fl for _, fl in fields]),
                 max_distance=f([sc.normaliser_distance for sc in scenarios]),
                 inv_max_distance=f([1.0 / sc.normaliser_distance for sc in scenarios]),
                 site_ids=jnp.asarray(_site_ids(m), jnp.int32),
                 boxes=tuple(f(a) for a in robot.wall_boxes(first.walls, first.wall_thickness)),
                 target=f([sc.target for sc in scenarios]),
                 target_radius2=f([sc.target_radius ** 2 for sc in scenarios]),
                 settings=Settings(robot=first.robot, arrival=first.target_radius > 0))


def _site_ids(m):
    import mujoco

    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot") != _ROBOT_BODY:
        raise AssertionError("the robot must be body 1 of the generated MJCF")
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in ["centre"] + [f"S{i}" for i in range(8)]]


def contact_distances(d) -> jax.Array:
    """Signed distances of the MJX contact slots (ncon,); < 0 means penetration.

    In mujoco-mjx 3.17 contacts live under the private ``Data._impl.contact``; this is the one
    place that reads them (a test fails loudly if the layout changes). Every slot is a robot-wall
    pair here (walls are static, so they never collide with each other).
    """
    return d._impl.contact.dist


def _geodesic(world: World, sid, xy):
    return bilinear(world.origin[sid], world.field[sid], xy, jnp)


def _sense(world: World, config: TaskConfig, d, sid, key):
    """(prox (8,), light (8,), key) from a Data whose derived fields are up to date."""
    ids = world.site_ids
    xy = d.site_xpos[ids[1:], :2]
    axis = d.site_xmat[ids[1:]].reshape(8, 3, 3)[:, :2, 2]
    centre = d.site_xpos[ids[0], :2]
    lamps = world.lamps[sid]
    # One batch of rays: the eight IR axes (unit length, so t is metres), then the robot's centre
    # to each lamp (t in units of that distance: a wall before t = 1 hides the lamp).
    t = robot.cast(jnp.concatenate([xy, jnp.broadcast_to(centre, lamps.shape)]),
                   jnp.concatenate([axis, lamps - centre]), world.boxes, jnp)
    prox = robot.proximity(t[:8], jnp, world.settings.robot)
    lum = robot.light(xy, axis, lamps, world.lamp_on[sid], t[8:] >= 1.0, jnp)
    if config.simulator_noise:
        key, k = jax.random.split(key)
        prox, lum = simulator_sensor_noise(k, prox, lum)
    if config.sensor_noise > 0:
        key, k = jax.random.split(key)
        noise = config.sensor_noise * jax.random.normal(k, (2, 8), prox.dtype)
        prox, lum = jnp.clip(prox + noise[0], 0, 1), jnp.clip(lum + noise[1], 0, 1)
    return prox, lum, key


# Michel's Khepera Simulator 2.0 (the simulator the paper cites), read from its source robot.c
# (IRSensorDistanceValue, IRSensorLightValue, SolveEffectors; 1995-96). Its readings are raw
# integers: proximity 0..1023 (1023 = touching), light 500 (dark) down to 50 (brightest).
# rfvjax's normalised readings map onto them as proximity = raw / 1023, light = (500 - raw) / 450.
SIM_IR_FULL_SCALE = 1023.0
SIM_IR_FLOOR = 7  # raw proximity below this reads a uniform integer in 0..6: the idle sensor's flicker
SIM_IR_GAIN = 0.10  # otherwise the raw value is scaled by a uniform factor in [0.9, 1.1), capped at 1023
SIM_LIGHT_DARK, SIM_LIGHT_SPAN = 500.0, 450.0
SIM_LIGHT_GAIN = 0.05  # the raw light value is scaled by a uniform factor in (0.95, 1.05]
SIM_MOVE_GAIN = 0.10  # each move's translation is scaled by a uniform factor in [0.9, 1.1) ...
SIM_TURN_GAIN = 0.05  # ... and its rotation by one in [0.95, 1.05)


def simulator_sensor_noise(key, prox, lum):
    """Michel's simulator noise on normalised readings: (key, prox (..., 8), lum (..., 8)) -> (prox, lum).

    Proximity: a reading below 7 of 1023 (nothing in range) becomes a uniform integer 0..6 of
    1023; one above 1022 of 1023 stays 1 (saturated); any other is scaled by a uniform factor
    in [0.9, 1.1) and capped at 1. Light: the raw value (500 in the dark) is scaled by a uniform
    factor in (0.95, 1.05], so the dark reads up to 25 of 450 above or below 0 (clipped at 0:
    a normalised reading stays in [0, 1]). So noise never leaves the dark-and-free corner of the
    input cube exactly, as the noise-free paper arena does.
    """
    u = jax.random.uniform(key, (3,) + prox.shape, prox.dtype)
    raw = prox * SIM_IR_FULL_SCALE
    flicker = jnp.minimum(jnp.floor(u[0] * SIM_IR_FLOOR), SIM_IR_FLOOR - 1) / SIM_IR_FULL_SCALE
    scaled = jnp.minimum(prox * (1 - SIM_IR_GAIN + 2 * SIM_IR_GAIN * u[1]), 1.0)
    prox = jnp.where(raw < SIM_IR_FLOOR, flicker, jnp.where(raw > SIM_IR_FULL_SCALE - 1, 1.0, scaled))
    raw_light = SIM_LIGHT_DARK - SIM_LIGHT_SPAN * lum
    lum = jnp.clip(lum + raw_light * SIM_LIGHT_GAIN * (2 * u[2] - 1) / SIM_LIGHT_SPAN, 0.0, 1.0)
    return prox, lum


def simulator_motor_noise(key, motors):
    """Michel's simulator noise on a move: (key, motors (..., 2) in [-1, 1]) -> the wheels' motion.

    The simulator scales each step's translation by a uniform factor in [0.9, 1.1) and its
    rotation by one in [0.95, 1.05). The robot here moves through its wheels, so the same
    factors scale the wheels' common speed and their half difference (one translation factor,
    where the simulator draws one per axis: ours). Not clipped: as in the simulator, a move at
    full speed may go up to 10% further.
    """
    u = jax.random.uniform(key, motors.shape, motors.dtype)
    forward, turn = fmean(motors), 0.5 * (motors[..., 1] - motors[..., 0])
    forward = forward * (1 - SIM_MOVE_GAIN + 2 * SIM_MOVE_GAIN * u[..., 0])
    turn = turn * (1 - SIM_TURN_GAIN + 2 * SIM_TURN_GAIN * u[..., 1])
    return jnp.stack([forward - turn, forward + turn], -1)


def _init_env(world: World, config: TaskConfig, sid, key) -> Env:
    from mujoco import mjx

    d = mjx.make_data(world.mx)
    d = mjx.forward(world.mx, d.replace(qpos=world.start[sid].astype(d.qpos.dtype)))
    prox, lum, key = _sense(world, config, d, sid, key)
    alive = ~jnp.any(contact_distances(d) < 0)
    return Env(d, sid, alive, jnp.zeros((), d.qpos.dtype), prox, lum, key, jnp.zeros((), bool))


def _loop(world: World, config: TaskConfig, record: bool):
    from mujoco import mjx

    def advance(env: Env, y):
        key = env.key
        motors = jnp.clip(y, -1.0, 1.0)
        if config.motor_noise > 0:
            key, k = jax.random.split(key)
            motors = jnp.clip(motors + config.motor_noise * jax.random.normal(k, (2,), motors.dtype), -1.0, 1.0)
        xy = env.d.qpos[:2]
        v = jnp.clip(fmean(motors), 0.0, 1.0)
        a = jnp.max(env.prox)
        dist = jnp.clip(_geodesic(world, env.sid, xy) * world.inv_max_distance[env.sid], 0.0, 1.0)
        term = v * (1 - a) * (1 - dist)
        arrived = env.arrived
        if world.settings.arrival:
            gap = xy - world.target[env.sid].astype(xy.dtype)
            near = fsum(gap * gap, -1, jnp) <= world.target_radius2[env.sid].astype(xy.dtype)
            arrived = arrived | (env.alive & near)
            term = jnp.where(arrived, 1.0, term)
            motors = jnp.where(arrived, 0.0, motors)  # parked at the target
        acc = env.acc + jnp.where(env.alive, term, 0.0)
        # The simulator's motor noise is in the move, not in the command the fitness reads (and
        # scales a parked robot's zero to zero).
        wheels = motors
        if config.simulator_noise:
            key, k = jax.random.split(key)
            wheels = simulator_motor_noise(k, motors)
        ctrl = jnp.concatenate([wheels * world.settings.robot.max_speed,
                                jnp.zeros((1,), motors.dtype)]).astype(env.d.ctrl.dtype)
        d = mjx.step(world.mx, env.d.replace(ctrl=ctrl))
        bump = jnp.any(contact_distances(d) < 0)
        alive = env.alive & ~(bump & ~arrived) if world.settings.arrival else env.alive & ~bump
        prox, lum, key = _sense(world, config, d, env.sid, key)
        rec = (env.d.qpos, motors, env.alive, dist) if record else ()
        if record and world.settings.arrival:
            rec = rec + (arrived,)
        return Env(d, env.sid, alive, acc, prox, lum, key, arrived), rec

    def done(env: Env):
        # What is left of a trial that has ended: nothing after a bump, a credit of 1 per step
        # after arrival (parked at the target, it can no longer bump).
        return ~env.alive | env.arrived if world.settings.arrival else ~env.alive

    def catch_up(env: Env, k):
        # The credits of k more steps of advance, added one at a time as advance adds them (a
        # single + k would round differently). Only acc and alive are read after a trial.
        credit = env.alive & env.arrived
        acc = jax.lax.fori_loop(0, k, lambda i, a: jnp.where(credit, a + jnp.ones((), a.dtype), a), env.acc)
        return env._replace(acc=acc)

    return _observe, advance, done, catch_up


def _observe(env: Env):
    """The controller's inputs (5,) [L, C, R, B, G] from what the robot's sensors read."""
    return robot.inputs(env.prox, env.lum, jnp)


def _typed(key):
    if key is None:
        return jax.random.key(0)
    if not jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(key)
    return key


def _scenario_keys(key, sid, E: int):
    """Noise keys by scenario, not by slot: every robot on scenario ``e`` gets the same noise
    (common random numbers), so a controller's noisy fitness depends on its task alone and
    never on where it sits in the population. A (P,) array of keys gives individual ``p`` the
    scenario keys of ``key[p]`` (equal keys, equal noise): a keyed GA hands each run its own."""
    if key.ndim == 0:
        return jax.random.split(key, E)[sid]
    return jax.vmap(lambda k: jax.random.split(k, E))(key).reshape(-1)


def evaluate(world: World, spec: ControllerSpec, pop: Controller, config: TaskConfig = TaskConfig(),
             key: jax.Array | None = None, *, record: bool = False) -> Evaluation:
    """Runs every controller of ``pop`` (leading axis P) on every scenario of ``world``.

    Pure and jittable (jit it with ``spec``, ``config`` and ``record`` static). ``key`` drives
    the optional noise and is required when the config has any.

    Returns:
      :class:`Evaluation`. With ``record``, ``trajectory`` holds (P, E, T, ...) arrays: ``pose``
      (x, y, heading) at each control step, ``motors`` (2) as commanded, ``inputs`` (5) the
      controller saw, ``h`` (1) the internal unit produced, ``alive`` and ``d`` (normalised
      distance to the target).
    """
    if config.noisy and key is None:
        raise ValueError("a TaskConfig with noise needs an explicit key")
    P, E = pop.sites.shape[0], world.start.shape[0]
    key = _typed(key)
    if key.ndim not in (0, 1) or (key.ndim == 1 and key.shape[0] != P):
        raise ValueError(f"key must be one key or one per individual ({P}), got shape {key.shape}")
    if P * E == 1:
        # XLA squeezes a batch of one robot away and compiles mjx.step for it with other
        # kernels (other bits); a lone robot runs as two identical ones instead, so its fitness
        # is the one it gets in any batch.
        return first(evaluate(world, spec, twice(pop), config, key if key.ndim == 0 else twice(key), record=record))
    rep = jax.tree.map(lambda a: jnp.repeat(a, E, axis=0), pop)
    sid = jnp.tile(jnp.arange(E, dtype=jnp.int32), P)
    env0 = jax.vmap(lambda s, k: _init_env(world, config, s, k))(sid, _scenario_keys(key, sid, E))
    observe, advance, done, catch_up = _loop(world, config, record)
    if record:
        # Inputs are recorded from the observation the controller acts on.
        def advance_rec(env, y):
            env2, rec = advance(env, y)
            return env2, rec + (observe(env),)
        envT, recs, hs, _ = population_closed_loop(spec, rep, observe, advance_rec, env0, config.steps)
    else:
        # Blocks in which every robot's trial has ended (bumped, or arrived) are not simulated:
        # the same fitness, bit for bit, and a population that bumps early (Table 3's rules
        # alone hit J1's wall at step 30) costs a block instead of the whole trial. Robots that
        # have bumped are parked (their wheels stopped) while the others run on: what they do
        # no longer counts, and robots pushing against a wall cost MJX's contact solver more.
        def parked(env, y):
            return advance(env, jnp.where(env.alive, y, jnp.zeros_like(y)))

        envT = population_outcome(spec, rep, observe, parked, env0, config.steps, done=done, catch_up=catch_up)
    per = (envT.acc / config.steps).reshape(P, E)
    traj = None
    if record:
        pose, motors, alive, dist, *arrived, inputs = recs
        shape = lambda a: a.reshape((P, E) + a.shape[1:])  # noqa: E731
        traj = {"pose": shape(pose), "motors": shape(motors), "alive": shape(alive), "d": shape(dist),
                "inputs": shape(inputs), "h": shape(hs)}
        if arrived:
            traj["arrived"] = shape(arrived[0])
    return Evaluation(fmean(per, 1), per, ~envT.alive.reshape(P, E), traj)


def fitness_fn(world: World, spec: ControllerSpec, config: TaskConfig = TaskConfig(), key: jax.Array | None = None,
               *, redraw: bool = False):
    """A fitness function for :func:`rfvjax.evolution.evolve`: population -> (P,) fitness (maximise).

    With noise in ``config``, ``key`` is required and fixes one noise realisation per scenario
    for every call ("frozen" noise, common random numbers): every individual of every
    generation meets the same noisy readings, so fitness stays a deterministic function of the
    controller, selection compares like with like, and checkpoints resume bit-identically. Why
    noise at all: in the paper arena a centred robot's side and back sensors read exactly 0, so
    noise-free inputs lie on the face L = R = B = 0 of the input cube, where only sites on that
    face (the a-priori rules) carry membership (docs/khepera.md).

    With ``redraw`` (and noise) the function is keyed instead, ``(keys, population) -> (P,)``
    with one key per individual, for ``evolve(..., keyed=True)``: the noise is drawn anew every
    generation (the same within a run), so a controller cannot be tuned to one realisation.
    """
    if redraw:
        if not config.noisy:
            raise ValueError("redraw=True needs noise in the TaskConfig")
        if key is not None:
            raise ValueError("with redraw=True the keys come with every call; pass no key=")
        return functools.partial(_keyed_fitness, world, spec, config)
    if config.noisy and key is None:
        raise ValueError("a noisy fitness_fn needs key= (one frozen noise realisation per scenario); "
                         "or use evaluate() with a key of its own per call")

    def fitness(pop):
        return evaluate(world, spec, pop, config, key if config.noisy else None).fitness

    return fitness


def _keyed_fitness(world, spec, config, keys, pop):
    return evaluate(world, spec, pop, config, keys).fitness


def run_driver(world: World, drive, state0, config: TaskConfig = TaskConfig(), key=None, *,
               state_per_scenario: bool = False):
    """Runs ``drive(env, state) -> (motors (2,), state, extra)`` on every scenario's robot in the
    closed loop of :func:`evaluate` (same physics, sensors and fitness; jittable with ``drive``,
    ``config`` and ``state_per_scenario`` static). ``env`` is the robot's :class:`Env` before the
    step (``env.prox``, ``env.lum``: what its sensors read; ``env.d.qpos``: its pose, for
    drivers that may read it, :mod:`.planned`); ``extra`` is anything to record per step.

    ``state0`` is shared by all scenarios, or with ``state_per_scenario`` has a leading E axis.

    Returns (fitness (E,), bumped (E,), trajectory dict of (E, T, ...) arrays: ``pose``,
    ``motors``, ``alive``, ``d`` (each read before the step, as the fitness reads them),
    ``arrived`` where the arena has arrival, and ``extra``).
    """
    E = world.start.shape[0]
    if E == 1:  # a batch of one robot compiles to other bits: run two (see evaluate)
        state = twice(state0) if state_per_scenario else state0
        doubled = world._replace(**twice({f: getattr(world, f) for f in _PER_SCENARIO}))
        return first(run_driver(doubled, drive, state, config, key, state_per_scenario=state_per_scenario))
    sid = jnp.arange(E, dtype=jnp.int32)
    env0 = jax.vmap(lambda s, k: _init_env(world, config, s, k))(sid, _scenario_keys(_typed(key), sid, E))
    _, advance, _, _ = _loop(world, config, True)
    state0 = state0 if state_per_scenario else jax.tree.map(lambda a: jnp.broadcast_to(a, (E,) + jnp.shape(a)),
                                                             state0)

    def one(env, state):
        y, state, extra = drive(env, state)
        env, rec = advance(env, y)
        return env, state, (rec, extra)

    def body(carry, _):
        env, state = carry
        env, state, rec = jax.vmap(one)(env, state)
        return (env, state), rec

    (envT, _), (recs, extra) = jax.lax.scan(body, (env0, state0), None, length=config.steps)
    pose, motors, alive, dist, *arrived = jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), recs)
    traj = {"pose": pose, "motors": motors, "alive": alive, "d": dist,
            "extra": jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), extra)}
    if arrived:
        traj["arrived"] = arrived[0]
    return envT.acc / config.steps, ~envT.alive, traj


def run_policy(world: World, policy, memory0, config: TaskConfig = TaskConfig(), key=None, *,
               memory_per_scenario: bool = False):
    """Runs a hand-written ``policy(inputs (5,), memory) -> (motors (2,), memory)`` on every
    scenario (jittable with ``policy``, ``config`` and ``memory_per_scenario`` static).

    ``memory0`` is shared by all scenarios, or with ``memory_per_scenario`` has a leading E axis.

    Returns (fitness (E,), bumped (E,), trajectory dict of (E, T, ...) arrays: ``pose``,
    ``motors``, ``alive``, ``d``, ``inputs``, ``memory``).
    """

    def drive(env, mem):
        x = _observe(env)
        y, mem = policy(x, mem)
        return y, mem, (x, mem)

    fit, bumped, traj = run_driver(world, drive, memory0, config, key, state_per_scenario=memory_per_scenario)
    traj["inputs"], traj["memory"] = traj.pop("extra")
    return fit, bumped, traj


# Shared compiled entry points: tests, benchmarks and notebooks that call these with the same
# shapes reuse one compilation.
evaluate_jit = jax.jit(evaluate, static_argnames=("spec", "config", "record"))
run_policy_jit = jax.jit(run_policy, static_argnames=("policy", "config", "memory_per_scenario"))
