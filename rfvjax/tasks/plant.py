"""The recurrent plant-control benchmark of the paper's section 5.1 (its Table 1).

Plant (nonlinear, second order, with memory)::

    y_p(t+1) = y_p(t) y_p(t-1) (y_p(t) + 2.5) / (1 + y_p(t)^2 + y_p(t-1)^2) + u(t)

Reference model to track::

    y_r(t+1) = 0.6 y_r(t) + 0.2 y_r(t-1) + r(t),   r(t) = 0.2 sin(2 pi t / 25) + 0.4 sin(pi t / 32)

The paper writes ``k`` for ``t`` in the last term of ``r``; we read it as ``t``. Its source
(Juang 2002, TRFN, example 3) was not available to us, so the remaining choices are ours and
fixed here, for anyone comparing numbers:

* **Controller inputs** ``x(t) = [y_r(t+1), y_p(t)]``: the desired next output and the current
  output. The plant also depends on ``y_p(t-1)``, which the controller does not see: its one
  **internal unit** is what can carry it over (it can learn ``h'(t) = I_2(t)``, the normalised
  ``y_p(t)``, exactly, since consequents are linear in the normalised inputs).
* **Output** ``u(t)``, the control, unbounded.
* **Normalisation**: both inputs map from [-2.5, 2.5] to [0, 1] (then clip); the internal unit
  lives in [0, 1] (the controller's default).
* **Initial state**: ``y_p(0) = y_p(-1) = y_r(0) = y_r(-1) = 0`` and ``h(0) = 0``.
* **Horizon** ``t = 0 .. 249``: 250 control steps, producing ``y_p(1) .. y_p(250)``.
* **Fitness** (minimised): ``RMS = sqrt(mean_t (y_r(t+1) - y_p(t+1))^2)`` over those 250
  samples. A rollout that overflows scores ``+inf`` (the worst).
* **Rule count** 4 to 40 (capacity 40; 4 = n + 1 is the fewest rules that span the 3-D
  rule-input space); the GA's initial individuals draw 4 to 12 rules.

Every function is pure and jittable; :func:`population_rms` vmaps over a population, and
``jax.vmap`` of it over runs is what the ``rfvjax plant`` command runs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rfvjax.controller import Controller, ControllerSpec, population_closed_loop
from rfvjax.ordered import fmean

__all__ = ["T", "BOUNDS", "CAPACITY", "MIN_RULES", "PAPER_TABLE1", "TRAINING_EXCITATIONS", "make_spec", "excitation",
           "reference", "training_references", "plant_next", "simulate", "simulate_population", "rms", "tracking_rms",
           "population_rms", "paper_fitness", "multi_reference_rms", "training_fitness"]

T = 250  # control steps
BOUNDS = (-2.5, 2.5)  # normalisation range of both controller inputs
CAPACITY = 40  # the paper's maximum number of rules
MIN_RULES = 4  # the paper's minimum (n + 1 for n = 3 rule inputs)

# The paper's Table 1: RMS over 50 runs of 1200 generations (mean, best).
PAPER_TABLE1 = {
    "RFNN + GA": {"mean": 0.3911, "best": 0.0850},
    "TRFN + GA": {"mean": 0.0910, "best": 0.0536},
    "RFV": {"mean": 0.0775, "best": 0.0235},
}


# Extra excitations for training on more than the paper's reference (beyond the paper), in the
# order ``--train-references N`` takes them. Ours, fixed before any run: two sines each, periods
# from 12 to 100 steps and amplitudes summing to 0.5-0.6 like the paper's (0.2 + 0.4), never
# the held-out periods 20 and 50 (rfvjax.experiments.plant.HELD_OUT).
TRAINING_EXCITATIONS = (
    {"periods": (15.0, 40.0), "amplitudes": (0.3, 0.3)},
    {"periods": (30.0, 80.0), "amplitudes": (0.25, 0.35)},
    {"periods": (18.0, 45.0), "amplitudes": (0.35, 0.2)},
    {"periods": (35.0, 64.0), "amplitudes": (0.2, 0.4)},
    {"periods": (12.0, 28.0), "amplitudes": (0.3, 0.25)},
    {"periods": (22.0, 70.0), "amplitudes": (0.4, 0.2)},
    {"periods": (40.0, 100.0), "amplitudes": (0.3, 0.3)},
    {"periods": (25.0, 36.0), "amplitudes": (0.35, 0.25)},
)


def make_spec(capacity: int = CAPACITY, refactor_every: int = 64,
              out_of_hull: str = ControllerSpec.out_of_hull) -> ControllerSpec:
    """Two inputs [y_r(t+1), y_p(t)], one output u(t), one internal unit."""
    lo, hi = BOUNDS
    return ControllerSpec(n_inputs=2, n_outputs=1, n_internal=1, capacity=capacity, input_low=(lo, lo),
                          input_high=(hi, hi), refactor_every=refactor_every, out_of_hull=out_of_hull)


def excitation(T: int = T, *, periods=(25.0, 64.0), amplitudes=(0.2, 0.4), dtype=np.float64) -> np.ndarray:
    """r(t), t = 0 .. T-1. The defaults are the paper's: 0.2 sin(2 pi t / 25) + 0.4 sin(pi t / 32).

    Other ``periods``/``amplitudes`` give held-out references for generalisation checks.
    """
    t = np.arange(T, dtype=np.float64)
    r = sum(a * np.sin(2 * np.pi * t / p) for a, p in zip(amplitudes, periods))
    return np.asarray(r, dtype)


def reference(r: np.ndarray | None = None, dtype=np.float32) -> np.ndarray:
    """y_r(1) .. y_r(T) of the reference model driven by r(0) .. r(T-1) (zero initial state)."""
    r = excitation() if r is None else np.asarray(r, np.float64)
    y = np.zeros(len(r) + 2)  # y[0] = y_r(-1), y[1] = y_r(0)
    for t in range(len(r)):
        y[t + 2] = 0.6 * y[t + 1] + 0.2 * y[t] + r[t]
    return y[2:].astype(dtype)


def training_references(n_extra: int, dtype=np.float32) -> np.ndarray:
    """(1 + n_extra, T): the paper's reference, then the first ``n_extra`` of
    :data:`TRAINING_EXCITATIONS`."""
    if not 0 <= n_extra <= len(TRAINING_EXCITATIONS):
        raise ValueError(f"n_extra must be in [0, {len(TRAINING_EXCITATIONS)}], got {n_extra}")
    return np.stack([reference(dtype=dtype)] + [reference(excitation(**e), dtype) for e in
                                                TRAINING_EXCITATIONS[:n_extra]])


def plant_next(yp, yp_prev, u):
    """y_p(t+1) from y_p(t), y_p(t-1) and u(t) (works on floats, NumPy and JAX arrays)."""
    return yp * yp_prev * (yp + 2.5) / (1.0 + yp * yp + yp_prev * yp_prev) + u


def _loop(yr):
    """The plant as an environment for the closed loop: state (t, y_p(t), y_p(t-1))."""

    def observe(env):
        t, yp, _ = env
        return jnp.stack([yr[t], yp])

    def advance(env, y):
        t, yp, yp_prev = env
        u = y[0]
        nxt = plant_next(yp, yp_prev, u)
        return (t + 1, nxt, yp), (nxt, u)

    return observe, advance


# Jitted with the spec static: repeated calls from Python (a notebook loop, say) reuse one
# compiled program instead of tracing and compiling the closed loop afresh every time.
@functools.partial(jax.jit, static_argnums=0)
def simulate(spec: ControllerSpec, ctrl: Controller, yr: jax.Array):
    """Closed-loop run of one controller against the reference ``yr`` = y_r(1) .. y_r(T).

    Returns (yp (T,) = y_p(1) .. y_p(T), u (T,), h (T,) internal unit, converged (T,) bool).
    """
    out = simulate_population(spec, jax.tree.map(lambda a: a[None], ctrl), yr, compact=False)
    return jax.tree.map(lambda a: a[0], out)


@functools.partial(jax.jit, static_argnums=0, static_argnames="compact")
def simulate_population(spec: ControllerSpec, pop: Controller, yr: jax.Array, *, compact: bool = True):
    """:func:`simulate` for a population (leading axis P): every array gets a leading P axis."""
    dt = pop.sites.dtype
    yr = jnp.asarray(yr, dt)
    P = pop.sites.shape[0]
    zero = jnp.zeros((P,), dt)
    env0 = (jnp.zeros((P,), jnp.int32), zero, zero)  # (t, y_p(t), y_p(t-1)), all zero
    _, (yp, u), hs, conv = population_closed_loop(spec, pop, *_loop(yr), env0, yr.shape[0], compact=compact)
    return yp, u, hs[..., 0], conv


def tracking_rms(yr, yp):
    """The fitness from a rollout's outputs: RMS of yr - yp over the last axis, +inf if not finite."""
    e = jnp.sqrt(fmean((yr - yp) ** 2))  # fixed order: the same bits in any batch (rfvjax.ordered)
    return jnp.where(jnp.isfinite(e), e, jnp.inf)


@functools.partial(jax.jit, static_argnums=0)
def rms(spec: ControllerSpec, ctrl: Controller, yr: jax.Array) -> jax.Array:
    """The fitness: RMS tracking error over the horizon (+inf when the loop overflowed)."""
    yp = simulate(spec, ctrl, yr)[0]
    return tracking_rms(jnp.asarray(yr, yp.dtype), yp)


def population_rms(spec: ControllerSpec, yr: jax.Array):
    """A fitness function for :func:`rfvjax.evolution.evolve`: population -> (P,) RMS."""
    # A NumPy constant, not a jax array: made inside a trace (a first call under jit), a jax
    # array would be that trace's tracer, and a cached fitness function would leak it.
    yr = np.asarray(yr)

    def fitness(pop):
        yp = simulate_population(spec, pop, yr)[0]
        return tracking_rms(yr.astype(yp.dtype), yp)

    return fitness


@functools.lru_cache(maxsize=8)
def paper_fitness(spec: ControllerSpec):
    """:func:`population_rms` on the paper's reference, cached so that repeated GA calls share
    one compiled program (``evolve`` caches on the fitness function's identity)."""
    return population_rms(spec, reference())


def _multi_loop(yrs):
    """:func:`_loop` with one reference per individual: state (t, reference index, y_p(t), y_p(t-1))."""

    def observe(env):
        t, k, yp, _ = env
        return jnp.stack([yrs[k, t], yp])

    def advance(env, y):
        t, k, yp, yp_prev = env
        nxt = plant_next(yp, yp_prev, y[0])
        return (t + 1, k, nxt, yp), nxt

    return observe, advance


def multi_reference_rms(spec: ControllerSpec, yrs):
    """A fitness function over several references ``yrs`` (M, T): population -> (P,) RMS over
    all M T samples (the square root of the mean of the references' mean squared errors).

    Every individual runs once per reference in one batch of M P closed loops. With M = 1 it is
    :func:`population_rms` of that reference, to rounding.
    """
    yrs = np.asarray(yrs)
    if yrs.ndim != 2:
        raise ValueError(f"yrs must have shape (M, T), got {yrs.shape}")
    M, Tr = yrs.shape

    def fitness(pop):
        dt = pop.sites.dtype
        P = pop.sites.shape[0]
        tiled = jax.tree.map(lambda a: jnp.tile(a, (M,) + (1,) * (a.ndim - 1)), pop)  # (M P, ...), reference-major
        k = jnp.repeat(jnp.arange(M, dtype=jnp.int32), P)
        zero = jnp.zeros((M * P,), dt)
        env0 = (jnp.zeros((M * P,), jnp.int32), k, zero, zero)
        _, yp, _, _ = population_closed_loop(spec, tiled, *_multi_loop(jnp.asarray(yrs, dt)), env0, Tr)
        err = (jnp.asarray(yrs, dt)[k] - yp) ** 2  # (M P, T)
        mse = fmean(err).reshape(M, P)  # fixed-order means (rfvjax.ordered): batch-invariant
        e = jnp.sqrt(fmean(mse.T))
        return jnp.where(jnp.isfinite(e), e, jnp.inf)

    return fitness


@functools.lru_cache(maxsize=8)
def training_fitness(spec: ControllerSpec, n_extra: int = 0):
    """The GA's fitness with ``n_extra`` training references beside the paper's (0: the paper's
    own, :func:`paper_fitness`), cached like it."""
    if n_extra == 0:
        return paper_fitness(spec)
    return multi_reference_rms(spec, training_references(n_extra))
