"""Lamarckian gradient fine-tuning with optax (beyond the paper): consequents, optionally sites.

With the sites (hence every membership's simplex) held fixed, a rule base's outputs are linear
in its consequent coefficients, and a recurrent rollout is differentiable in them through the
fed-back internal values. Inside a simplex the memberships are ``B^-1 [x; 1]`` for the basis
of its sites, so they are differentiable in the site coordinates too (continuous across
simplex boundaries, with kinks there). :func:`finetune` runs a few Adam steps on the
consequents (and, with ``FinetuneConfig.sites``, the sites) of the best individuals of each
population and writes the improved values back (Lamarckian evolution: the learned traits are
inherited).

* Only active, non-frozen rules move: a-priori rules and inactive slots stay bit-identical.
* Sites stay in the unit cube (clipped after each step). A moved site may change the
  triangulation; every candidate is scored by the task's own fitness, so that is accounted for.
* Each individual is its own problem: gradients are clipped per individual, NaN gradients (a
  rollout that overflowed) are zeroed, and an individual keeps the best values seen (possibly
  its own: fitness never gets worse).
* The fitness function is the task's own, batched over individuals; it must be differentiable
  in the coefficients (and the sites). The membership search itself is discrete and not
  differentiated (see :func:`rfvjax.controller.population_closed_loop`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from rfvjax.controller import Controller
from rfvjax.delaunay.compaction import where_lanes
from rfvjax.ordered import fsum

__all__ = ["FinetuneConfig", "finetune"]


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Static settings of the fine-tuning (hashable, so compiled programs are cached on it)."""

    steps: int = 20  # Adam steps per fine-tuning
    learning_rate: float = 0.01
    top: int = 5  # individuals fine-tuned per population (the best by fitness)
    every: int = 100  # generations between fine-tunings inside evolve (the last generation always)
    clip: float = 1.0  # per-individual gradient norm clip
    sites: bool = False  # also move the sites (else only the consequents)
    # Adam's steps are about one learning rate per coordinate whatever the gradient's scale:
    # sites live in the unit cube, where 0.01 a step would sweep a site across a small
    # controller's cells within a fine-tuning, so they get their own, smaller rate.
    site_learning_rate: float = 0.002

    def __post_init__(self):
        if self.steps < 1 or self.top < 1 or self.every < 1:
            raise ValueError(f"FinetuneConfig: steps, top and every must be >= 1, got {self}")
        if not (self.learning_rate > 0 and self.clip > 0 and self.site_learning_rate > 0):
            raise ValueError(f"FinetuneConfig: learning_rate, site_learning_rate and clip must be > 0, got {self}")

    def meta(self) -> dict:
        """The settings a checkpoint records: the site options only when sites move, so that
        checkpoints written before they existed (consequents only) still resume."""
        d = dataclasses.asdict(self)
        if not self.sites:
            del d["sites"], d["site_learning_rate"]
        return d


def _clip_by_norm(max_norm: float):
    """``optax.clip_by_global_norm`` with the norm summed in a fixed order (rfvjax.ordered): an
    individual's update must not depend on how many others are fine-tuned beside it."""

    def clip(updates, params=None):
        del params
        leaves = jax.tree.leaves(updates)
        norm = jnp.sqrt(fsum(jnp.concatenate([jnp.ravel(g * g) for g in leaves])))
        scale = max_norm / jnp.maximum(norm, max_norm)  # exactly 1 below the clip
        return jax.tree.map(lambda g: g * scale.astype(g.dtype), updates)

    return optax.stateless(clip)


def _optimizer(config: FinetuneConfig):
    if not config.sites:
        return optax.chain(optax.zero_nans(), _clip_by_norm(config.clip), optax.adam(config.learning_rate))
    # One Adam over (coeffs, sites), each with its own step size (optax.adam is scale_by_adam
    # followed by a scale of -learning_rate).
    rates = {"coeffs": config.learning_rate, "sites": config.site_learning_rate}
    per_leaf = optax.stateless(lambda u, p=None: {k: -rates[k] * v for k, v in u.items()})
    return optax.chain(optax.zero_nans(), _clip_by_norm(config.clip), optax.scale_by_adam(), per_leaf)


def finetune(fitness_fn: Callable[[Controller], jax.Array], pop: Controller, fitness: jax.Array,
             config: FinetuneConfig, maximize: bool = False):
    """Fine-tunes the ``config.top`` best of each population.

    Args:
      fitness_fn: batched population (B individuals) -> (B,) fitness, differentiable in coeffs
        (and in sites, with ``config.sites``).
      pop: populations with leading axes (R, P) (R runs of P individuals).
      fitness: (R, P) current fitness of ``pop``.
      maximize: fitness direction (the loss is ``-fitness`` when maximising).

    Returns:
      (pop, fitness, gain): the populations with the fine-tuned values written back, their
      fitness, and (R,) the best fitness improvement per run (0 when none).
    """
    R, P = fitness.shape
    k = min(config.top, P)
    sign = -1.0 if maximize else 1.0
    loss_of = lambda f: jnp.where(jnp.isnan(f), jnp.inf, sign * f)  # noqa: E731
    idx = jnp.argsort(loss_of(fitness), axis=1)[:, :k]  # (R, k) best first
    sel = jax.tree.map(lambda a: jnp.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1), pop)
    flat = jax.tree.map(lambda a: a.reshape((R * k,) + a.shape[2:]), sel)
    free_rules = flat.active & ~flat.frozen  # (R k, K)
    opt = _optimizer(config)
    # The trainable values: the consequents alone, or both; ``mask`` says what may move.
    if config.sites:
        params0 = {"coeffs": flat.coeffs, "sites": flat.sites}
        mask = {"coeffs": free_rules[:, :, None, None], "sites": free_rules[:, :, None]}
        with_params = lambda p: flat._replace(coeffs=p["coeffs"], sites=p["sites"])  # noqa: E731
    else:
        params0 = flat.coeffs
        mask = free_rules[:, :, None, None]
        with_params = lambda p: flat._replace(coeffs=p)  # noqa: E731

    def losses(params):
        return loss_of(fitness_fn(with_params(params)))

    def total(params):
        ls = losses(params)
        # Sum of independent losses: the gradient block of individual i is its own gradient.
        return jnp.sum(jnp.where(jnp.isfinite(ls), ls, 0.0)), ls

    def apply(params, upd):
        new = optax.apply_updates(params, upd)
        if config.sites:
            new = {**new, "sites": jnp.clip(new["sites"], 0.0, 1.0)}  # sites live in the unit cube
        return jax.tree.map(jnp.where, mask, new, params)

    def step(carry, _):
        params, opt_state, best_p, best_l = carry
        (_, ls), g = jax.value_and_grad(total, has_aux=True)(params)
        better = ls < best_l
        best_p = where_lanes(better, params, best_p)
        best_l = jnp.where(better, ls, best_l)
        g = jax.tree.map(lambda m, a: jnp.where(m, a, 0.0), mask, g)
        upd, opt_state = jax.vmap(opt.update)(g, opt_state, params)
        return (apply(params, upd), opt_state, best_p, best_l), None

    start = loss_of(jnp.take_along_axis(fitness, idx, axis=1).reshape(-1))
    init = (params0, jax.vmap(opt.init)(params0), params0, start)
    (params, _, best_p, best_l), _ = jax.lax.scan(step, init, None, length=config.steps)
    last = losses(params)  # the final iterate has not been scored yet
    better = last < best_l
    best_p = where_lanes(better, params, best_p)
    best_l = jnp.where(better, last, best_l)
    best = with_params(best_p)
    best_c = best.coeffs

    new_c = best_c.reshape((R, k) + best_c.shape[1:])
    new_f = (sign * best_l).reshape(R, k).astype(fitness.dtype)
    rows = jnp.arange(R)[:, None]
    pop = pop._replace(coeffs=pop.coeffs.at[rows, idx].set(new_c))
    if config.sites:
        pop = pop._replace(sites=pop.sites.at[rows, idx].set(best.sites.reshape((R, k) + best.sites.shape[1:])))
    old_best = jnp.min(loss_of(fitness), axis=1)
    fitness = fitness.at[rows, idx].set(new_f)
    gain = jnp.maximum(old_best - jnp.min(loss_of(fitness), axis=1), 0.0)
    return pop, fitness, gain
