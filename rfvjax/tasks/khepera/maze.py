"""The H-tree arena (a harder variant of the paper's task, section 5.2): one H-tree maze, three
lamps on or off. The default arena of the experiment is :mod:`.paper_arena`; ``family(arena=...)``
selects either. The H-tree is harder than the paper's task: 12 cm corridors (side sensors read
0.13 on the centre line), the target at the end of a dead end, 8 mm steps (its upper bound is
0.806, :mod:`.bound`; a robot cannot keep earning at the target, but it can by shuttling along
the target's corridor, see :mod:`.planned`).

The family (:func:`family`): one H-tree maze of 12 cm corridors (a complete binary tree of
T-junctions, depth 3) shared by all eight scenarios. Scenario ``"LRL"`` has its three lamps on,
off, on: lamp ``i`` sits beside the corridor halfway before intersection ``i`` (30-36 cm from it,
beyond the 25 cm a lamp can be seen from, so the signal must be remembered) and means "turn
left at the next intersection" when on. The target is the leaf the three turns lead to; the
other seven leaves are dead ends. All scenarios share walls, so one MJX model serves them all.

Each scenario is built as a scenario-file dict and validated by
:func:`rfvjax.tasks.khepera.scenario.from_dict`, exactly as a file would be.
"""

from __future__ import annotations

import functools
import itertools
import json

import numpy as np

from rfvjax.tasks.khepera.scenario import FORMAT, Scenario, from_dict

__all__ = ["CELL", "TRAIN", "HELD_OUT", "ARENAS", "family"]

CELL = 0.12  # corridor width of the generated family, metres (a Khepera is 55 mm wide)

# The paper trains on e = 4 scenarios. These four turn each way twice at every intersection and
# contain every (previous turn, next turn) pair, so a controller must also learn to forget.
TRAIN = ("LLR", "LRL", "RLL", "RRR")
HELD_OUT = ("LLL", "LRR", "RLR", "RRL")

# Corridor lengths in cells between the junctions of the H-tree: the stem (start to the first
# junction), then each level's branches. Lamps sit at half a branch (>= 30 cm) before each junction.
_STEM, _LEVELS = 5, (6, 5, 3)


def _rot(v, left: bool):
    return (-v[1], v[0]) if left else (v[1], -v[0])


def _tree_cells(stem=_STEM, levels=_LEVELS):
    """Open cells of the full H-tree (a stem, then each level's branches), in cell units; J1 at (0, 0)."""
    cells = {(0, -k) for k in range(stem + 1)}
    frontier = [((0, 0), (0, 1))]
    for L in levels:
        nxt = []
        for (jx, jy), h in frontier:
            for left in (True, False):
                d = _rot(h, left)
                cells |= {(jx + d[0] * k, jy + d[1] * k) for k in range(1, L + 1)}
                nxt.append(((jx + d[0] * L, jy + d[1] * L), d))
        frontier = nxt
    return cells


def _walls_from_cells(cells) -> list:
    """Maximal straight walls along every edge between an open and a closed cell."""
    edges = {"h": set(), "v": set()}  # h: edge below cell (i, j) at y = j - 1/2; v: left of (i, j)
    for i, j in cells:
        for di, dj, kind, key in ((0, -1, "h", (i, j)), (0, 1, "h", (i, j + 1)), (-1, 0, "v", (i, j)),
                                  (1, 0, "v", (i + 1, j))):
            if (i + di, j + dj) not in cells:
                edges[kind].add(key)
    walls = []
    for kind, es in edges.items():
        along = 0 if kind == "h" else 1
        lines = {}
        for e in es:
            lines.setdefault(e[1 - along], []).append(e[along])
        for c, ks in lines.items():
            ks = sorted(ks)
            runs = [[ks[0], ks[0]]]
            for k in ks[1:]:
                if k == runs[-1][1] + 1:
                    runs[-1][1] = k
                else:
                    runs.append([k, k])
            for a, b in runs:
                lo, hi = a - 0.5, b + 0.5
                if kind == "h":
                    walls.append((lo, c - 0.5, hi, c - 0.5))
                else:
                    walls.append((c - 0.5, lo, c - 0.5, hi))
    return sorted(walls)


def _walls_and_bounds(cells, cell: float, thickness: float):
    """Walls (metres) around the open ``cells`` of pitch ``cell``, each extended by half its
    thickness at both ends so that corners close, and the bounds: the cells plus one all round."""
    ext = []
    for x0, y0, x1, y1 in ([v * cell for v in w] for w in _walls_from_cells(cells)):
        dx, dy = np.sign(x1 - x0) * thickness / 2, np.sign(y1 - y0) * thickness / 2
        ext.append([round(x0 - dx, 6), round(y0 - dy, 6), round(x1 + dx, 6), round(y1 + dy, 6)])
    xs = [c[0] for c in cells]
    ys = [c[1] for c in cells]
    return ext, [(min(xs) - 1) * cell, (min(ys) - 1) * cell, (max(xs) + 1) * cell, (max(ys) + 1) * cell]


def _route(signals, seg, cell: float, lamp_before, lamp_side: float):
    """Lamps, intersections and target (file-dict entries, metres) along the turns ``signals``
    of an H-tree whose corridors are ``seg`` cells long: lamp ``i`` sits ``lamp_before(i)`` before
    junction ``i``, ``lamp_side`` from the centre line of its corridor's left-hand wall."""
    j, h = np.zeros(2), np.array([0.0, 1.0])  # junction (metres) and heading into it
    lamps, inter = [], []
    for level, on in enumerate(signals):
        pos = j - h * lamp_before(level) + np.array(_rot(h, True)) * (cell / 2 - lamp_side)
        lamps.append({"pos": [round(float(v), 6) for v in pos], "on": on})
        inter.append({"pos": [round(float(v), 6) for v in j], "turn": "left" if on else "right"})
        h = np.array(_rot(h, on), float)
        j = j + h * seg[level + 1] * cell
    return lamps, inter, [round(float(v), 6) for v in j]


@functools.cache
def _family_dicts() -> dict:
    cells = _tree_cells()
    th = 0.01
    ext, bounds = _walls_and_bounds(cells, CELL, th)
    out = {}
    for signals in itertools.product((True, False), repeat=3):
        name = "".join("L" if s else "R" for s in signals)
        seg = [_STEM, *_LEVELS]
        # Halfway along the corridor into each junction, 1.5 cm from its left-hand wall.
        lamps, inter, target = _route(signals, seg, CELL, lambda level: seg[level] / 2 * CELL, 0.015)
        out[name] = {
            "format": FORMAT, "version": 1, "name": name,
            "description": (f"H-tree maze, lamps {'/'.join('on' if s else 'off' for s in signals)}: turns "
                            f"{', '.join('left' if s else 'right' for s in signals)}."),
            "bounds": [round(b, 6) for b in bounds], "wall_thickness": th, "walls": ext,
            "lamps": lamps,
            "start": {"pos": [0.0, -_STEM * CELL], "heading": 90.0},
            "target": target, "intersections": inter,
        }
    return out


ARENAS = ("paper", "htree")  # the first is the default of the experiment


def family(names=None, arena: str = "htree") -> list[Scenario]:
    """The eight scenarios of an arena (or those named, e.g. :data:`TRAIN`), validated like files.

    ``arena="htree"`` (this module, the default here for compatibility) or ``"paper"``
    (:mod:`.paper_arena`, the default of :func:`rfvjax.experiments.khepera.run`).
    """
    if arena == "paper":
        from rfvjax.tasks.khepera import paper_arena

        return paper_arena.family(names)
    if arena != "htree":
        raise ValueError(f"unknown arena {arena!r}; expected one of {', '.join(ARENAS)}")
    ds = _family_dicts()
    names = tuple(ds) if names is None else tuple(names)
    unknown = [n for n in names if n not in ds]
    if unknown:
        raise ValueError(f"unknown scenario {unknown[0]!r}; the family is {', '.join(ds)}")
    return [from_dict(json.loads(json.dumps(ds[n]))) for n in names]
