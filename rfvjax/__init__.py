"""rfvjax: Recurrent Fuzzy Voronoi controllers in JAX (Kavka, Schoenauer, Roggero, GECCO 2005)."""

from rfvjax.delaunay import membership, membership_info

__all__ = ["membership", "membership_info"]
__version__ = "0.1.0"
