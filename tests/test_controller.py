"""Recurrent TS inference against a plain Python loop over scipy memberships."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import scipy_membership
from rfvjax import controller as C
from rfvjax import rules
from rfvjax.tasks.khepera import apriori_path

# The reference loop below uses scipy's Delaunay of the sites: the least-virtual rule's oracle.
SPEC = C.ControllerSpec(n_inputs=2, n_outputs=1, n_internal=1, capacity=12, out_of_hull="least-virtual",
                        input_low=(-2.0, 0.0),
                        input_high=(2.0, 1.0))
_rollout = jax.jit(lambda ctrl, xs, h0: C.rollout(SPEC, ctrl, xs, h0))


def _random_controller(rng, n_rules=11, jitter=0.0):
    K, n, o = SPEC.capacity, SPEC.n_rule_inputs, SPEC.n_rule_outputs
    sites = np.zeros((K, n))
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T.astype(float)
    # Jittered corners are in general position (exact cube corners are co-spherical, and scipy
    # may split their ties differently) and their hull still covers [jitter, 1 - jitter]^3.
    corners = np.abs(corners - rng.uniform(0, jitter, corners.shape))
    sites[:n_rules] = np.vstack([corners, rng.random((n_rules - 8, n))])
    coeffs = rng.normal(size=(K, o, n + 1)) * 0.5
    # Internal unit: h' = 0.5 + small terms, so the recurrent query stays inside that hull.
    coeffs[:, 1, 0] = 0.5
    coeffs[:, 1, 1:] *= 0.4
    active = np.arange(K) < n_rules
    return C.Controller(jnp.asarray(sites, jnp.float32), jnp.asarray(coeffs, jnp.float32), jnp.asarray(active),
                        jnp.zeros(K, bool))


def _reference_rollout(ctrl, xs, h0):
    """Paper eqs. 2-5 step by step in NumPy, memberships from scipy's Delaunay."""
    sites, coeffs, active = (np.asarray(a, np.float64) for a in ctrl[:3])
    active = active.astype(bool)
    lo, hi = np.array(SPEC.input_low), np.array(SPEC.input_high)
    h, ys, hs = np.array(h0, float), [], []
    for x in xs:
        I = np.concatenate([np.clip((x - lo) / (hi - lo), 0, 1), np.clip(h, 0, 1)])
        mu = np.zeros(SPEC.capacity)
        mu[active] = scipy_membership(sites[active], I[None])[0][0]
        O = sum(mu[k] * (coeffs[k, :, 0] + coeffs[k, :, 1:] @ I) for k in range(SPEC.capacity))
        ys.append(O[:1])
        h = O[1:]
        hs.append(h)
    return np.array(ys), np.array(hs)


def test_rollout_matches_python_loop():
    rng = np.random.default_rng(0)
    ctrl = _random_controller(rng, jitter=0.08)
    T = 150
    xs = np.c_[1.4 * np.sin(np.arange(T) / 7.0), 0.5 + 0.35 * np.cos(np.arange(T) / 11.0)]
    ys, hs, conv = _rollout(ctrl, jnp.asarray(xs, jnp.float32), jnp.array([0.3]))
    ys_ref, hs_ref = _reference_rollout(ctrl, xs, [0.3])
    assert bool(np.all(conv)) and np.all(np.isfinite(ys_ref))
    assert np.ptp(hs_ref) > 0.1  # the internal unit really moves
    np.testing.assert_allclose(np.asarray(ys), ys_ref, atol=5e-4)
    np.testing.assert_allclose(np.asarray(hs), hs_ref, atol=5e-4)


def test_internal_values_are_clipped_when_fed_back():
    rng = np.random.default_rng(5)
    ctrl = _random_controller(rng)
    c = np.zeros(ctrl.coeffs.shape, np.float32)
    c[:, 0, 3] = 1.0  # y = I_h, the normalised internal input
    c[:, 1, 0] = 3.0  # h' = 3, outside [internal_low, internal_high] = [0, 1]
    ctrl = ctrl._replace(coeffs=jnp.asarray(c))
    ys, hs, _ = _rollout(ctrl, jnp.zeros((5, 2)) + jnp.array([0.0, 0.5]), jnp.array([0.25]))
    np.testing.assert_allclose(np.asarray(hs)[:, 0], 3.0, atol=1e-5)  # reported raw
    np.testing.assert_allclose(np.asarray(ys)[:, 0], [0.25, 1, 1, 1, 1], atol=1e-5)  # fed back clipped


def test_single_linear_consequent_is_reproduced():
    rng = np.random.default_rng(1)
    ctrl = _random_controller(rng)
    a = np.array([0.2, 1.0, -0.5, 0.3])  # one linear function of I for every rule and output
    ctrl = ctrl._replace(coeffs=jnp.broadcast_to(jnp.asarray(a, jnp.float32), ctrl.coeffs.shape))
    xs = rng.uniform(-2, 2, (40, 2)) * np.array([1, 0.25]) + np.array([0, 0.5])
    ys, hs, _ = _rollout(ctrl, jnp.asarray(xs, jnp.float32), jnp.array([0.5]))
    h_prev = np.r_[0.5, np.asarray(hs)[:-1, 0]]
    I = np.c_[(xs - [-2, 0]) / [4, 1], np.clip(h_prev, 0, 1)]
    np.testing.assert_allclose(np.asarray(ys)[:, 0], a[0] + I @ a[1:], atol=1e-5)


@pytest.mark.slow
def test_population_vmap_and_gradient():
    rng = np.random.default_rng(2)
    pop = jax.tree.map(lambda *a: jnp.stack(a), *[_random_controller(rng) for _ in range(3)])
    xs = jnp.asarray(rng.uniform(-1, 1, (3, 30, 2)), jnp.float32)
    ys, hs, conv = jax.vmap(_rollout, in_axes=(0, 0, None))(pop, xs, jnp.zeros(1))
    assert ys.shape == (3, 30, 1) and hs.shape == (3, 30, 1) and bool(conv.all())
    for p in range(3):  # batched == one at a time
        one = jax.tree.map(lambda a: a[p], pop)
        np.testing.assert_allclose(np.asarray(_rollout(one, xs[p], jnp.zeros(1))[0]), np.asarray(ys[p]), atol=1e-6)
    # The consequents are differentiable through the recurrent rollout (for optax fine-tuning).
    one = jax.tree.map(lambda a: a[0], pop)
    loss = lambda c: jnp.mean(C.rollout(SPEC, one._replace(coeffs=c), xs[0], jnp.zeros(1))[0] ** 2)  # noqa: E731
    g = jax.grad(loss)(one.coeffs)
    assert g.shape == one.coeffs.shape and bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0
    eps = 1e-2
    d = jnp.zeros_like(one.coeffs).at[0, 0, 0].set(eps)
    fd = (loss(one.coeffs + d) - loss(one.coeffs - d)) / (2 * eps)
    assert float(g[0, 0, 0]) == pytest.approx(float(fd), rel=0.05, abs=1e-4)


def test_table3_apriori_rules_behave_as_described():
    spec, ctrl = rules.load(apriori_path())
    assert spec.n_rule_inputs == 6 and int(ctrl.active.sum()) == 6 and bool(ctrl.frozen[:6].all())
    # Free road, light seen -> full speed and the flag goes up; then an obstacle ahead with the
    # flag set -> right motor only (turn left), and the flag is reset.
    xs = jnp.array([[0, 0, 0, 0, 1.0], [0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0], [0, 0, 0, 0, 0]])
    ys, hs, _ = C.rollout(spec, ctrl, xs, jnp.zeros(1))
    np.testing.assert_allclose(np.asarray(ys), [[1, 1], [1, 1], [0, 1], [1, 1]], atol=1e-5)
    np.testing.assert_allclose(np.asarray(hs)[:, 0], [1, 1, 0, 0], atol=1e-5)


_OUT_OF_HULL = ["least-virtual", "large-simplex"]


@pytest.mark.parametrize("rule", _OUT_OF_HULL)
def test_table3_flag_latch_is_the_stated_tie_break(rule):
    """The four Table 3 sites with C = 0 are the corners of a square in (G, y1): co-circular, so
    two triangulations are Delaunay. The one stated in rfvjax.delaunay (the diagonal from
    (G, y1) = (1, 0) to (0, 1)) gives the latch y1' = min(1, y1 + G) of the paper's text ("set
    to 1 when light is present, the previous value if no light is measured"); the other
    diagonal would give y1' = max(G, y1), which never climbs above the lamp's reading."""
    spec, ctrl = rules.load(apriori_path(), spec=C.ControllerSpec(5, 2, 1, 32, out_of_hull=rule))
    g = np.linspace(0.0, 1.0, 9, dtype=np.float32)
    G, Y = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    x = np.zeros((G.size, 5), np.float32)
    x[:, 4] = G

    def one(xx, h):
        ss = C.prepare(spec, ctrl)
        return C.step(spec, ctrl, ss, C.init_state(spec, ctrl, ss, xx, h), xx)[1].h[0]

    h = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(x), jnp.asarray(Y[:, None])))
    np.testing.assert_allclose(h, np.minimum(1.0, Y + G), atol=1e-5)
    # The triangulation itself: (G, y1) = (0.5, 0.25) lies in the triangle of corners 00, 10, 01.
    mu = np.asarray(C.delaunay.membership(ctrl.sites, ctrl.active, jnp.array([0, 0, 0, 0, 0.5, 0.25]),
                                          out_of_hull=rule))
    np.testing.assert_allclose(mu[:4], [0.25, 0.25, 0.5, 0.0], atol=1e-6)  # sites 00, 01, 10, 11 in (G, y1)
    # The query lies on a face of its simplex, so a basic site has weight 0 up to rounding
    # (3e-8 from some starts of the cold search), like site 11 above.
    np.testing.assert_allclose(mu[4:], 0.0, atol=1e-6)


def test_spec_validation():
    with pytest.raises(ValueError, match="out_of_hull must be one of 'large-simplex', 'least-virtual'"):
        C.ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=4, out_of_hull="nearest")
    with pytest.raises(ValueError, match="input_low"):
        C.ControllerSpec(n_inputs=2, n_outputs=1, n_internal=0, capacity=4, input_low=(0.0,), input_high=(1.0, 1.0))
    with pytest.raises(ValueError, match="strictly below"):
        C.ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=4, input_low=(1.0,), input_high=(1.0,))
    with pytest.raises(ValueError, match="capacity"):
        C.ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=0)


@pytest.mark.slow
def test_static_controller_without_internal_units():
    spec = C.ControllerSpec(n_inputs=1, n_outputs=1, n_internal=0, capacity=4)
    ctrl = C.Controller(jnp.array([[0.0], [1.0], [0.5], [0.0]]),
                        jnp.array([[[1.0, 0]], [[0, 2]], [[0.5, 0]], [[0, 0]]]),
                        jnp.array([True, True, True, False]), jnp.zeros(4, bool))
    ys, hs, conv = C.rollout(spec, ctrl, jnp.array([[0.0], [0.25], [1.0]]))
    assert hs.shape == (3, 0) and bool(conv.all())
    # mu at 0.25: half on site 0 (1.0), half on site 2 (0.5 + 0 * x) -> 0.75
    np.testing.assert_allclose(np.asarray(ys[:, 0]), [1.0, 0.75, 2.0], atol=1e-6)


_step = jax.jit(lambda ctrl, ss, state, x: C.step(SPEC, ctrl, ss, state, x))
_refresh = jax.jit(lambda ss, state, x: C.refresh(SPEC, ss, state, x))


def test_step_loop_equals_rollout_and_closed_loop():
    # One output path: a Python loop of `step` (refreshing the basis at the loops' cadence) gives
    # what `rollout` and `closed_loop` give, with a duplicated site whose weight is shared.
    rng = np.random.default_rng(3)
    ctrl = _random_controller(rng, jitter=0.08)
    ctrl = ctrl._replace(sites=ctrl.sites.at[10].set(ctrl.sites[9]))  # a duplicate pair
    T = 150  # > SPEC.refactor_every: the refresh cadence matters
    xs = jnp.asarray(np.c_[1.4 * np.sin(np.arange(T) / 5.0), 0.5 + 0.4 * np.cos(np.arange(T) / 9.0)], jnp.float32)
    h0 = jnp.array([0.3])
    ss = C.prepare(SPEC, ctrl)
    state = C.init_state(SPEC, ctrl, ss, xs[0], h0)
    ys, hs = [], []
    for t in range(T):
        if t % SPEC.refactor_every == 0:
            state = _refresh(ss, state, xs[t])
        y, state = _step(ctrl, ss, state, xs[t])
        ys.append(y)
        hs.append(state.h)
    ys, hs = np.array(ys), np.array(hs)
    assert np.ptp(hs) > 0.1  # the internal unit really moves
    ys_r, hs_r, conv = _rollout(ctrl, xs, h0)
    assert bool(np.all(conv))
    np.testing.assert_allclose(np.asarray(ys_r), ys, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(hs_r), hs, rtol=0, atol=1e-6)
    # closed_loop with the inputs as its environment: the same outputs again.
    _, ys_c, hs_c, _ = jax.jit(lambda c: C.closed_loop(SPEC, c, lambda t: xs[t], lambda t, y: (t + 1, y),
                                                       jnp.zeros((), jnp.int32), T, h0))(ctrl)
    np.testing.assert_array_equal(np.asarray(ys_c).reshape(T, 1), np.asarray(ys_r))
    np.testing.assert_array_equal(np.asarray(hs_c), np.asarray(hs_r))


# --- population_outcome: lanes that are done stop being stepped --------------------------------

_OUT_SPEC = C.ControllerSpec(n_inputs=2, n_outputs=1, n_internal=1, capacity=12, refactor_every=8)


def _toy_loop():
    """A 1-D walker per lane: inputs (position, speed), its step moves by the output. Leaving
    [0.1, 0.9] below ends the trial (a bump: no more credit), above it too (arrival: 1 per step
    from then on): the two ways a Khepera trial ends."""

    def observe(env):
        return jnp.stack([env["pos"], env["v"]])

    def advance(env, y):
        v = jnp.clip(y[0], -1.0, 1.0) * 0.05
        pos = env["pos"] + v
        arrived = env["arrived"] | (env["alive"] & (pos > 0.9))
        alive = env["alive"] & ~((pos < 0.1) & ~arrived)
        term = jnp.where(arrived, 1.0, jnp.abs(v) * 7.3)
        acc = env["acc"] + jnp.where(env["alive"], term, 0.0)
        return {"pos": pos, "v": v, "alive": alive, "arrived": arrived, "acc": acc}, ()

    def done(env):
        return ~env["alive"] | env["arrived"]

    def catch_up(env, k):
        credit = env["alive"] & env["arrived"]
        return {**env, "acc": jax.lax.fori_loop(0, k, lambda i, a: jnp.where(credit, a + 1.0, a), env["acc"])}

    return observe, advance, done, catch_up


def test_population_outcome_equals_the_full_loop_bit_for_bit():
    observe, advance, done, catch_up = _toy_loop()
    rng = np.random.default_rng(11)
    B, T = 12, 45  # five blocks of 8 and a remainder of 5
    pops = [C.Controller(*(jnp.stack(a) for a in zip(*[_random_controller(rng, n_rules=9 + i % 3)
                                                          for i in range(B)]))) for _ in range(3)]
    env0 = {"pos": jnp.asarray(rng.uniform(0.3, 0.7, B), jnp.float32), "v": jnp.zeros(B, jnp.float32),
            "alive": jnp.ones(B, bool), "arrived": jnp.zeros(B, bool), "acc": jnp.zeros(B, jnp.float32)}
    full = jax.jit(lambda p, e: C.population_closed_loop(_OUT_SPEC, p, observe, advance, e, T)[0])
    out = jax.jit(lambda p, e: C.population_outcome(_OUT_SPEC, p, observe, advance, e, T, done=done,
                                                    catch_up=catch_up))
    # The last case starts every lane beside the exit (0.88) or the wall (0.12), driving towards
    # it: every trial ends within the first block, half by arrival, and the rest is caught up.
    towards = jnp.where(jnp.arange(B) % 2, 2.0, -2.0)[:, None]
    cases = [(pops[0], env0), (pops[1], env0),
             (pops[2]._replace(coeffs=pops[2].coeffs.at[:, :, 0, 0].set(towards)),
              {**env0, "pos": jnp.where(jnp.arange(B) % 2, 0.88, 0.12).astype(jnp.float32)})]
    for pop, e in cases:
        a, b = full(pop, e), out(pop, e)
        np.testing.assert_array_equal(np.asarray(a["acc"]), np.asarray(b["acc"]))
        np.testing.assert_array_equal(np.asarray(a["alive"]), np.asarray(b["alive"]))
    assert bool(np.all(done(a))) and 0 < int(np.sum(np.asarray(a["arrived"]))) < B


def test_population_outcome_skips_the_blocks_where_every_trial_has_ended():
    observe, advance, done, catch_up = _toy_loop()

    def counting(env, y):
        new, rec = advance(env, y)
        return {**new, "steps": env["steps"] + 1}, rec

    rng = np.random.default_rng(2)
    B, T = 4, 40
    pop = C.Controller(*(jnp.stack(a) for a in zip(*[_random_controller(rng) for _ in range(B)])))
    env0 = {"pos": jnp.full(B, 0.5, jnp.float32), "v": jnp.zeros(B, jnp.float32), "alive": jnp.ones(B, bool),
            "arrived": jnp.zeros(B, bool), "acc": jnp.zeros(B, jnp.float32), "steps": jnp.zeros(B, jnp.int32)}
    run = jax.jit(lambda e: C.population_outcome(_OUT_SPEC, pop, observe, counting, e, T, done=done,
                                                 catch_up=catch_up)["steps"])
    # Every trial over before the start: nothing runs. One live lane: every lane runs with it.
    assert np.asarray(run({**env0, "alive": jnp.zeros(B, bool)})).tolist() == [0] * B
    one = np.asarray(run({**env0, "alive": jnp.asarray([False, False, True, False])}))
    assert len(set(one.tolist())) == 1 and one[0] > 0 and one[0] % _OUT_SPEC.refactor_every in (0, T % 8)
