"""Variation operators of the RFV genetic algorithm (paper section 3), on one individual.

Every operator is a pure function of (key, individual(s), params, spec) on the fixed-capacity
:class:`~rfvjax.controller.Controller` pytree; vmap them over a population. Rules:

* **Frozen** (a-priori) rules are never moved or removed, and every child has them. Their
  consequents stay as written too, unless ``mutate(..., frozen_consequents=False)`` (ours: see
  :class:`rfvjax.evolution.GAConfig`).
* A controller keeps at least ``min_rules`` active rules (default ``n + 1``, the fewest that can
  span a simplex of the n-dimensional rule-input space) and at most its capacity K.
* Inactive slots carry junk; no operator reads it as a rule.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from rfvjax import delaunay
from rfvjax.controller import Controller, ControllerSpec
from rfvjax.ordered import matvec, vecmat
from rfvjax.prng import fast

__all__ = ["OperatorParams", "voronoi_crossover", "mutate", "add_site", "delete_site", "local_linear_model",
           "min_rules", "random_controller"]


class OperatorParams(NamedTuple):
    """Dynamic operator hyper-parameters (arrays, so sweeps can vmap over them)."""

    sigma_site: jax.Array  # () std of the Gaussian site move, in unit-cube coordinates
    sigma_coeff: jax.Array  # () std of the Gaussian coefficient change
    init_coeff_scale: jax.Array  # () std of random initial coefficients


def min_rules(spec: ControllerSpec) -> int:
    return spec.n_rule_inputs + 1


def _free(ind: Controller):
    return ind.active & ~ind.frozen


def _pick(key, mask):
    """A uniformly random index among mask (index 0 if mask is empty)."""
    g = jnp.where(mask, jax.random.uniform(fast(key), mask.shape), -1.0)
    return jnp.argmax(g)


def random_controller(key, spec: ControllerSpec, params: OperatorParams, n_rules, dtype=jnp.float32) -> Controller:
    """Random sites in the unit cube and random consequents; the first ``n_rules`` slots active."""
    K, n, o = spec.capacity, spec.n_rule_inputs, spec.n_rule_outputs
    k1, k2 = jax.random.split(fast(key))
    sites = jax.random.uniform(k1, (K, n), dtype)
    coeffs = params.init_coeff_scale * jax.random.normal(k2, (K, o, n + 1), dtype)
    active = jnp.arange(K) < n_rules
    return Controller(sites, coeffs, active, jnp.zeros((K,), bool))


def _compact(key, sites, coeffs, active, frozen, K):
    """Packs candidate rules into K slots: frozen first, then the others in random order.

    Surplus non-frozen rules beyond the capacity are dropped at random.
    """
    prio = jnp.where(frozen & active, -1.0, jax.random.uniform(key, active.shape))
    prio = jnp.where(active, prio, 2.0)
    order = _stable_order(prio, K)
    return Controller(sites[order], coeffs[order], active[order], (frozen & active)[order])


def _stable_order(v, K):
    """``jnp.argsort(v)[:K]`` (stable) for a short vector v without NaN, from ``lax.top_k``.

    ``top_k`` puts equal elements in index order, so the K largest of ``-v`` are the K smallest
    of v in a stable sort's order (negation is exact; v's zeros are all +0.0 here). Why not a
    sort: under vmap XLA:CPU sorts each row through a comparator callback, ~10 us per row of 64.
    Ranks from all pairwise comparisons (the code before this) vectorised but wrote a (64, 64)
    matrix per row, ~1/4 of a generation of population 50; ``top_k`` is a kernel of its own.
    """
    return jax.lax.top_k(-v, K)[1]


def voronoi_crossover(key, p1: Controller, p2: Controller, spec: ControllerSpec, enabled=True):
    """Exchanges sites across a random hyperplane; each site carries its coefficients.

    The hyperplane passes through a uniform point of the unit cube with a uniformly random
    normal direction. Child 1 takes parent 1's rules on the positive side and parent 2's on the
    other; child 2 the reverse. Frozen rules come from parent 1 (all individuals share them).
    Too many rules for the capacity: surplus non-frozen rules are dropped at random. Too few
    (below :func:`min_rules`): that child is a copy of its first parent instead.
    ``enabled=False`` (traced is fine) returns copies of the parents: the GA's draw of whether
    a pair crosses over, applied in the child's own select instead of a pass over the population.
    """
    K = spec.capacity
    kw, kc, k1, k2 = jax.random.split(fast(key), 4)
    n = p1.sites.shape[1]
    w = jax.random.normal(kw, (n,), p1.sites.dtype)
    c = jax.random.uniform(kc, (n,), p1.sites.dtype)
    side1 = matvec(p1.sites - c, w) > 0
    side2 = matvec(p2.sites - c, w) > 0
    free1, free2 = _free(p1), _free(p2)

    sites = jnp.concatenate([p1.sites, p2.sites])
    coeffs = jnp.concatenate([p1.coeffs, p2.coeffs])
    frozen = jnp.concatenate([p1.frozen, jnp.zeros_like(p2.frozen)])

    def child(key, take1, take2, first):
        active = jnp.concatenate([(p1.active & p1.frozen) | (free1 & take1), free2 & take2])
        out = _compact(key, sites, coeffs, active, frozen, K)
        ok = (jnp.sum(out.active) >= min_rules(spec)) & enabled
        return jax.tree.map(lambda a, b: jnp.where(ok, a, b), out, first)

    # Both children in one vmapped call: one draw of random bits and one top_k for the pair, not
    # two of each (each is a kernel of its own on XLA:CPU). vmap gives each child the bits of
    # a call of its own.
    pair = lambda a, b: jnp.stack([a, b])  # noqa: E731
    kids = jax.vmap(child)(pair(k1, k2), pair(side1, ~side1), pair(~side2, side2), jax.tree.map(pair, p1, p2))
    return jax.tree.map(lambda a: a[0], kids), jax.tree.map(lambda a: a[1], kids)


def mutate(key, ind: Controller, params: OperatorParams, spec: ControllerSpec,
           frozen_consequents: bool = True, enabled=True) -> Controller:
    """Gaussian mutation of one random non-frozen rule: its site and all its coefficients.

    Fixed standard deviations (no self-adaptation); the site is clipped to the unit cube.
    ``frozen_consequents=False`` (a static bool) draws the rule among all active ones instead,
    and a frozen rule drawn keeps its site but has its coefficients mutated. ``enabled=False``
    (traced is fine) returns ``ind`` unchanged.
    """
    k1, k2, k3 = jax.random.split(fast(key), 3)
    free = _free(ind) if frozen_consequents else ind.active
    k = _pick(k1, free)
    hit = jnp.any(free) & enabled  # rule k is mutated (free is empty only for an all-frozen controller)
    move = hit & ~ind.frozen[k]  # a frozen rule is hit only with frozen_consequents=False
    # Draw noise for the one rule only: random bits are a large share of a generation on CPU.
    ds = params.sigma_site * jax.random.normal(k2, ind.sites.shape[1:], ind.sites.dtype)
    dc = params.sigma_coeff * jax.random.normal(k3, ind.coeffs.shape[1:], ind.coeffs.dtype)
    # The one row written in place, not a select over all K: XLA:CPU fused that select with its
    # producers (the Gaussian draws, an erfinv each, and crossover's gathers) and recomputed
    # them for every slot, ~1/4 of a generation. The same values either way.
    sites = ind.sites.at[k].set(jnp.where(move, jnp.clip(ind.sites[k] + ds, 0.0, 1.0), ind.sites[k]))
    coeffs = ind.coeffs.at[k].set(jnp.where(hit, ind.coeffs[k] + dc, ind.coeffs[k]))
    return ind._replace(sites=sites, coeffs=coeffs)


def local_linear_model(ind: Controller, z: jax.Array, out_of_hull: str = delaunay.DEFAULT_OUT_OF_HULL,
                       enabled=True) -> jax.Array:
    """Coefficients (m+r, n+1) of the controller's tangent linear model at normalised input z.

    Memberships are piecewise linear, so O(I) is piecewise quadratic; its tangent at z,
    ``O(z) + J (I - z)``, is written as ``a0 + a . I``. ``enabled=False`` (a traced bool is
    fine) skips the simplex solve and returns a finite model of no meaning, for lanes of a
    vmapped batch whose result is thrown away.
    """
    ss = delaunay.build(ind.sites, ind.active, out_of_hull)
    st = jax.lax.stop_gradient(delaunay.solve_primal(ss, z, enabled=enabled))

    def out(I):
        mu = delaunay.weights(ss, st, I)
        return vecmat(mu, ind.coeffs[..., 0] + matvec(ind.coeffs[..., 1:], I))

    O, J = out(z), jax.jacfwd(out)(z)
    return jnp.concatenate([(O - matvec(J, z))[:, None], J], axis=1)


def add_site(key, ind: Controller, spec: ControllerSpec, enabled=True) -> Controller:
    """Adds a rule at a uniform point of the unit cube (if below capacity).

    Its consequent is the current model's tangent linear model at that point, so the output at
    the point of insertion is unchanged (and the model stays continuous, as it always is).
    ``enabled=False`` (traced is fine) returns ``ind`` unchanged, like the other operators, and
    skips the solve: under vmap, a lane that adds nothing then costs the batch no pivots.
    """
    z = jax.random.uniform(fast(key), (spec.n_rule_inputs,), ind.sites.dtype)
    room = ~jnp.all(ind.active) & enabled
    slot = jnp.argmin(ind.active)  # first inactive slot
    coeff = local_linear_model(ind, z, spec.out_of_hull, enabled)
    hit = (jnp.arange(spec.capacity) == slot) & room
    # One row written in place, as in mutate: a select over all K slots recomputed the tangent
    # model's arithmetic for every slot.
    return ind._replace(
        sites=ind.sites.at[slot].set(jnp.where(room, z, ind.sites[slot])),
        coeffs=ind.coeffs.at[slot].set(jnp.where(room, coeff, ind.coeffs[slot])),
        active=ind.active | hit,
        frozen=ind.frozen & ~hit,
    )


def delete_site(key, ind: Controller, spec: ControllerSpec, enabled=True) -> Controller:
    """Removes one random non-frozen rule, unless that would leave fewer than min_rules (or
    ``enabled`` is False; traced is fine)."""
    free = _free(ind)
    k = _pick(key, free)
    ok = jnp.any(free) & (jnp.sum(ind.active) > min_rules(spec)) & enabled
    hit = (jnp.arange(spec.capacity) == k) & ok
    return ind._replace(active=ind.active & ~hit)
