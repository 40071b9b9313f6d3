"""The Khepera light-signal task of the paper's section 5.2 (its Table 2), in MuJoCo MJX.

Modules: :mod:`.scenario` (scenario files and the eight-scenario family), :mod:`.robot`
(geometry and sensor model), :mod:`.mjcf` (the MuJoCo model), :mod:`.sim` (MJX populations and
the fitness), :mod:`.native` (the same in MuJoCo C), :mod:`.policies` (hand-written
controllers) and :mod:`.plot` (top-down figures).
"""

from rfvjax.tasks.khepera import mjcf, native, plot, policies, robot, scenario, sim
from rfvjax.tasks.khepera.plot import plot_internal, plot_scenario
from rfvjax.tasks.khepera.scenario import HELD_OUT, TRAIN, Scenario, ScenarioError, family, turns_taken
from rfvjax.tasks.khepera.sim import (Evaluation, TaskConfig, World, evaluate, fitness_bound, fitness_fn, make_spec,
                                     make_world, run_policy)

__all__ = ["mjcf", "native", "plot", "policies", "robot", "scenario", "sim", "plot_internal", "plot_scenario",
           "HELD_OUT", "TRAIN", "Scenario", "ScenarioError", "family", "turns_taken", "Evaluation", "TaskConfig",
           "World", "evaluate", "fitness_bound", "fitness_fn", "make_spec", "make_world", "run_policy"]
