"""The Khepera simulation against trusted references: native MuJoCo C, and hand-written
controllers that show the task needs memory (scenarios and sensors have their own files).

Compile time dominates on CPU, so every MJX program here is one of three shared compilations:
one run_policy program (a dispatcher policy covers all hand-written controllers and replayed
controls, on the eight-scenario world), one evaluate program (P = 2 controllers, 2 scenarios,
80 steps) and one noisy run_policy program.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import khepera_family
from rfvjax import controller as C
from rfvjax import delaunay
from rfvjax.tasks.khepera import bound as bounds
from rfvjax.tasks.khepera import mjcf, native, policies, robot, sim
from rfvjax.tasks.khepera import scenario as S

FAMILY = khepera_family()
WORLD8 = sim.make_world(FAMILY)
CFG500 = sim.TaskConfig(steps=500)
T_REPLAY = 300
_rng = np.random.default_rng(1)
REPLAY = np.ones((len(FAMILY), T_REPLAY, 2))  # forward, veer left into the wall, then random wheels
REPLAY[:, 40:60] = [0.3, 1.0]
REPLAY[:, 60:100] = [1.0, 0.8]
REPLAY[1::2, 100:] = _rng.uniform(-1, 1, (len(FAMILY) // 2, T_REPLAY - 100, 2))
_REPLAY = jnp.asarray(np.pad(REPLAY, ((0, 0), (0, 500 - T_REPLAY), (0, 0))), jnp.float32)
MODES = {"braitenberg": 0, "light_memory": 1, "memoryless": 2, "replay": 3}


def _dispatch(x, mem):
    """Memory (flag, turning, mode, t, scenario): one compiled program runs every hand-written
    controller and the replayed control sequences."""
    mode, t, e = mem[2].astype(jnp.int32), mem[3].astype(jnp.int32), mem[4].astype(jnp.int32)

    def replay(x, m):
        return _REPLAY[e, t], m

    y, m2 = jax.lax.switch(mode, [policies.braitenberg, policies.light_memory, policies.memoryless, replay],
                           x, mem[:2])
    return y, jnp.concatenate([m2, mem[2:3], mem[3:4] + 1, mem[4:5]])


@jax.jit
def _run_all(world, mode):
    E = world.start.shape[0]
    mem0 = jnp.zeros((E, 5), jnp.float32).at[:, 2].set(mode).at[:, 4].set(jnp.arange(E, dtype=jnp.float32))
    fit, bumped, tr = sim.run_policy(world, _dispatch, mem0, CFG500, memory_per_scenario=True)
    return fit, bumped, {k: tr[k] for k in ("pose", "alive", "inputs", "memory")}


_RUNS = {}


def run(mode: str):
    if mode not in _RUNS:
        _RUNS[mode] = jax.tree.map(np.asarray, _run_all(WORLD8, MODES[mode]))
    return _RUNS[mode]


# --- MJX against native MuJoCo --------------------------------------------------------------

def test_mjx_matches_native_mujoco_on_the_same_controls():
    fit, bumped, tr = run("replay")
    env = native.NativeRobots(FAMILY)
    x = env.reset()
    poses, alive, inputs = [], [], []
    for t in range(T_REPLAY):
        poses.append(env.pose), alive.append(env.alive.copy()), inputs.append(x)
        x = env.step(REPLAY[:, t])
    poses, alive, inputs = (np.stack(a, 1) for a in (poses, alive, inputs))
    T = T_REPLAY
    # Positions agree to 0.05 mm and headings to 1e-4 rad over 300 steps (float32 vs float64),
    # bumps happen at the same step, and the controller would see the same inputs.
    np.testing.assert_allclose(tr["pose"][:, :T, :2], poses[..., :2], atol=5e-5)
    np.testing.assert_allclose(tr["pose"][:, :T, 2], poses[..., 2], atol=1e-4)
    first = lambda a: [int(np.argmin(r)) if not r.all() else None for r in a]  # noqa: E731
    assert first(tr["alive"][:, :T]) == first(alive)
    assert all(b is not None for b in first(alive))  # the sequence does drive into a wall
    np.testing.assert_allclose(tr["inputs"][:, :T], inputs, atol=2e-3)
    np.testing.assert_allclose(np.asarray(fit) * 500 / T, env.fitness, rtol=1e-4, atol=1e-6)


def test_contact_layout_is_what_the_bump_test_reads():
    # contact_distances reads a private MJX attribute: fail loudly if 3.17's layout changes.
    from mujoco import mjx

    forward = jax.jit(lambda q: sim.contact_distances(mjx.forward(WORLD8.mx, mjx.make_data(WORLD8.mx).replace(qpos=q))))
    dist = np.asarray(forward(jnp.array([0.0, 0.055 - 0.0275 + 0.002, math.pi / 2])))  # 2 mm into the wall ahead
    assert dist.shape == (mjcf.MAX_PAIRS,)
    assert dist.min() == pytest.approx(-0.002, abs=1e-4)
    assert (np.asarray(forward(WORLD8.start[0])) > 0).all()
    assert all(mjcf.broadphase_misses(sc, n=20_000) == 0 for sc in FAMILY[:1])
    assert mjcf.broadphase_misses(FAMILY[0], k=2, n=20_000) > 0  # the check can fail


# --- the task is real ----------------------------------------------------------------------

def test_braitenberg_drives_500_steps_without_a_bump():
    fit, bumped, tr = run("braitenberg")
    assert not bumped.any()
    travelled = np.linalg.norm(np.diff(tr["pose"][..., :2], axis=1), axis=-1).sum(1)
    assert (travelled > 1.0).all()  # it moves, it does not just spin
    assert (fit > 0.1).all()


def test_memory_is_needed_to_turn_correctly():
    correct = {}
    for mode in ("light_memory", "memoryless"):
        _, _, tr = run(mode)
        correct[mode] = [S.turns_taken(sc, tr["pose"][e, :, :2]) == list(sc.turns) for e, sc in enumerate(FAMILY)]
    assert all(correct["light_memory"])  # all three turns right, in all eight scenarios
    # Without memory the lamp is forgotten before the intersection: it always turns right, so
    # it succeeds only where every turn is a right one.
    assert correct["memoryless"] == [sc.name == "RRR" for sc in FAMILY]


def test_fitness_bound_is_a_bound_and_is_below_the_papers_best():
    route = sim.fitness_bound(FAMILY, 500, proximity=False)
    # The route bound by a plain loop: full speed along the route, no proximity penalty.
    for sc, b in zip(FAMILY, route):
        ref, left = 0.0, sc.path_length
        for _ in range(500):
            ref += 1 - min(max(left / sc.max_distance, 0.0), 1.0)
            left -= robot.MAX_SPEED * mjcf.CONTROL_PERIOD
        assert b == pytest.approx(ref / 500, abs=1e-12)
    # The default also charges the proximity floor: never above the route bound at any step, and
    # lower on every H-tree scenario, where no place in a corridor reads a = 0 (0.83 -> 0.81).
    bound = sim.fitness_bound(FAMILY, 500)
    for sc in FAMILY:
        assert (bounds.step_bounds(sc, 500) <= bounds.step_bounds(sc, 500, proximity=False) + 1e-12).all()
    assert (bound < route - 0.02).all() and (bound > route - 0.05).all()
    for mode in ("braitenberg", "light_memory", "memoryless"):
        fit = run(mode)[0]
        assert (fit <= bound).all(), mode
    assert run("light_memory")[0].min() > 0.4  # the bound is not vacuous: a good controller gets half of it
    assert (bound < 0.84).all()  # so the paper's best (0.87-0.88) cannot be reached on this arena
    with pytest.raises(ValueError, match="steps"):
        sim.fitness_bound(FAMILY, 0)


# --- RFV controllers in the loop -----------------------------------------------------------

SPEC = sim.make_spec(capacity=16)
CFG80 = sim.TaskConfig(steps=80)
WORLD2 = sim.make_world(khepera_family(["LRL", "RRR"]))


def _controllers():
    rng = np.random.default_rng(3)
    K, n = SPEC.capacity, SPEC.n_rule_inputs
    sites = rng.uniform(0, 1, (2, K, n))
    sites[:, :7] = np.vstack([np.zeros(n), np.eye(n)])  # a full-dimensional hull from the start
    coeffs = rng.normal(0, 0.3, (2, K, 3, n + 1))
    coeffs[:, :, :2, 0] += 0.8  # mostly forward
    active = np.arange(K)[None] < np.array([[12], [16]])
    return C.Controller(jnp.asarray(sites, jnp.float32), jnp.asarray(coeffs, jnp.float32), jnp.asarray(active),
                        jnp.zeros((2, K), bool))


_membership = jax.jit(delaunay.membership)


@pytest.mark.slow
def test_population_evaluation_matches_a_python_loop_over_native_mujoco():
    pop = _controllers()
    ev = sim.evaluate_jit(WORLD2, SPEC, pop, CFG80, record=True)
    tr = jax.tree.map(np.asarray, ev.trajectory)
    assert ev.fitness.shape == (2,) and ev.per_scenario.shape == (2, 2)
    assert tr["pose"].shape == (2, 2, 80, 3) and tr["h"].shape == (2, 2, 80, 1) and tr["inputs"].shape == (2, 2, 80, 5)
    np.testing.assert_allclose(ev.fitness, ev.per_scenario.mean(1))
    # Reference: native MuJoCo, and each step's memberships solved cold for all K rules.
    scs = khepera_family(["LRL", "RRR"])
    for p in range(2):
        env = native.NativeRobots(scs)
        x = env.reset()
        h = np.zeros((2, 1))
        sites, coeffs, active = (np.asarray(a[p]) for a in (pop.sites, pop.coeffs, pop.active))
        for t in range(CFG80.steps):
            I = np.clip(np.concatenate([x, h], 1), 0, 1)
            mu = np.asarray(_membership(sites, active, jnp.asarray(I, jnp.float32)))
            O = np.einsum("bk,bko->bo", mu, coeffs[None, :, :, 0] + np.einsum("koj,bj->bko", coeffs[:, :, 1:], I))
            np.testing.assert_allclose(tr["h"][p, :, t], O[:, 2:], atol=2e-3)
            np.testing.assert_allclose(tr["pose"][p, :, t, :2], env.pose[:, :2], atol=1e-3)  # before the step
            x, h = env.step(O[:, :2]), O[:, 2:]
        np.testing.assert_allclose(ev.per_scenario[p], env.fitness, rtol=2e-3, atol=1e-4)


def _michel_reference(u, prox, lum):
    """The simulator's noise in its own raw integers (robot.c), by plain Python loops: proximity
    0..1023, light 500 (dark) to 50 (brightest), with the uniforms the library draws."""
    p_out, l_out = [], []
    for i in range(len(prox)):
        raw = prox[i] * 1023.0
        if raw < 7:
            p_out.append(min(int(u[0][i] * 7), 6) / 1023.0)  # Rnd(7): the idle sensor's flicker
        elif raw > 1022:
            p_out.append(1.0)
        else:
            p_out.append(min(1023.0, raw * (0.9 + 0.2 * u[1][i])) / 1023.0)
        raw_light = 500.0 - 450.0 * lum[i]
        w = 0.05 * (2 * u[2][i] - 1)  # (Rnd(200) - 100) / 2000, made continuous
        l_out.append(min(1.0, max(0.0, (500.0 - raw_light * (1 - w)) / 450.0)))
    return np.array(p_out), np.array(l_out)


def test_simulator_noise_follows_the_simulators_rules():
    prox = jnp.array([0.0, 0.003, 0.0068, 0.0069, 0.5, 0.9, 0.9995, 1.0], jnp.float32)
    lum = jnp.array([0.0, 0.0, 0.1, 0.5, 1.0, 0.0, 0.3, 0.0], jnp.float32)
    f = jax.jit(jax.vmap(sim.simulator_sensor_noise, in_axes=(0, None, None)))
    keys = jax.random.split(jax.random.key(0), 4000)
    P, L = (np.asarray(a, np.float64) for a in f(keys, prox, lum))
    for j in (0, 1, 2, 3):  # the same uniforms the function draws
        u = np.asarray(jax.random.uniform(keys[j], (3, 8), jnp.float32), np.float64)
        ref_p, ref_l = _michel_reference(u, np.asarray(prox, np.float64), np.asarray(lum, np.float64))
        np.testing.assert_allclose(P[j], ref_p, atol=2e-6)
        np.testing.assert_allclose(L[j], ref_l, atol=2e-6)
    # Nothing in range: integers 0..6 of 1023, each of them drawn; never the noise-free 0 alone.
    assert set(np.round(P[:, :3] * 1023).astype(int).ravel()) == set(range(7))
    ratio = P[:, 4:6] / np.asarray(prox[4:6])
    assert ratio.min() >= 0.9 - 1e-6 and ratio.max() < 1.1 and ratio.max() > 1.09 and ratio.min() < 0.91
    assert np.all(P[:, 6:] == 1.0)  # saturated readings stay saturated
    # Light: the dark reads up to 25 of 450 above 0, half the time 0 (clipped); full light stays near 1.
    assert 0 < L[:, 0].max() <= 25 / 450 + 1e-6 and 0.4 < np.mean(L[:, 0] == 0) < 0.6
    assert np.all(L[:, 4] > 1 - 2.5 / 450 - 1e-6)
    # Moves: the common speed scaled by [0.9, 1.1), the half difference by [0.95, 1.05).
    motors = jnp.array([[1.0, 1.0], [0.5, -0.5], [0.2, 0.6]], jnp.float32)
    M = np.asarray(jax.jit(jax.vmap(sim.simulator_motor_noise, in_axes=(0, None)))(keys, motors), np.float64)
    turn = (M[..., 1] - M[..., 0]) / 2
    for r, f in ((0, 1.0), (2, 0.4)):
        fwd = M[:, r].mean(-1) / f
        assert 0.9 - 1e-6 <= fwd.min() < 0.91 and 1.09 < fwd.max() < 1.1
    np.testing.assert_array_equal(M[:, 0, 0], M[:, 0, 1])  # straight stays straight
    np.testing.assert_allclose(M[:, 1].mean(-1), 0.0, atol=1e-7)  # a spin on the spot stays one
    for r, t in ((1, -0.5), (2, 0.2)):
        assert 0.95 - 1e-6 <= (turn[:, r] / t).min() < 0.96 and 1.04 < (turn[:, r] / t).max() < 1.05
    cfg = sim.TaskConfig(steps=80, simulator_noise=True)
    assert cfg.noisy
    with pytest.raises(ValueError, match="explicit key"):
        sim.evaluate(WORLD2, SPEC, _controllers(), cfg)


@pytest.mark.slow
def test_simulator_noise_scales_each_move_and_not_the_command():
    def straight(x, memory):
        return jnp.array([0.5, 0.5], jnp.float32), memory

    cfg = sim.TaskConfig(steps=30, simulator_noise=True)
    _, _, tr = jax.jit(lambda k: sim.run_policy(WORLD2, straight, policies.MEMORY0, cfg, k))(jax.random.key(5))
    pose = np.asarray(tr["pose"], np.float64)
    # The velocity actuators track a command within a step, so each move is the commanded one
    # scaled by the simulator's factor in [0.9, 1.1).
    ratio = np.linalg.norm(np.diff(pose[..., :2], axis=1), axis=-1) / (
        0.5 * WORLD2.settings.robot.max_speed * mjcf.CONTROL_PERIOD)
    assert 0.9 - 1e-3 <= ratio.min() < 0.93 and 1.07 < ratio.max() < 1.1 + 1e-3
    assert not np.allclose(ratio[0], ratio[1])  # each scenario has its own draws
    np.testing.assert_array_equal(pose[..., 2], np.broadcast_to(pose[:, :1, 2], pose.shape[:2]))  # straight
    np.testing.assert_array_equal(np.asarray(tr["motors"]), 0.5)  # the fitness reads the command
    # An idle sensor flickers (0..6 of 1023): an input, the mean of two readings, is 0 only when both read 0.
    assert np.mean(np.asarray(tr["inputs"])[..., :4] == 0) < 0.1


@pytest.mark.slow
def test_noise_needs_a_key_and_is_reproducible():
    noisy = sim.TaskConfig(steps=80, sensor_noise=0.05, motor_noise=0.1)
    pop = _controllers()
    with pytest.raises(ValueError, match="explicit key"):
        sim.evaluate(WORLD2, SPEC, pop, noisy)
    with pytest.raises(ValueError, match="needs key="):
        sim.fitness_fn(WORLD2, SPEC, noisy)
    # With a key: frozen noise, the same realisation on every call, and the one evaluate() gets.
    frozen = jax.jit(sim.fitness_fn(WORLD2, SPEC, noisy, key=jax.random.key(3)))
    fa = np.asarray(frozen(pop))
    np.testing.assert_array_equal(fa, np.asarray(frozen(pop)))
    np.testing.assert_array_equal(fa, np.asarray(jax.jit(lambda p: sim.evaluate(WORLD2, SPEC, p, noisy,
                                                                                   jax.random.key(3)).fitness)(pop)))
    assert not np.array_equal(fa, np.asarray(jax.jit(sim.fitness_fn(WORLD2, SPEC, sim.TaskConfig(steps=80)))(pop)))
    # Redrawn noise (a keyed fitness for evolve(keyed=True)): one key per individual; equal keys,
    # equal noise; key[p] alone gives lane p what it gets in the batch.
    keyed = jax.jit(sim.fitness_fn(WORLD2, SPEC, noisy, redraw=True))
    k3, k4 = jax.random.key(3), jax.random.key(4)
    np.testing.assert_array_equal(np.asarray(keyed(jnp.stack([k3, k3]), pop)), fa)
    mixed = np.asarray(keyed(jnp.stack([k3, k4]), pop))
    assert mixed[0] == fa[0] and mixed[1] != fa[1]
    lone = jax.tree.map(lambda a: a[1:], pop)
    assert float(sim.evaluate(WORLD2, SPEC, lone, noisy, jnp.stack([k4])).fitness[0]) == mixed[1]
    with pytest.raises(ValueError, match="one per individual"):
        sim.evaluate(WORLD2, SPEC, pop, noisy, jnp.stack([k3, k3, k4]))
    with pytest.raises(ValueError, match="redraw=True needs noise"):
        sim.fitness_fn(WORLD2, SPEC, CFG80, redraw=True)
    f = jax.jit(lambda key: sim.run_policy(WORLD2, policies.braitenberg, policies.MEMORY0, noisy, key)[0])
    a, b, c = f(jax.random.key(1)), f(jax.random.key(1)), f(jax.random.key(2))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    moved = dataclasses.replace(FAMILY[0], walls=FAMILY[0].walls + np.array([0.001, 0, 0.001, 0]))
    with pytest.raises(ValueError, match="share walls"):
        sim.make_world([FAMILY[0], moved])


def test_top_down_plot_and_internal_unit_plot(tmp_path):
    from rfvjax.tasks.khepera import plot

    _, _, tr = run("light_memory")
    sc = FAMILY[5]
    fig = plot.plot_scenario(sc, [tr["pose"][5]], labels=["light_memory"], alive=[tr["alive"][5]])
    fig.savefig(tmp_path / "top.png")
    ax = fig.axes[0]
    assert len(ax.patches) >= len(sc.walls) and any(len(line.get_xdata()) == 500 for line in ax.lines)
    fig2 = plot.plot_internal(tr["memory"][5, :, 0], lamp_seen=tr["inputs"][5, :, 4] > 0, intersections=[100, 200])
    fig2.savefig(tmp_path / "h.png")
    assert (tmp_path / "top.png").stat().st_size > 10_000 and (tmp_path / "h.png").stat().st_size > 5_000


@pytest.mark.slow
def test_benchmark_baseline_controller_and_native_loop():
    from benchmarks import bench_khepera as bk

    pop = jax.tree.map(np.asarray, _controllers())
    sites, coeffs, active = pop.sites[1], pop.coeffs[1], pop.active[1]
    ctrl = bk.ScipyRFV(sites, coeffs, active)
    rng = np.random.default_rng(5)
    w = rng.dirichlet(np.ones(active.sum()) * 0.5, 2)
    I = (w @ sites[active]).astype(np.float32)  # inside the hull: scipy and rfvjax must agree
    mu = np.asarray(_membership(sites, active, jnp.asarray(I)))
    want = np.einsum("bk,bko->bo", mu, coeffs[None, :, :, 0] + np.einsum("koj,bj->bko", coeffs[:, :, 1:], I))
    np.testing.assert_allclose(ctrl(I.astype(np.float64)), want, atol=1e-4)
    fit = bk.native_loop(khepera_family(["LRL"]), pop, steps=5, nthread=1)
    assert fit.shape == (2,) and np.isfinite(fit).all()


# --- the paper arena ---------------------------------------------------------------------------
# One more run_policy program: a dispatcher over the paper arena's hand-written controllers and
# replayed controls, on its eight-scenario world.

from rfvjax.tasks.khepera import paper_arena, turns  # noqa: E402

PAPER = paper_arena.family()
WORLD_P = sim.make_world(PAPER)
POLICIES_P = policies.for_arena("paper")
MODES_P = {"braitenberg": 0, "light_memory": 1, "memoryless": 2, "wrong_turn": 3, "replay": 4}
TRAIN_IDX = [[sc.name for sc in PAPER].index(n) for n in S.TRAIN]
HELD_IDX = [[sc.name for sc in PAPER].index(n) for n in S.HELD_OUT]
T_REPLAY_P = 120
REPLAY_P = np.ones((len(PAPER), T_REPLAY_P, 2))  # forward into J1's wall on the odd ones, random wheels on the even
REPLAY_P[0::2, 10:] = _rng.uniform(-1, 1, (len(PAPER) // 2, T_REPLAY_P - 10, 2))
_REPLAY_P = jnp.asarray(np.pad(REPLAY_P, ((0, 0), (0, 500 - T_REPLAY_P), (0, 0))), jnp.float32)


def _dispatch_p(x, mem):
    """Memory (flag, turn steps left, heading, mode, t, scenario)."""
    mode, t, e = mem[3].astype(jnp.int32), mem[4].astype(jnp.int32), mem[5].astype(jnp.int32)

    def replay(x, m):
        return _REPLAY_P[e, t], m

    y, m2 = jax.lax.switch(mode, [POLICIES_P.braitenberg, POLICIES_P.light_memory, POLICIES_P.memoryless,
                                  POLICIES_P.wrong_turn, replay], x, mem[:3])
    return y, jnp.concatenate([m2, mem[3:4], mem[4:5] + 1, mem[5:6]])


@jax.jit
def _run_all_p(world, mode):
    E = world.start.shape[0]
    mem0 = jnp.zeros((E, 6), jnp.float32).at[:, 3].set(mode).at[:, 5].set(jnp.arange(E, dtype=jnp.float32))
    fit, bumped, tr = sim.run_policy(world, _dispatch_p, mem0, CFG500, memory_per_scenario=True)
    return fit, bumped, {k: tr[k] for k in ("pose", "alive", "inputs", "arrived")}


_RUNS_P = {}


def run_p(mode: str):
    if mode not in _RUNS_P:
        _RUNS_P[mode] = jax.tree.map(np.asarray, _run_all_p(WORLD_P, MODES_P[mode]))
    return _RUNS_P[mode]


def _native_p(policy, T=500):
    """The paper arena in native MuJoCo: a policy (vmapped, eager) or a control sequence (E, T, 2)."""
    env = native.NativeRobots(PAPER)
    x = env.reset()
    f = jax.jit(jax.vmap(policy)) if callable(policy) else None
    mem = np.zeros((len(PAPER), 3), np.float32)
    poses, alive, inputs, arrived = [], [], [], []
    for t in range(T):
        poses.append(env.pose), alive.append(env.alive.copy()), inputs.append(x)
        if f is None:
            y = policy[:, t]
        else:
            y, mem = f(jnp.asarray(x, jnp.float32), mem)
        x = env.step(np.asarray(y, np.float64))
        arrived.append(env.arrived.copy())  # arrived at step t (judged at its start), as sim records it
    return env, *(np.stack(a, 1) for a in (poses, alive, inputs, arrived))


def test_paper_arena_mjx_matches_native_mujoco():
    # The same controls: positions, bumps, inputs and fitness, as on the H-tree.
    fit, bumped, tr = run_p("replay")
    env, poses, alive, inputs, _ = _native_p(REPLAY_P, T_REPLAY_P)
    T = T_REPLAY_P
    np.testing.assert_allclose(tr["pose"][:, :T, :2], poses[..., :2], atol=5e-5)
    np.testing.assert_allclose(tr["pose"][:, :T, 2], poses[..., 2], atol=1e-4)
    first = lambda a: [int(np.argmin(r)) if not r.all() else None for r in a]  # noqa: E731
    assert first(tr["alive"][:, :T]) == first(alive)
    assert all(b is not None for b in first(alive)[1::2])  # straight ahead does hit J1's wall
    np.testing.assert_allclose(tr["inputs"][:, :T], inputs, atol=2e-3)
    np.testing.assert_allclose(np.asarray(fit) * 500 / T, env.fitness, rtol=1e-4, atol=1e-6)
    # A closed loop with arrival: the memory controller arrives at the same step in both.
    fit, _, tr = run_p("light_memory")
    env, poses, _, _, arrived = _native_p(POLICIES_P.light_memory)
    assert (tr["arrived"].argmax(1) == arrived.argmax(1)).all() and arrived[:, -1].all()
    np.testing.assert_allclose(tr["pose"][..., :2], poses[..., :2], atol=1e-3)
    np.testing.assert_allclose(fit, env.fitness, atol=1e-4)


def test_paper_arena_needs_memory_and_reaches_the_papers_figures():
    correct, fit, bumped = {}, {}, {}
    for mode in ("light_memory", "memoryless", "wrong_turn", "braitenberg"):
        fit[mode], bumped[mode], tr = run_p(mode)
        correct[mode] = [turns.turns_taken(sc, tr["pose"][e, :, :2]) == list(sc.turns) for e, sc in enumerate(PAPER)]
        assert not bumped[mode].any(), mode  # 14.4 mm steps, IR 0 beyond 4 cm, readings one step old: no bump
    assert all(correct["light_memory"])
    assert correct["memoryless"] == [sc.name == "RRR" for sc in PAPER]  # the lamp is out of sight at the junction
    assert not any(correct["wrong_turn"])
    train = {m: float(f[TRAIN_IDX].mean()) for m, f in fit.items()}
    assert train["light_memory"] >= 0.8835  # the paper's best with a-priori rules
    assert fit["light_memory"][HELD_IDX].mean() >= 0.8835
    assert train["memoryless"] <= 0.5 and train["wrong_turn"] <= 0.5 and train["braitenberg"] <= 0.5


def test_proximity_floor_reads_what_native_mujoco_reads():
    # The bound's proximity floor against MuJoCo C's own rangefinders: the robot placed at sampled
    # places with the heading the floor found, in native MuJoCo, clears every wall and reads as
    # its largest proximity exactly the floor's a_min.
    sc = FAMILY[0]
    xy, a_min, heading = bounds.proximity_floor(sc)
    pick = np.concatenate([np.random.default_rng(0).choice(len(xy), 20, replace=False), np.argsort(a_min)[-4:]])
    robots = native.NativeRobots([dataclasses.replace(sc, start=np.array([*xy[k], heading[k]])) for k in pick])
    robots.reset()
    assert robots.alive.all()
    np.testing.assert_allclose(robots.prox.max(1), a_min[pick], atol=1e-9)
    # On the stem's centre line at the start, facing up the corridor, the side sensors read
    # (1 - 0.032 / 0.05)^2 = 0.13; turned away from the walls the robot reads less, never 0.
    at = np.argmin(np.linalg.norm(xy - sc.start[:2], axis=1))
    assert np.linalg.norm(xy[at] - sc.start[:2]) < 1e-9
    assert 0.08 < a_min[at] < (1 - 0.032 / 0.05) ** 2
    # The dead-end target is charged too: after the earliest arrival the bound credits the best
    # trade of d against the walls' readings near it, not 1.
    steps = bounds.step_bounds(sc, 500)
    assert 0.9 < steps[-1] < 0.98


def test_paper_arena_bound_holds_and_is_near_the_best_controller():
    bound = sim.fitness_bound(PAPER, 500)
    for sc, b in zip(PAPER, bound):  # the same by a plain loop: full speed along the route, then arrival
        arrive = bounds._arrival_geodesic(sc)
        assert sc.target_radius <= arrive < sc.target_radius + 0.05
        ref, left = 0.0, sc.path_length
        for _ in range(500):
            ref += 1.0 if left <= arrive else 1 - min(max(left / sc.normaliser_distance, 0.0), 1.0)
            left -= sc.robot.max_speed * mjcf.CONTROL_PERIOD
        assert b == pytest.approx(ref / 500, abs=1e-12)
    for mode in MODES_P:
        assert (run_p(mode)[0] <= bound).all(), mode
    # Informative: the memory controller gets within 0.07 of it on every scenario (0.89 of 0.95).
    assert (bound - run_p("light_memory")[0] < 0.07).all()


@pytest.mark.slow
def test_paper_arena_table3_rules_alone_keep_the_lamp_flag_up_to_the_first_junction():
    # The paper's a-priori rules (Table 3) alone, loaded as the experiment loads them: in the paper
    # arena the side sensors read 0, so the inputs stay where the rules' sites are. The flag y1
    # integrates the light while the lamp is in sight, is >= 0.9 from when it is out of sight to
    # the first junction, stays <= 0.1 when the lamp is off, and the robot drives straight: its
    # only bump is J1's front wall. (It depends on how memberships extend outside the sites' hull.)
    from rfvjax import rules
    from rfvjax.tasks import khepera as K

    spec = sim.make_spec(capacity=16)
    ctrl = rules.load(K.apriori_path(), spec=spec)[1]
    pop = jax.tree.map(lambda a: jnp.asarray(a)[None], ctrl)
    ev = sim.evaluate_jit(WORLD_P, spec, pop, sim.TaskConfig(steps=40), record=True)
    tr = jax.tree.map(lambda a: np.asarray(a)[0], ev.trajectory)
    for e, sc in enumerate(PAPER):
        y1, G, C = tr["h"][e, :, 0], tr["inputs"][e, :, 4], tr["inputs"][e, :, 1]
        wall = int(np.argmax(C > 0))  # the first reading of J1's front wall
        assert 20 < wall < 35
        if sc.lamp_on[0]:
            gone = int(np.flatnonzero(G[:wall] > 0).max()) + 1  # the lamp is out of sight from here
            assert (y1[gone:wall] >= 0.9).all() and (np.diff(y1[:gone]) >= -1e-6).all()
        else:
            assert (G[:wall] == 0).all() and (y1[:wall] <= 0.1).all()
        xy = tr["pose"][e, :, :2]
        assert np.abs(xy[:wall + 1, 0]).max() < 1e-3  # straight up the stem to J1: no side wall
        dead = np.flatnonzero(~tr["alive"][e])
        assert len(dead) == 0 or dead[0] > wall  # no bump before J1's front wall is in reach


def test_make_world_warns_when_jax_runs_without_rfvjax_settings(monkeypatch):
    import warnings

    from rfvjax import xla

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # conftest configured jax: no warning
        sim.make_world(FAMILY[:1])
    monkeypatch.setattr(xla, "_LATE", True)  # as if configure() had come after jax started
    with pytest.warns(UserWarning, match=r"rfvjax\.xla\.configure\(\)"):
        sim.make_world(FAMILY[:1])


@pytest.mark.slow
def test_fitness_skips_ended_trials_with_the_same_bits():
    # The GA's fitness (record=False) stops simulating once every trial has ended and credits an
    # arrived robot's remaining steps itself; the recorded evaluation runs every step. Table 3's
    # rules alone hit J1's wall by step 35, so of 150 steps the last two blocks are skipped.
    # With the first scenario's target radius stretched over the start, that robot arrives at
    # once, and its credit for the skipped steps is caught up.
    from rfvjax import rules
    from rfvjax.tasks import khepera as K

    spec = sim.make_spec(capacity=16)
    table3 = jax.tree.map(jnp.asarray, rules.load(K.apriori_path(), spec=spec)[1])
    pop = jax.tree.map(lambda a: jnp.stack([a, a]), table3)
    world = sim.make_world(PAPER[:2])
    gap = np.linalg.norm(np.asarray(world.target) - np.asarray(world.start)[:, :2], axis=1)
    radius2 = np.asarray(world.target_radius2).copy()
    radius2[0] = (gap[0] + 0.01) ** 2
    cfg = sim.TaskConfig(steps=150)
    ended = []
    for w in (world, world._replace(target_radius2=jnp.asarray(radius2, world.target_radius2.dtype))):
        full, fast = sim.evaluate_jit(w, spec, pop, cfg, record=True), sim.evaluate_jit(w, spec, pop, cfg)
        np.testing.assert_array_equal(np.asarray(full.per_scenario), np.asarray(fast.per_scenario))
        np.testing.assert_array_equal(np.asarray(full.bumped), np.asarray(fast.bumped))
        alive, arrived = np.asarray(full.trajectory["alive"]), np.asarray(full.trajectory["arrived"])
        ended.append((~alive[:, :, 64] | arrived[:, :, 64], arrived[0, :, -1]))
    # Table 3's trials have all ended by the second block, in bumps; then one by arrival.
    assert ended[0][0].all() and not ended[0][1].any()
    assert ended[1][0].all() and ended[1][1].tolist() == [True, False]
