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
    bound = sim.fitness_bound(FAMILY, 500)
    # The same bound by a plain loop: full speed along the route, no proximity penalty.
    for sc, b in zip(FAMILY, bound):
        ref, left = 0.0, sc.path_length
        for _ in range(500):
            ref += 1 - min(max(left / sc.max_distance, 0.0), 1.0)
            left -= robot.MAX_SPEED * mjcf.CONTROL_PERIOD
        assert b == pytest.approx(ref / 500, abs=1e-12)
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


@pytest.mark.slow
def test_noise_needs_a_key_and_is_reproducible():
    noisy = sim.TaskConfig(steps=80, sensor_noise=0.05, motor_noise=0.1)
    pop = _controllers()
    with pytest.raises(ValueError, match="explicit key"):
        sim.evaluate(WORLD2, SPEC, pop, noisy)
    with pytest.raises(ValueError, match="noise-free"):
        sim.fitness_fn(WORLD2, SPEC, noisy)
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
