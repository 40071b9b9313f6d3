"""Mutation scales that shrink as a run goes on: a tuned GA, not the paper's.

The paper gives no mutation scales and keeps them fixed. A population that has collapsed onto
its best (``rfvjax.evolution.ga.diversity``: the plant's site spread falls 10x by generation
300) asks for small steps late, and a fresh one for large steps early. Fixed small steps from
the start do not help the plant (its "tuned" row in ``docs/plant.md``), so this schedule starts
at the given scales and shrinks them geometrically to ``final`` times them by the last
generation:

    sigma(g) = sigma * final ** (g / G),   g generations done of G.

The scales change between ``evolve``'s chunks (``g`` is the first generation of a chunk), so
no compiled program changes and the schedule costs nothing: ``GAParams`` are dynamic arrays of
the carry. They are recomputed from the given params and ``g`` on every chunk, so a resumed
run is bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["MutationSchedule"]


@dataclasses.dataclass(frozen=True)
class MutationSchedule:
    """Geometric decay of both mutation scales (sites and coefficients) over a run.

    ``final``: the factor reached at the last generation, in (0, 1]; 1 is the fixed scales of
    the paper's GA, bit for bit.
    """

    final: float = 0.1

    def __post_init__(self):
        if not (isinstance(self.final, (int, float)) and 0 < self.final <= 1 and math.isfinite(self.final)):
            raise ValueError(f"MutationSchedule.final must be in (0, 1], got {self.final!r}")

    def factor(self, done: int, generations: int) -> float:
        """The scale factor of the chunk that starts after ``done`` of ``generations``."""
        return float(self.final) ** (done / generations)

    def apply(self, params, done: int, generations: int):
        """``params`` (a :class:`~rfvjax.evolution.GAParams`, any leading axes) with both
        mutation scales multiplied by :meth:`factor`; nothing else changes."""
        f = self.factor(done, generations)
        if f == 1.0:
            return params  # the paper's GA: the same arrays, so the same bits
        scale = lambda s: np.asarray(np.asarray(s, np.float64) * f, np.asarray(s).dtype)  # noqa: E731
        ops = params.ops._replace(sigma_site=scale(params.ops.sigma_site), sigma_coeff=scale(params.ops.sigma_coeff))
        return params._replace(ops=ops)

    def meta(self) -> dict:
        return dataclasses.asdict(self)
