"""RFV rule bases: static spec, controller pytree, one inference step and the recurrent rollout.

Paper eqs. 2-5 (Kavka, Schoenauer, Roggero, GECCO 2005). A controller has ``l`` external inputs
``x``, ``r`` internal units ``h`` and ``m`` external outputs ``y``. Its rules see the normalised
input ``I = x:h`` (length ``n = l + r``, every coordinate in [0, 1]) and produce

    O_i = sum_k mu_k(I) (a_k0^i + sum_j a_kj^i I_j),      i = 1 .. m + r,

where ``mu`` is the Delaunay-simplex membership (:mod:`rfvjax.delaunay`).

Conventions (the paper writes both ``v:y`` and ``y:v``):

* ``O = y : h'``: the first ``m`` entries are the external outputs, the last ``r`` are the
  internal values fed back at the next step. This is also the column order of the paper's
  Table 3 (``v1, v2`` motors, then ``y1``).
* Consequents act on the *normalised* input ``I``; column 0 of a coefficient row is the
  constant term ``a_k0``.
* External inputs are mapped from ``[input_low, input_high]`` to [0, 1]; internal values from
  ``[internal_low, internal_high]`` (default [0, 1]). Both are then **clipped** to [0, 1], for
  the memberships and the consequents alike: an internal unit can never drive the query out
  of the domain, a value outside its bounds acts exactly like the nearest bound, and outputs
  never extrapolate beyond what the rules cover. The raw (unclipped) internal value is what
  the rollout reports as the internal trace.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax import delaunay
from rfvjax.ordered import first, matvec, twice, vecmat

__all__ = ["ControllerSpec", "Controller", "InferenceState", "prepare", "init_state", "step", "refresh", "closed_loop",
           "population_closed_loop", "population_outcome", "rollout", "empty", "normalize_inputs"]


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """Static shape information (Python values; fixes compiled shapes)."""

    n_inputs: int  # l, external inputs
    n_outputs: int  # m, external outputs
    n_internal: int  # r, internal (recurrent) units
    capacity: int  # K, maximum number of rules
    input_low: tuple = ()  # (l,) lower input bounds, default 0
    input_high: tuple = ()  # (l,) upper input bounds, default 1
    internal_low: tuple = ()  # (r,) default 0
    internal_high: tuple = ()  # (r,) default 1
    refactor_every: int = 64  # rebuild the LP basis inverse this often in rollouts
    # How memberships extend beyond the sites' convex hull (rfvjax.delaunay.OUT_OF_HULL): part
    # of what a controller computes, so rule files store it and resumed runs check it.
    out_of_hull: str = delaunay.DEFAULT_OUT_OF_HULL

    def __post_init__(self):
        delaunay.check_out_of_hull(self.out_of_hull)
        for name in ("n_inputs", "n_outputs", "n_internal", "capacity", "refactor_every"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"ControllerSpec.{name} must be a non-negative int, got {v!r}")
        if self.n_inputs + self.n_internal < 1 or self.n_outputs + self.n_internal < 1:
            raise ValueError("a controller needs at least one input and one output")
        if self.capacity < 1:
            raise ValueError("ControllerSpec.capacity must be >= 1")
        for lo_name, hi_name, size in (("input_low", "input_high", self.n_inputs),
                                       ("internal_low", "internal_high", self.n_internal)):
            lo = tuple(float(v) for v in getattr(self, lo_name)) or (0.0,) * size
            hi = tuple(float(v) for v in getattr(self, hi_name)) or (1.0,) * size
            if len(lo) != size or len(hi) != size:
                raise ValueError(f"{lo_name}/{hi_name} must have {size} entries, got {len(lo)} and {len(hi)}")
            if any(not (h > l) for l, h in zip(lo, hi)) or not np.all(np.isfinite(lo + hi)):
                raise ValueError(f"{lo_name} must be finite and strictly below {hi_name}: {lo} vs {hi}")
            object.__setattr__(self, lo_name, lo)
            object.__setattr__(self, hi_name, hi)

    @property
    def n_rule_inputs(self) -> int:
        """n = l + r, the dimension of the sites."""
        return self.n_inputs + self.n_internal

    @property
    def n_rule_outputs(self) -> int:
        """m + r, the number of coefficient rows per rule."""
        return self.n_outputs + self.n_internal


class Controller(NamedTuple):
    """One RFV controller at fixed capacity K. Vmap or stack it for populations."""

    sites: jax.Array  # (K, l+r) float in [0, 1]
    coeffs: jax.Array  # (K, m+r, l+r+1) float; [..., 0] is the constant term
    active: jax.Array  # (K,) bool
    frozen: jax.Array  # (K,) bool: a-priori rules evolution must not change


class InferenceState(NamedTuple):
    """Recurrent state carried between steps."""

    h: jax.Array  # (r,) raw internal values
    lp: delaunay.LPState  # the previous step's optimal basis (warm start)


def empty(spec: ControllerSpec, dtype=jnp.float32) -> Controller:
    """A controller with no active rule (fill it with ``.at[]`` or load a rule file)."""
    K, n, o = spec.capacity, spec.n_rule_inputs, spec.n_rule_outputs
    return Controller(jnp.zeros((K, n), dtype), jnp.zeros((K, o, n + 1), dtype), jnp.zeros((K,), bool),
                      jnp.zeros((K,), bool))


def normalize_inputs(spec: ControllerSpec, x: jax.Array, h: jax.Array) -> jax.Array:
    """I = x:h mapped to the unit cube (clipped, see module docstring).

    A NaN input (a closed loop that has already overflowed) becomes 0: its outputs are garbage
    either way, but a NaN query would keep the membership solver pivoting to its iteration cap
    at every step, and under vmap the whole batch would wait for it.
    """
    dt = x.dtype if spec.n_inputs else h.dtype
    lo, hi = jnp.asarray(spec.input_low, dt), jnp.asarray(spec.input_high, dt)
    ilo, ihi = jnp.asarray(spec.internal_low, dt), jnp.asarray(spec.internal_high, dt)
    xn = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    hn = jnp.clip((h - ilo) / (ihi - ilo), 0.0, 1.0)
    I = jnp.concatenate([xn, hn])
    return jnp.where(jnp.isnan(I), 0.0, I)


def prepare(spec: ControllerSpec, ctrl: Controller) -> delaunay.SiteSet:
    """The controller's site set, ready for repeated membership solves."""
    return delaunay.build(ctrl.sites, ctrl.active, spec.out_of_hull)


def init_state(spec: ControllerSpec, ctrl: Controller, ss: delaunay.SiteSet, x0: jax.Array,
               h0: jax.Array | None = None) -> InferenceState:
    """Cold-solves the first query so that :func:`step` can warm-start from it."""
    h0 = jnp.zeros((spec.n_internal,), ctrl.sites.dtype) if h0 is None else jnp.asarray(h0, ctrl.sites.dtype)
    lp = delaunay.solve_primal(ss, normalize_inputs(spec, jnp.asarray(x0, ctrl.sites.dtype), h0))
    return InferenceState(h=h0, lp=lp)


def _outputs(spec, G, ss, lp, I):
    """Outputs (y (m,), h' (r,)) from the n + 1 rules of the basis ``lp`` only, ``G`` being the
    duplicate-grouped coefficients (:func:`delaunay.grouped`): the rules outside the simplex
    have membership 0, so this equals weighing all K rules. The one output path of every step
    and loop."""
    K = ss.rep.shape[0]
    w = delaunay.basic_weights(ss, lp, I)
    g = G[jnp.minimum(lp.basis, K - 1)]  # (n+1, m+r, n+1); virtual vertices carry w = 0
    O = vecmat(w, g[..., 0] + matvec(g[..., 1:], I))
    return O[: spec.n_outputs], O[spec.n_outputs:]


def step(spec: ControllerSpec, ctrl: Controller, ss: delaunay.SiteSet, state: InferenceState, x: jax.Array):
    """One inference step: returns (y (m,), new state with h' (r,)), paper eqs. 2-5.

    The same computation as one step of :func:`closed_loop` (a Python loop of ``step``, with
    :func:`refresh` every ``spec.refactor_every`` steps, gives its outputs).
    """
    I = normalize_inputs(spec, x, state.h)
    # The basis search is discrete: gradients flow through the weights alone (see delaunay.weights).
    J = jax.lax.stop_gradient(I)
    lp = delaunay.recover(ss, delaunay.solve_dual(ss, state.lp, J), J)  # cold where the warm solve failed
    y, h_next = _outputs(spec, delaunay.grouped(ss, ctrl.coeffs), ss, lp, I)
    return y, InferenceState(h=h_next, lp=lp)


def refresh(spec: ControllerSpec, ss: delaunay.SiteSet, state: InferenceState, x: jax.Array) -> InferenceState:
    """Rebuilds the warm-start basis from scratch (call every few dozen steps in long loops)."""
    I = normalize_inputs(spec, x, state.h)
    return state._replace(lp=delaunay.refactor(ss, state.lp.basis, I))


def _prepared(spec: ControllerSpec, pop: Controller, observe, env0, h0):
    """What a population's closed loop starts from: (site sets, grouped coefficients, the
    batched observation, the first step's inference state), all with leading axis B."""
    B, dt = pop.sites.shape[0], pop.sites.dtype
    ss = jax.vmap(lambda c: prepare(spec, c))(pop)
    G = jax.vmap(delaunay.grouped)(ss, pop.coeffs)
    obs = jax.vmap(lambda env: jnp.asarray(observe(env), dt))
    h0 = jnp.zeros((B, spec.n_internal), dt) if h0 is None else jnp.broadcast_to(jnp.asarray(h0, dt),
                                                                                (B, spec.n_internal))
    state = jax.vmap(lambda c, s, x, h: init_state(spec, c, s, x, h))(pop, ss, obs(env0), h0)
    return ss, G, obs, state


def _block(spec: ControllerSpec, obs, advance, compact: bool, ss, G, carry, length: int):
    """``length`` closed-loop steps of a batch after refreshing its warm-start bases: one
    ``lax.scan``. Returns ((env, state), per-step (records, h, converged)), time-major."""
    solve = delaunay.solve_dual_batch if compact else jax.vmap(delaunay.solve_dual)
    norm = jax.vmap(lambda x, h: normalize_inputs(spec, x, h))

    def one(carry, _):
        env, state = carry
        I = norm(obs(env), state.h)
        # The basis search is discrete: gradients flow through the weights alone.
        J = jax.lax.stop_gradient(I)
        lp = delaunay.recover_batch(ss, solve(ss, state.lp, J), J)  # cold where a warm solve failed
        y, h = jax.vmap(lambda g, s, l, i: _outputs(spec, g, s, l, i))(G, ss, lp, I)
        env, rec = jax.vmap(advance)(env, y)
        return (env, InferenceState(h, lp)), (rec, h, lp.converged)

    env, state = carry
    x = obs(env)
    state = jax.vmap(lambda s, st, xx: refresh(spec, s, st, xx))(ss, state, x)
    return jax.lax.scan(one, (env, state), None, length=length)


def _blocks(spec: ControllerSpec, T: int, run, carry):
    """``run(carry, length)`` over T steps in blocks of ``spec.refactor_every`` (the warm-start
    bases are rebuilt at each block's start, which bounds the drift of the updated inverse).
    Returns (carry, per-step outputs (T, ...) or None where ``run`` gives none)."""
    R = max(1, min(spec.refactor_every, T))
    full, rest = divmod(T, R)
    carry, outs = jax.lax.scan(lambda c, _: run(c, R), carry, None, length=full)
    if outs is not None:
        outs = jax.tree.map(lambda a: a.reshape((full * R,) + a.shape[2:]), outs)
    if rest:
        carry, tail = run(carry, rest)
        if outs is not None:
            outs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs, tail)
    return carry, outs


def population_closed_loop(spec: ControllerSpec, pop: Controller, observe, advance, env0, T: int,
                           h0: jax.Array | None = None, *, compact: bool = True):
    """Runs a population of controllers (leading axis B), each in a loop with its own
    environment, for ``T`` steps in one ``lax.scan``.

    Each step, for every individual: ``x = observe(env)`` (external inputs (l,)), one inference
    step gives ``y`` (m,), then ``env, record = advance(env, y)``. ``observe`` and ``advance``
    are written for one individual; ``env0`` is batched like ``pop``. The warm-start basis is
    rebuilt every ``spec.refactor_every`` steps, which bounds the drift of the updated inverse.

    With ``compact`` the membership solves of the batch are compacted
    (:func:`delaunay.solve_dual_batch`): results are the same, but the batch no longer waits
    for its slowest lane at every pivot, which is most of the cost of a plain vmap.

    Returns:
      (final env, records (B, T, ...), hs (B, T, r) internal values produced at each step,
      converged (B, T) bool: whether every membership solve converged).
    """
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    B = pop.sites.shape[0]
    if B == 1:
        # XLA squeezes a batch of one away and fuses the loop differently, and fused multiply-
        # adds then round differently: a lone controller runs as two identical ones, so that
        # its results are bit for bit those it gets in any batch.
        h0 = None if h0 is None else twice(jnp.broadcast_to(jnp.asarray(h0, pop.sites.dtype), (1, spec.n_internal)))
        return first(population_closed_loop(spec, twice(pop), observe, advance, twice(env0), T, h0, compact=compact))
    ss, G, obs, state = _prepared(spec, pop, observe, env0, h0)
    carry, outs = _blocks(spec, T, lambda c, n: _block(spec, obs, advance, compact, ss, G, c, n), (env0, state))
    recs, hs, conv = jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), outs)  # time-major -> batch-major
    return carry[0], recs, hs.reshape((B, T, spec.n_internal)), conv


def population_outcome(spec: ControllerSpec, pop: Controller, observe, advance, env0, T: int,
                       h0: jax.Array | None = None, *, done, catch_up):
    """The final environments of :func:`population_closed_loop`, without the blocks in which
    every lane's remaining steps are known in advance.

    ``done(env)`` (one lane, () bool) says that a lane's remaining steps change what the caller
    reads of its environment only in a way ``catch_up(env, k)`` reproduces for k more steps (a
    robot that has bumped, or arrived and is only credited from then on); once true it must
    stay true. A block of ``spec.refactor_every`` steps runs, for the whole batch, only if some
    lane is not done at its start; the steps of the blocks skipped, the same for every lane, go
    to ``catch_up``. So a population whose trials all end early (Table 3's rules alone hit J1's wall
    at step 30) costs a block or two instead of the whole trial.

    The blocks that run are :func:`population_closed_loop`'s, the same ops on the same batch,
    so every lane's bits are the same. Gathering the live lanes into smaller batches was
    measured too: it cost 28% on a population whose lanes are mostly live, and is not done
    (``benchmarks/RESULTS.md``). Records, internal traces and convergence flags are not produced.

    Returns:
      the final env (leading axis B): that of :func:`population_closed_loop` in every leaf the
      caller's ``catch_up`` maintains.
    """
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    B = pop.sites.shape[0]
    if B == 1:  # as in population_closed_loop: a lone lane runs as two
        h0 = None if h0 is None else twice(jnp.broadcast_to(jnp.asarray(h0, pop.sites.dtype), (1, spec.n_internal)))
        return first(population_outcome(spec, twice(pop), observe, advance, twice(env0), T, h0, done=done,
                                        catch_up=catch_up))
    ss, G, obs, state = _prepared(spec, pop, observe, env0, h0)

    def run(carry, length):
        env, state, ran = carry

        def block():
            env2, state2 = _block(spec, obs, advance, True, ss, G, (env, state), length)[0]
            return env2, state2, ran + length

        return jax.lax.cond(jnp.all(jax.vmap(done)(env)), lambda: carry, block), None

    (env, _, ran), _ = _blocks(spec, T, run, (env0, state, jnp.zeros((), jnp.int32)))
    return jax.vmap(catch_up, in_axes=(0, None))(env, T - ran)


def closed_loop(spec: ControllerSpec, ctrl: Controller, observe, advance, env0, T: int, h0: jax.Array | None = None):
    """:func:`population_closed_loop` for one controller and one environment (vmap it freely).

    Returns (final env, records (T, ...), hs (T, r), converged (T,)).
    """
    one = lambda tree: jax.tree.map(lambda a: jnp.asarray(a)[None], tree)  # noqa: E731
    h0 = None if h0 is None else jnp.asarray(h0)[None]
    out = population_closed_loop(spec, one(ctrl), observe, advance, one(env0), T, h0, compact=False)
    return jax.tree.map(lambda a: a[0], out)


def rollout(spec: ControllerSpec, ctrl: Controller, xs: jax.Array, h0: jax.Array | None = None):
    """Runs the controller over external inputs xs (T, l) with ``lax.scan`` (open loop).

    Returns:
      (ys (T, m), hs (T, r), converged (T,) bool): outputs, the internal values produced at each
      step (fed back at the next), and whether every membership solve converged.
    """
    xs = jnp.asarray(xs, ctrl.sites.dtype)
    T = xs.shape[0]
    _, ys, hs, conv = closed_loop(spec, ctrl, lambda t: xs[t], lambda t, y: (t + 1, y), jnp.zeros((), jnp.int32),
                                  T, h0)
    return ys.reshape((T, spec.n_outputs)), hs, conv
