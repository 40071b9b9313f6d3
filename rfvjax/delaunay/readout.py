"""Memberships read off an optimal basis: real-site weights, renormalised outside the hull, shared
by duplicate sites; and the n + 1-row form the closed loops use."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfvjax.delaunay.lp import LPState, SiteSet, rhs
from rfvjax.ordered import fsum, matvec

__all__ = ["weights", "basis_memberships", "basic_weights", "grouped", "refined_xB"]

def weights(ss: SiteSet, st: LPState, x: jax.Array) -> jax.Array:
    """Memberships (K,) of query x from its optimal basis: real weights, renormalised, duplicates
    shared equally. Differentiable in x (the basis is held fixed)."""
    return basis_memberships(ss, st.basis, st.Binv, x)


def refined_xB(ss: SiteSet, basis, Binv, x):
    """The basic weights (n+1,) of query x, ``Binv @ b`` with one step of iterative refinement:
    cheap, and it removes the drift of an updated inverse. Differentiable in x and the sites
    (``Binv`` is held fixed)."""
    b = rhs(x)
    Binv = jax.lax.stop_gradient(Binv)
    xB = matvec(Binv, b)
    return xB + matvec(Binv, b - matvec(ss.A[:, basis], xB))


def basis_memberships(ss: SiteSet, basis, Binv, x):
    K = ss.rep.shape[0]
    w = jnp.where(basis < K, jnp.maximum(refined_xB(ss, basis, Binv, x), 0.0), 0.0)
    # One-hot sums rather than a scatter: scatters are slow under vmap on XLA:CPU.
    mu = fsum(jnp.where(basis[None, :] == jnp.arange(K)[:, None], w[None, :], 0.0), 1)
    mu = mu / jnp.maximum(fsum(mu), jnp.finfo(w.dtype).tiny)
    return mu[ss.rep] * ss.share


def basic_weights(ss: SiteSet, st: LPState, x: jax.Array) -> jax.Array:
    """The weights (n+1,) of the basis columns ``st.basis`` for query x: what :func:`weights`
    scatters onto the sites, before the scatter (0 on virtual vertices). Differentiable in x.

    Paired with :func:`grouped` coefficients this gives a rule base's output from n + 1 rows
    instead of K, the cheap path of closed-loop rollouts.
    """
    K = ss.rep.shape[0]
    w = jnp.where(st.basis < K, jnp.maximum(refined_xB(ss, st.basis, st.Binv, x), 0.0), 0.0)
    return w / jnp.maximum(fsum(w), jnp.finfo(w.dtype).tiny)


def grouped(ss: SiteSet, values: jax.Array) -> jax.Array:
    """Per-site values (K, ...) averaged over each duplicate group onto its representative
    site (the one the basis can hold), so ``basic_weights @ grouped[basis]`` equals
    ``weights @ values``."""
    K = ss.rep.shape[0]
    to_rep = jnp.where(ss.rep[None, :] == jnp.arange(K)[:, None], ss.share[None, :], 0.0)  # (rep, site)
    to_rep = to_rep.astype(values.dtype).reshape(to_rep.shape + (1,) * (values.ndim - 1))
    return fsum(to_rep * values[None], 1)
