"""Evolution engine: variable-length Voronoi GA over RFV controllers (paper section 3).

The engine knows nothing of tasks: it takes a fitness function over a batched population.
"""

from rfvjax.evolution import checkpoint, operators
from rfvjax.evolution.evolve import evolve, make_chunk, per_device, shard_runs
from rfvjax.evolution.finetune import FinetuneConfig, finetune
from rfvjax.evolution.ga import GAConfig, GAParams, GAState, ask, ask_with_sources, default_params, init, revise, tell
from rfvjax.evolution.operators import OperatorParams
from rfvjax.evolution.schedule import MutationSchedule

__all__ = ["FinetuneConfig", "GAConfig", "GAParams", "GAState", "MutationSchedule", "OperatorParams", "ask",
           "ask_with_sources", "checkpoint", "default_params", "evolve", "finetune", "init", "make_chunk",
           "operators", "per_device", "revise", "shard_runs", "tell"]
