"""Lamarckian gradient fine-tuning of consequents with optax (beyond the paper).

With the sites (hence every membership's simplex) held fixed, a rule base's outputs are linear
in its consequent coefficients, and a recurrent rollout is differentiable in them through the
fed-back internal values. :func:`finetune` runs a few Adam steps on the consequents of the best
individuals of each population and writes the improved coefficients back (Lamarckian
evolution: the learned traits are inherited).

* Only active, non-frozen rules move: a-priori rules stay bit-identical.
* Each individual is its own problem: gradients are clipped per individual, NaN gradients (a
  rollout that overflowed) are zeroed, and an individual keeps the best coefficients seen
  (possibly its own: fitness never gets worse).
* The fitness function is the task's own, batched over individuals; it must be differentiable
  in the coefficients (the membership search is not differentiated, see
  :func:`rfvjax.controller.population_closed_loop`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from rfvjax.controller import Controller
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

    def __post_init__(self):
        if self.steps < 1 or self.top < 1 or self.every < 1:
            raise ValueError(f"FinetuneConfig: steps, top and every must be >= 1, got {self}")
        if not (self.learning_rate > 0 and self.clip > 0):
            raise ValueError(f"FinetuneConfig: learning_rate and clip must be > 0, got {self}")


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
    return optax.chain(optax.zero_nans(), _clip_by_norm(config.clip), optax.adam(config.learning_rate))


def finetune(fitness_fn: Callable[[Controller], jax.Array], pop: Controller, fitness: jax.Array,
             config: FinetuneConfig, maximize: bool = False):
    """Fine-tunes the ``config.top`` best of each population.

    Args:
      fitness_fn: batched population (B individuals) -> (B,) fitness, differentiable in coeffs.
      pop: populations with leading axes (R, P) (R runs of P individuals).
      fitness: (R, P) current fitness of ``pop``.
      maximize: fitness direction (the loss is ``-fitness`` when maximising).

    Returns:
      (pop, fitness, gain): the populations with the fine-tuned coefficients written back, their
      fitness, and (R,) the best fitness improvement per run (0 when none).
    """
    R, P = fitness.shape
    k = min(config.top, P)
    sign = -1.0 if maximize else 1.0
    loss_of = lambda f: jnp.where(jnp.isnan(f), jnp.inf, sign * f)  # noqa: E731
    idx = jnp.argsort(loss_of(fitness), axis=1)[:, :k]  # (R, k) best first
    sel = jax.tree.map(lambda a: jnp.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1), pop)
    flat = jax.tree.map(lambda a: a.reshape((R * k,) + a.shape[2:]), sel)
    free = (flat.active & ~flat.frozen)[:, :, None, None]
    opt = _optimizer(config)

    def losses(coeffs):
        return loss_of(fitness_fn(flat._replace(coeffs=coeffs)))

    def total(coeffs):
        ls = losses(coeffs)
        # Sum of independent losses: the gradient block of individual i is its own gradient.
        return jnp.sum(jnp.where(jnp.isfinite(ls), ls, 0.0)), ls

    def step(carry, _):
        coeffs, opt_state, best_c, best_l = carry
        (_, ls), g = jax.value_and_grad(total, has_aux=True)(coeffs)
        better = ls < best_l
        best_c = jnp.where(better[:, None, None, None], coeffs, best_c)
        best_l = jnp.where(better, ls, best_l)
        g = jnp.where(free, g, 0.0)
        upd, opt_state = jax.vmap(opt.update)(g, opt_state, coeffs)
        coeffs = jnp.where(free, optax.apply_updates(coeffs, upd), coeffs)
        return (coeffs, opt_state, best_c, best_l), None

    c0 = flat.coeffs
    start = loss_of(jnp.take_along_axis(fitness, idx, axis=1).reshape(-1))
    init = (c0, jax.vmap(opt.init)(c0), c0, start)
    (coeffs, _, best_c, best_l), _ = jax.lax.scan(step, init, None, length=config.steps)
    last = losses(coeffs)  # the final iterate has not been scored yet
    better = last < best_l
    best_c = jnp.where(better[:, None, None, None], coeffs, best_c)
    best_l = jnp.where(better, last, best_l)

    new_c = best_c.reshape((R, k) + best_c.shape[1:])
    new_f = (sign * best_l).reshape(R, k).astype(fitness.dtype)
    rows = jnp.arange(R)[:, None]
    pop = pop._replace(coeffs=pop.coeffs.at[rows, idx].set(new_c))
    old_best = jnp.min(loss_of(fitness), axis=1)
    fitness = fitness.at[rows, idx].set(new_f)
    gain = jnp.maximum(old_best - jnp.min(loss_of(fitness), axis=1), 0.0)
    return pop, fitness, gain
