"""rfvjax: Recurrent Fuzzy Voronoi controllers in JAX (Kavka, Schoenauer, Roggero, GECCO 2005)."""

from rfvjax.controller import (Controller, ControllerSpec, InferenceState, closed_loop, population_closed_loop,
                               rollout, step)
from rfvjax.delaunay import membership, membership_info, membership_trajectory
from rfvjax.rules import RuleFileError, load as load_rules, save as save_rules

__all__ = [
    "Controller",
    "ControllerSpec",
    "InferenceState",
    "RuleFileError",
    "closed_loop",
    "population_closed_loop",
    "load_rules",
    "membership",
    "membership_info",
    "membership_trajectory",
    "rollout",
    "save_rules",
    "step",
]
__version__ = "0.1.0"
