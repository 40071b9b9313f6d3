"""The RFV genetic algorithm: config, params, state and evosax-style ``init / ask / tell``.

Paper section 3 and the experiments' settings of section 5: population 50, Voronoi crossover
0.8, Voronoi mutation 0.3, addition and removal of a site 0.1 each, tournament selection and
elitism. The population is one batched :class:`~rfvjax.controller.Controller` pytree.

Generation loop (``ask`` then the caller's evaluation then ``tell``):

1. ``ask`` at generation 0 returns the initial population itself, so it gets evaluated.
2. Later, the ``elites`` best individuals are copied unchanged; every other slot is filled from
   two tournament winners: Voronoi crossover with probability ``p_crossover`` (else copies), then
   independently mutation, site addition and site deletion with their probabilities (additions
   are capped at a quarter of the population per generation, see ``_add_some``).
3. ``tell`` stores the evaluated population and tracks the best individual ever seen.

Fitness direction is explicit: ``GAConfig.maximize`` (True for the robot's fitness, False for
the plant's RMS error).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from rfvjax.controller import Controller, ControllerSpec
from rfvjax.delaunay.compaction import flagged_first
from rfvjax.evolution import operators as ops
from rfvjax.ordered import fmean, fsum
from rfvjax.prng import fast

__all__ = ["GAConfig", "GAParams", "GAState", "default_params", "init", "ask", "ask_with_sources", "tell", "revise",
           "diversity"]


@dataclasses.dataclass(frozen=True)
class GAConfig:
    """Static configuration (Python values that fix shapes and control flow)."""

    spec: ControllerSpec
    pop_size: int = 50
    tournament_size: int = 2
    elites: int = 1
    maximize: bool = False
    init_rules: tuple = (4, 12)  # initial number of (non-frozen) rules, drawn uniformly in [lo, hi]
    # Whether a-priori (frozen) rules keep their consequents. The paper: "apriori rules, i.e.
    # fixed Voronoi sites that will not be modified by evolution" (section 4). True reads that as
    # the whole rule (site and consequent), the default; False as the site only, so mutation may
    # change a frozen rule's coefficients (ours, the other reading of the sentence).
    frozen_consequents: bool = True

    def __post_init__(self):
        if self.pop_size < 2:
            raise ValueError(f"pop_size must be >= 2, got {self.pop_size}")
        if not 1 <= self.tournament_size <= self.pop_size:
            raise ValueError(f"tournament_size must be in [1, pop_size], got {self.tournament_size}")
        if not 0 <= self.elites < self.pop_size:
            raise ValueError(f"elites must be in [0, pop_size), got {self.elites}")
        lo, hi = self.init_rules
        if not ops.min_rules(self.spec) <= lo <= hi <= self.spec.capacity:
            raise ValueError(f"init_rules {self.init_rules} must lie within [{ops.min_rules(self.spec)}, "
                             f"{self.spec.capacity}] (min_rules = n + 1, capacity K)")


class GAParams(NamedTuple):
    """Dynamic hyper-parameters (arrays, so a sweep can vmap over them)."""

    p_crossover: jax.Array
    p_mutation: jax.Array
    p_add: jax.Array
    p_delete: jax.Array
    ops: ops.OperatorParams


def default_params(dtype=jnp.float32) -> GAParams:
    """The paper's rates (section 5); mutation scales are ours, in unit-cube coordinates."""
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return GAParams(f(0.8), f(0.3), f(0.1), f(0.1), ops.OperatorParams(f(0.1), f(0.2), f(0.5)))


class GAState(NamedTuple):
    population: Controller  # batched (P, ...)
    fitness: jax.Array  # (P,) fitness of ``population`` (worst value before the first tell)
    best: Controller  # best individual ever seen
    best_fitness: jax.Array  # ()
    generation: jax.Array  # () int32: number of tells so far


def _worst(config, dtype):
    return jnp.asarray(-jnp.inf if config.maximize else jnp.inf, dtype)


def _score(config, fitness):
    """Larger is better, whatever the direction; NaN counts as the worst."""
    s = fitness if config.maximize else -fitness
    return jnp.where(jnp.isnan(s), -jnp.inf, s)


def init(key, config: GAConfig, params: GAParams, apriori: Controller | None = None) -> GAState:
    """Random initial population, optionally seeded with frozen a-priori rules in every individual.

    ``apriori`` is a single controller (e.g. from a rule file) whose active rules are copied to
    slots 0.. of every individual and frozen; random rules fill the following slots.
    """
    spec, P = config.spec, config.pop_size
    kn, kc = jax.random.split(fast(key))
    lo, hi = config.init_rules
    n_rules = jax.random.randint(kn, (P,), lo, hi + 1)
    # The population takes the parameters' dtype (float64 ones under jax_enable_x64 would
    # otherwise mutate a float32 population into float64 and break the generation loop).
    dt = jnp.asarray(params.ops.init_coeff_scale).dtype
    pop = jax.vmap(lambda k, r: ops.random_controller(k, spec, params.ops, r, dt))(jax.random.split(kc, P), n_rules)
    if apriori is not None:
        F = int(jnp.sum(apriori.active))
        if F + lo > spec.capacity:
            raise ValueError(f"{F} a-priori rules + {lo} initial rules exceed the capacity {spec.capacity}")
        order = jnp.argsort(~apriori.active)[:F]  # the active a-priori rules, in order

        def seed(ind):
            # Shift the random rules up by F slots, then write the a-priori rules in front.
            shift = lambda a: jnp.roll(a, F, axis=0)  # noqa: E731
            ind = jax.tree.map(shift, ind)
            sl = jnp.arange(spec.capacity) < F
            return Controller(
                sites=jnp.where(sl[:, None], jnp.zeros_like(ind.sites).at[:F].set(apriori.sites[order]), ind.sites),
                coeffs=jnp.where(sl[:, None, None],
                                 jnp.zeros_like(ind.coeffs).at[:F].set(apriori.coeffs[order]), ind.coeffs),
                active=ind.active | sl,
                frozen=sl,
            )

        pop = jax.vmap(seed)(pop)
    dtype = pop.sites.dtype
    first = jax.tree.map(lambda a: a[0], pop)
    return GAState(pop, jnp.full((P,), _worst(config, dtype)), first, _worst(config, dtype), jnp.zeros((), jnp.int32))


def _tournament(key, score, size, n):
    cand = jax.random.randint(key, (n, size), 0, score.shape[0])
    return cand[jnp.arange(n), jnp.argmax(score[cand], axis=1)]


def ask(key, state: GAState, params: GAParams, config: GAConfig):
    """The next population to evaluate: (population, state)."""
    new, state, _ = ask_with_sources(key, state, params, config)
    return new, state


def ask_with_sources(key, state: GAState, params: GAParams, config: GAConfig):
    """:func:`ask`, plus each slot's source: (population, state, sources (P,) int32).

    ``sources[j]`` indexes the individual of ``state.population`` that slot j started from (the
    elite it copies, or its first parent). A slot that came out of the operators the same bits
    as its source (a copy: no crossover and no other operator, or one that changed nothing) has
    its source's fitness when the fitness is deterministic, so it need not be evaluated again
    (:func:`rfvjax.evolution.make_chunk`). At generation 0 the sources are the slots themselves,
    whose fitness is not known yet.
    """
    spec, P, E = config.spec, config.pop_size, config.elites
    score = _score(config, state.fitness)
    n_pairs = (P - E + 1) // 2
    k_sel, k_x, k_m, k_a, k_d, k_u = jax.random.split(fast(key), 6)
    parents = _tournament(k_sel, score, config.tournament_size, 2 * n_pairs).reshape(n_pairs, 2)
    pick = lambda i: jax.tree.map(lambda a: a[i], state.population)  # noqa: E731
    p1, p2 = pick(parents[:, 0]), pick(parents[:, 1])
    u = jax.random.uniform(k_u, (4, 2 * n_pairs))
    # Each operator applies its draw (crossover: one per pair) itself, through ``enabled``: the
    # same bits as selecting between its result and its input, without a pass over the whole
    # population per operator.
    do_x = u[0, :n_pairs] < params.p_crossover
    c1, c2 = jax.vmap(lambda k, a, b, e: ops.voronoi_crossover(k, a, b, spec, e))(
        jax.random.split(k_x, n_pairs), p1, p2, do_x)
    kids = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), c1, c2)
    n_kids = 2 * n_pairs
    mutate = lambda k, c, e: ops.mutate(k, c, params.ops, spec, config.frozen_consequents, e)  # noqa: E731
    kids = jax.vmap(mutate)(jax.random.split(k_m, n_kids), kids, u[1] < params.p_mutation)
    kids = _add_some(k_a, kids, u[2] < params.p_add, spec)
    kids = jax.vmap(lambda k, c, e: ops.delete_site(k, c, spec, e))(jax.random.split(k_d, n_kids), kids,
                                                                     u[3] < params.p_delete)
    elite_idx = jnp.argsort(-score)[:E]
    new = jax.tree.map(lambda e, k: jnp.concatenate([e[elite_idx], k[: P - E]]), state.population, kids)
    # Each kid's first parent: crossover's first child (and a copy) comes from the pair's first
    # parent, the second child from its second; the operators after it keep the slots.
    sources = jnp.concatenate([elite_idx, parents[:, 0], parents[:, 1]])[:P].astype(jnp.int32)
    # Generation 0: evaluate the initial population itself.
    gen0 = state.generation == 0
    new = _select(jnp.broadcast_to(gen0, (P,)), state.population, new)
    return new, state, jnp.where(gen0, jnp.arange(P, dtype=jnp.int32), sources)


def _add_some(key, kids, want, spec):
    """Site addition for the kids in ``want``, computed on a quarter-size batch only.

    Adding needs a membership solve (the tangent model), the dearest step of a generation, and
    under vmap every kid would pay for it. With the paper's rate (0.1) a quarter of the
    population is ~5 standard deviations above the expected count; kids beyond it (if ever)
    simply get no addition that generation.
    """
    n = want.shape[0]
    M = max(1, n // 4)
    idx = flagged_first(want, M)  # kids that want an addition first, in order
    sub = jax.tree.map(lambda a: a[idx], kids)
    keys, wanted = jax.random.split(key, n)[idx], want[idx]

    def add(keys, sub, wanted):
        # Kids that want no addition skip the solve and come back unchanged: the batch's
        # simplex loop then runs only as long as the wanted lanes need.
        return jax.vmap(lambda k, c, w: ops.add_site(k, c, spec, w))(keys, sub, wanted)

    # The second half of the batch is solved only when some kid there wants an addition (at the
    # paper's rate, ~3 generations in 4 need none there). Each lane's result is the same bits in
    # any batch of two or more (rfvjax.ordered), so the split changes no number; a half of one
    # lane would be squeezed away and compiled to other bits, hence M >= 4. Under a vmap over
    # runs the cond becomes a select and both halves run, as without the split.
    if M < 4:
        added = add(keys, sub, wanted)
    else:
        H = (M + 1) // 2
        part = lambda tree, s: jax.tree.map(lambda a: a[s], tree)  # noqa: E731
        head, tail = slice(None, H), slice(H, None)
        added = jax.tree.map(lambda a, b: jnp.concatenate([a, b]),
                             add(keys[head], part(sub, head), wanted[head]),
                             jax.lax.cond(jnp.any(wanted[tail]), add, lambda k, c, w: c,
                                          keys[tail], part(sub, tail), wanted[tail]))
    return jax.tree.map(lambda a, b: a.at[idx].set(b), kids, added)


def _select(mask, a, b):
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


def tell(key, population: Controller, fitness: jax.Array, state: GAState, params: GAParams, config: GAConfig):
    """Stores the evaluated population; returns (state, metrics)."""
    del key, params  # part of the ask/tell signature; this GA's tell is deterministic
    i = jnp.argmax(_score(config, fitness))
    state = revise(state, population, fitness, config)
    state = state._replace(generation=state.generation + 1)
    best_fitness = state.best_fitness
    finite = jnp.isfinite(fitness)
    metrics = {
        "best": fitness[i],
        # Fixed-order sums (rfvjax.ordered): a run's metrics must not depend on how many runs
        # share its device.
        "mean": fsum(jnp.where(finite, fitness, 0.0)) / jnp.maximum(jnp.sum(finite), 1),
        "best_ever": best_fitness,
        "rules_mean": fmean(jnp.sum(population.active, axis=1).astype(fitness.dtype)),
        **diversity(population, fitness, i),
    }
    return state, metrics


def diversity(population: Controller, fitness: jax.Array, best: jax.Array) -> dict:
    """How varied a population is (the evidence for a stalled search):

    * ``rules_std``: standard deviation of the rule counts;
    * ``fitness_std``: standard deviation of the finite fitness values;
    * ``site_distance``: mean over individuals of the mean distance from each active site to
      the nearest active site of the generation's best (unit-cube units; 0 when every
      individual's sites are a subset of the best's, as in a converged population).

    Fixed-order sums (rfvjax.ordered), like every metric: a run's figures do not depend on the
    batch it runs in.
    """
    dt = fitness.dtype
    counts = jnp.sum(population.active, axis=1).astype(dt)
    finite = jnp.isfinite(fitness)
    nf = jnp.maximum(jnp.sum(finite), 1).astype(dt)
    fmu = fsum(jnp.where(finite, fitness, 0.0)) / nf
    fvar = fsum(jnp.where(finite, (fitness - fmu) ** 2, 0.0)) / nf
    best_sites, best_active = population.sites[best], population.active[best]
    diff = population.sites[:, :, None, :] - best_sites[None, None, :, :]  # (P, K, K, n)
    d = jnp.sqrt(fsum(diff * diff))
    nearest = jnp.min(jnp.where(best_active[None, None, :], d, jnp.inf), axis=2)  # (P, K)
    act = population.active
    per = fsum(jnp.where(act, nearest, 0.0)) / jnp.maximum(counts, 1.0)
    return {"rules_std": jnp.sqrt(fmean((counts - fmean(counts)) ** 2)), "fitness_std": jnp.sqrt(fvar),
            "site_distance": fmean(per)}


def revise(state: GAState, population: Controller, fitness: jax.Array, config: GAConfig) -> GAState:
    """Replaces the evaluated population by a revised one (e.g. fine-tuned, see
    :mod:`rfvjax.evolution.finetune`) with its fitness, keeping the best ever up to date. Not a
    generation: the counter does not move."""
    score = _score(config, fitness)
    i = jnp.argmax(score)
    better = score[i] > _score(config, state.best_fitness)
    best = jax.tree.map(lambda a, b: jnp.where(better, a[i], b), population, state.best)
    return state._replace(population=population, fitness=fitness, best=best,
                          best_fitness=jnp.where(better, fitness[i], state.best_fitness))
