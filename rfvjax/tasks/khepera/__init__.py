"""The Khepera light-signal task of the paper's section 5.2 (its Table 2), in MuJoCo MJX.

Modules: :mod:`.scenario` (the scenario type and its JSON files), :mod:`.geometry` (distances
to walls, the geodesic distance field), :mod:`.paper_arena` (the paper arena, the default),
:mod:`.maze` (the H-tree arena, a harder variant, and ``family(arena=...)``), :mod:`.turns`
(turns taken along a trajectory), :mod:`.robot` (geometry and sensor model), :mod:`.mjcf` (the
MuJoCo model), :mod:`.sim` (MJX populations and the fitness), :mod:`.bound` (upper bounds on the
fitness), :mod:`.native` (the same in MuJoCo C), :mod:`.policies` (hand-written controllers),
:mod:`.planned` (a driver that reads its pose, to measure what an arena allows) and :mod:`.plot`
(top-down figures). :func:`apriori_path` is the shipped rule file of the paper's a-priori rules
(Table 3).
"""

from pathlib import Path

from rfvjax.tasks.khepera import (bound, geometry, maze, mjcf, native, paper_arena, planned, plot, policies, robot,
                                  scenario, sim, turns)
from rfvjax.tasks.khepera.maze import HELD_OUT, TRAIN, family
from rfvjax.tasks.khepera.plot import plot_internal, plot_scenario
from rfvjax.tasks.khepera.scenario import Scenario, ScenarioError
from rfvjax.tasks.khepera.sim import (Evaluation, TaskConfig, World, evaluate, fitness_bound, fitness_fn, make_spec,
                                     make_world, run_policy)
from rfvjax.tasks.khepera.turns import turns_taken

__all__ = ["bound", "geometry", "maze", "mjcf", "native", "paper_arena", "planned", "plot", "policies", "robot",
           "scenario", "sim", "turns", "plot_internal", "plot_scenario", "HELD_OUT", "TRAIN", "Scenario",
           "ScenarioError", "family", "turns_taken",
           "Evaluation", "TaskConfig", "World", "evaluate", "fitness_bound", "fitness_fn", "make_spec", "make_world",
           "run_policy", "apriori_path"]


def apriori_path() -> Path:
    """The shipped a-priori rule file for the Khepera robot (paper Table 3, six frozen rules),
    for :func:`rfvjax.rules.load`."""
    return Path(__file__).resolve().parent / "data" / "apriori.json"
