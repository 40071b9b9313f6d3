"""Scenario files for the Khepera light-signal task (paper section 5.2): schema, validation, family.

A scenario is an arena of straight wall segments, lamps that are on or off, a start pose, a
target point and the intersections where the robot must turn. It is plain JSON (version 1)::

    {
      "format": "rfvjax-khepera-scenario",
      "version": 1,
      "name": "LRL",                          # optional free text
      "description": "...",                   # optional free text
      "bounds": [xmin, ymin, xmax, ymax],     # metres; everything must lie inside
      "wall_thickness": 0.01,                 # metres, > 0
      "walls": [[x0, y0, x1, y1], ...],       # wall centre lines, metres, at least one
      "lamps": [{"pos": [x, y], "on": true}, ...],
      "start": {"pos": [x, y], "heading": 90.0},   # heading in degrees, 0 = +x, 90 = +y
      "target": [x, y],
      "intersections": [{"pos": [x, y], "turn": "left"}, ...]   # "left" or "right", in path order
    }

Every key is required except ``name`` and ``description``; any other key is an error. Loading
also checks the geometry: the robot must start clear of every wall, the target and lamps must
be inside the bounds and off the walls, and the target must be reachable from the start. The
geodesic distance to the target (for the fitness's ``d(t)``) is computed on load, on a 1 cm raster
of the free space, with :func:`scipy.sparse.csgraph.dijkstra`.

The family (:func:`family`): one H-tree maze of 12 cm corridors (a complete binary tree of
T-junctions, depth 3) shared by all eight scenarios. Scenario ``"LRL"`` has its three lamps on,
off, on: lamp ``i`` sits beside the corridor halfway before intersection ``i`` (30-36 cm from it,
beyond the 25 cm a lamp can be seen from, so the signal must be remembered) and means "turn
left at the next intersection" when on. The target is the leaf the three turns lead to; the
other seven leaves are dead ends. All scenarios share walls, so one MJX model serves them all.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rfvjax._jsonio import DataFileError, array, atomic_write, number, object_, read_json

__all__ = ["FORMAT", "VERSION", "ScenarioError", "Scenario", "from_dict", "to_dict", "load", "save",
           "family", "TRAIN", "HELD_OUT", "CELL", "ROBOT_RADIUS", "passages", "turns_taken", "stack_lamps"]

FORMAT = "rfvjax-khepera-scenario"
VERSION = 1
CELL = 0.12  # corridor width of the generated family, metres (a Khepera is 55 mm wide)
ROBOT_RADIUS = 0.0275  # the Khepera I's body, metres
RASTER = 0.01  # resolution of the geodesic distance field, metres

# The paper trains on e = 4 scenarios. These four turn each way twice at every intersection and
# contain every (previous turn, next turn) pair, so a controller must also learn to forget.
TRAIN = ("LLR", "LRL", "RLL", "RRR")
HELD_OUT = ("LLL", "LRR", "RLR", "RRL")

_TOP = ("format", "version", "bounds", "wall_thickness", "walls", "lamps", "start", "target", "intersections")


class ScenarioError(DataFileError):
    """A scenario file (or dict) is malformed or geometrically impossible; the message says where."""


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario. Arrays are float64 NumPy; lengths in metres, angles in radians."""

    name: str
    description: str
    bounds: tuple  # (xmin, ymin, xmax, ymax)
    wall_thickness: float
    walls: np.ndarray  # (W, 4) centre lines x0, y0, x1, y1
    lamps: np.ndarray  # (N, 2)
    lamp_on: np.ndarray  # (N,) bool
    start: np.ndarray  # (3,) x, y, heading
    target: np.ndarray  # (2,)
    intersections: np.ndarray  # (J, 2)
    turns: tuple  # (J,) "left" / "right"

    @functools.cached_property
    def _geo(self):
        return _distance_field(self)

    @property
    def distance_field(self) -> tuple[np.ndarray, np.ndarray]:
        """(origin (2,), field (H, W)): geodesic distance to the target on a RASTER grid; cells
        the robot cannot occupy take their nearest free cell's value."""
        return self._geo[:2]

    @property
    def max_distance(self) -> float:
        """The largest geodesic distance to the target from anywhere in the maze (the normaliser
        of the fitness's ``d(t)``)."""
        return self._geo[2]

    @property
    def path_length(self) -> float:
        """Geodesic distance from the start to the target, metres."""
        return float(geodesic(self, self.start[None, :2])[0])

    def same_walls(self, other: "Scenario") -> bool:
        return (self.wall_thickness == other.wall_thickness and self.walls.shape == other.walls.shape
                and bool(np.all(self.walls == other.walls)))


def _point(v, where):
    return np.array([number(x, f"{where}[{i}]") for i, x in enumerate(array(v, where, 2, "x, y"))])


def _segment_distance(p: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance from points p (..., 2) to wall centre lines (W, 4): (..., W)."""
    a, b = walls[:, :2], walls[:, 2:]
    ab = b - a
    t = np.einsum("...wk,wk->...w", p[..., None, :] - a, ab) / np.maximum(np.einsum("wk,wk->w", ab, ab), 1e-30)
    q = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(p[..., None, :] - q, axis=-1)


def _parse(d: Any) -> Scenario:
    object_(d, "scenario", _TOP, ("name", "description"))
    if d["format"] != FORMAT:
        raise ScenarioError(f"format: expected {FORMAT!r}, got {d['format']!r}")
    if d["version"] != VERSION or isinstance(d["version"], bool):
        raise ScenarioError(f"version: expected {VERSION}, got {d['version']!r}")
    for k in ("name", "description"):
        if k in d and not isinstance(d[k], str):
            raise ScenarioError(f"{k}: expected a string")
    lo_x, lo_y, hi_x, hi_y = [number(v, f"bounds[{i}]") for i, v in enumerate(array(d["bounds"], "bounds", 4))]
    if not (lo_x < hi_x and lo_y < hi_y):
        raise ScenarioError(f"bounds: expected xmin < xmax and ymin < ymax, got {d['bounds']}")
    th = number(d["wall_thickness"], "wall_thickness")
    if th <= 0:
        raise ScenarioError(f"wall_thickness: must be > 0, got {th}")
    walls = array(d["walls"], "walls")
    if not walls:
        raise ScenarioError("walls: at least one wall is needed")
    W = np.array([[number(v, f"walls[{i}][{j}]") for j, v in enumerate(array(w, f"walls[{i}]", 4, "x0, y0, x1, y1"))]
                  for i, w in enumerate(walls)])
    for i, w in enumerate(W):
        if np.hypot(w[2] - w[0], w[3] - w[1]) == 0:
            raise ScenarioError(f"walls[{i}]: has zero length")
    lamps, on = [], []
    for i, lamp in enumerate(array(d["lamps"], "lamps")):
        object_(lamp, f"lamps[{i}]", ("pos", "on"))
        if not isinstance(lamp["on"], bool):
            raise ScenarioError(f"lamps[{i}].on: expected true or false")
        lamps.append(_point(lamp["pos"], f"lamps[{i}].pos"))
        on.append(lamp["on"])
    object_(d["start"], "start", ("pos", "heading"))
    start = np.append(_point(d["start"]["pos"], "start.pos"), math.radians(number(d["start"]["heading"], "start.heading")))
    target = _point(d["target"], "target")
    inter, turns = [], []
    for i, it in enumerate(array(d["intersections"], "intersections")):
        object_(it, f"intersections[{i}]", ("pos", "turn"))
        if it["turn"] not in ("left", "right"):
            raise ScenarioError(f"intersections[{i}].turn: expected 'left' or 'right', got {it['turn']!r}")
        inter.append(_point(it["pos"], f"intersections[{i}].pos"))
        turns.append(it["turn"])

    def inside(p, where):
        if not (lo_x <= p[0] <= hi_x and lo_y <= p[1] <= hi_y):
            raise ScenarioError(f"{where} {p.tolist()} is outside the arena bounds {[lo_x, lo_y, hi_x, hi_y]}")

    def clear(p, where, radius):
        gap = _segment_distance(p, W) - th / 2 - radius
        if gap.min() < 0:
            raise ScenarioError(f"{where} {p.tolist()} is inside or against walls[{int(np.argmin(gap))}] "
                                f"(clearance {gap.min() * 1000:.1f} mm)")

    inside(start[:2], "start.pos")
    clear(start[:2], "start.pos: the robot", ROBOT_RADIUS)
    inside(target, "target")
    clear(target, "target", 0.0)
    for i, p in enumerate(lamps):
        inside(p, f"lamps[{i}].pos")
    for i, p in enumerate(inter):
        inside(p, f"intersections[{i}].pos")
    sc = Scenario(name=d.get("name", ""), description=d.get("description", ""), bounds=(lo_x, lo_y, hi_x, hi_y),
                  wall_thickness=th, walls=W, lamps=np.array(lamps).reshape(-1, 2), lamp_on=np.array(on, bool),
                  start=start, target=target, intersections=np.array(inter).reshape(-1, 2), turns=tuple(turns))
    if not sc._geo[3]:
        raise ScenarioError("target: not reachable from the start without crossing a wall")
    return sc


def from_dict(d: Any) -> Scenario:
    """Validates a parsed scenario; raises :class:`ScenarioError` naming the problem."""
    try:
        return _parse(d)
    except ScenarioError:
        raise
    except DataFileError as e:
        raise ScenarioError(str(e)) from None


def to_dict(sc: Scenario) -> dict:
    r = lambda a: [float(v) for v in np.asarray(a).ravel()]  # noqa: E731
    return {"format": FORMAT, "version": VERSION, "name": sc.name, "description": sc.description,
            "bounds": list(sc.bounds), "wall_thickness": sc.wall_thickness, "walls": [r(w) for w in sc.walls],
            "lamps": [{"pos": r(p), "on": bool(o)} for p, o in zip(sc.lamps, sc.lamp_on)],
            "start": {"pos": r(sc.start[:2]), "heading": math.degrees(float(sc.start[2]))}, "target": r(sc.target),
            "intersections": [{"pos": r(p), "turn": t} for p, t in zip(sc.intersections, sc.turns)]}


def load(path) -> Scenario:
    d = read_json(path, ScenarioError)
    try:
        return from_dict(d)
    except ScenarioError as e:
        raise ScenarioError(f"{path}: {e}") from None


def save(path, sc: Scenario) -> None:
    """Writes the scenario atomically, one wall per line."""
    d = to_dict(sc)
    walls = d.pop("walls")
    text = json.dumps(d, indent=2)
    body = ",\n".join("    " + json.dumps(w) for w in walls)
    text = text[:-2] + f',\n  "walls": [\n{body}\n  ]\n}}\n'
    atomic_write(Path(path), text)


def stack_lamps(scenarios) -> tuple[np.ndarray, np.ndarray]:
    """Lamps of several scenarios as (E, N, 2) positions and (E, N) on flags, N the most any
    scenario has (at least 1): shorter lists are padded with lamps that are off."""
    N = max(1, max(len(sc.lamps) for sc in scenarios))
    lamps, on = np.zeros((len(scenarios), N, 2)), np.zeros((len(scenarios), N), bool)
    for i, sc in enumerate(scenarios):
        lamps[i, :len(sc.lamps)], on[i, :len(sc.lamps)] = sc.lamps, sc.lamp_on
    return lamps, on


# --- geodesic distance ---------------------------------------------------------------------

def _distance_field(sc: Scenario):
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    lo_x, lo_y, hi_x, hi_y = sc.bounds
    nx, ny = int(math.ceil((hi_x - lo_x) / RASTER)) + 1, int(math.ceil((hi_y - lo_y) / RASTER)) + 1
    origin = np.array([lo_x, lo_y])
    xy = origin + RASTER * np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy"), -1)  # (ny, nx, 2)
    # A cell is free when a point robot there is clear of every wall by a little more than half a
    # raster cell, so that free cells on both sides of a wall never touch.
    free = (_segment_distance(xy, sc.walls) - sc.wall_thickness / 2).min(-1) > 0.75 * RASTER
    idx = -np.ones(free.shape, np.int64)
    idx[free] = np.arange(free.sum())
    rows, cols, w = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # Cell (y, x) links to (y + dy, x + dx): slice both so that they line up.
        ya, xa = slice(0, ny - dy), slice(max(0, -dx), nx - max(0, dx))
        yb, xb = slice(dy, ny), slice(max(0, dx), nx - max(0, -dx))
        a, b = idx[ya, xa], idx[yb, xb]
        ok = (a >= 0) & (b >= 0)
        rows.append(a[ok]), cols.append(b[ok]), w.append(np.full(ok.sum(), RASTER * math.hypot(dx, dy)))
    n = int(free.sum())
    g = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    tj, ti = np.round((sc.target - origin) / RASTER).astype(int)[::-1]
    if not (0 <= tj < ny and 0 <= ti < nx and free[tj, ti]):
        # The nearest free cell stands in for a target placed within a raster cell of a wall.
        near = ndimage.distance_transform_edt(~free, return_indices=True)[1]
        tj, ti = near[:, min(max(tj, 0), ny - 1), min(max(ti, 0), nx - 1)]
    dist = dijkstra(g, directed=False, indices=int(idx[tj, ti]))
    field = np.full(free.shape, np.inf)
    field[free] = dist + np.linalg.norm(xy[tj, ti] - sc.target)
    # Blocked cells (against walls) copy their nearest free cell, so d(t) stays defined when the
    # robot touches a wall.
    near = ndimage.distance_transform_edt(~free, return_indices=True)[1]
    field = field[near[0], near[1]]
    # Free space that does not connect to the target (outside the maze) is "as far as it gets".
    finite = np.isfinite(field)
    dmax = float(field[finite].max())
    sj, si = np.round((sc.start[:2] - origin) / RASTER).astype(int)[::-1]
    start_reached = bool(finite[min(max(sj, 0), ny - 1), min(max(si, 0), nx - 1)])
    field[~finite] = dmax
    return origin, field, dmax, start_reached


def geodesic(sc: Scenario, p: np.ndarray) -> np.ndarray:
    """Geodesic distance to the target of points p (N, 2), metres (bilinear on the raster)."""
    origin, field = sc.distance_field
    return _bilinear(origin, field, np.asarray(p, np.float64), np)


def _bilinear(origin, field, p, xp):
    ny, nx = field.shape
    u = (p - origin) / RASTER
    i0 = xp.clip(xp.floor(u).astype(np.int32), 0, np.array([nx - 2, ny - 2]))
    f = xp.clip(u - i0, 0.0, 1.0)
    x0, y0 = i0[..., 0], i0[..., 1]
    v00, v10 = field[y0, x0], field[y0, x0 + 1]
    v01, v11 = field[y0 + 1, x0], field[y0 + 1, x0 + 1]
    fx, fy = f[..., 0], f[..., 1]
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


# --- the paper's family: an H-tree of T-junctions ------------------------------------------

# Corridor lengths in cells between the junctions of the H-tree: the stem (start to the first
# junction), then each level's branches. Lamps sit at half a branch (>= 30 cm) before each junction.
_STEM, _LEVELS = 5, (6, 5, 3)


def _rot(v, left: bool):
    return (-v[1], v[0]) if left else (v[1], -v[0])


def _tree_cells():
    """Open cells and (junction, heading-in) of the full H-tree, in cell units; J1 at (0, 0)."""
    cells = {(0, -k) for k in range(_STEM + 1)}
    frontier = [((0, 0), (0, 1))]
    for L in _LEVELS:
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


@functools.lru_cache(maxsize=None)
def _family_dicts() -> dict:
    cells = _tree_cells()
    walls = [[v * CELL for v in w] for w in _walls_from_cells(cells)]
    # Extend each wall by half its thickness at both ends so that corners close.
    th = 0.01
    ext = []
    for x0, y0, x1, y1 in walls:
        dx, dy = np.sign(x1 - x0) * th / 2, np.sign(y1 - y0) * th / 2
        ext.append([round(x0 - dx, 6), round(y0 - dy, 6), round(x1 + dx, 6), round(y1 + dy, 6)])
    xs = [c[0] for c in cells]
    ys = [c[1] for c in cells]
    bounds = [(min(xs) - 1) * CELL, (min(ys) - 1) * CELL, (max(xs) + 1) * CELL, (max(ys) + 1) * CELL]
    out = {}
    for signals in itertools.product((True, False), repeat=3):
        name = "".join("L" if s else "R" for s in signals)
        j, h = np.zeros(2), np.array([0.0, 1.0])  # junction (metres) and heading into it
        seg = [_STEM, *_LEVELS]
        lamps, inter = [], []
        for level, on in enumerate(signals):
            # Halfway along the corridor into this junction, 1.5 cm from its left-hand wall.
            pos = j - h * seg[level] / 2 * CELL + np.array(_rot(h, True)) * (CELL / 2 - 0.015)
            lamps.append({"pos": [round(float(v), 6) for v in pos], "on": on})
            inter.append({"pos": [round(float(v), 6) for v in j], "turn": "left" if on else "right"})
            h = np.array(_rot(h, on), float)
            j = j + h * seg[level + 1] * CELL
        target = [round(float(v), 6) for v in j]
        out[name] = {
            "format": FORMAT, "version": VERSION, "name": name,
            "description": (f"H-tree maze, lamps {'/'.join('on' if s else 'off' for s in signals)}: turns "
                            f"{', '.join('left' if s else 'right' for s in signals)}."),
            "bounds": [round(b, 6) for b in bounds], "wall_thickness": th, "walls": ext,
            "lamps": lamps,
            "start": {"pos": [0.0, -_STEM * CELL], "heading": 90.0},
            "target": target, "intersections": inter,
        }
    return out


def family(names=None) -> list[Scenario]:
    """The eight H-tree scenarios (or those named, e.g. :data:`TRAIN`), validated like files."""
    ds = _family_dicts()
    names = tuple(ds) if names is None else tuple(names)
    unknown = [n for n in names if n not in ds]
    if unknown:
        raise ValueError(f"unknown scenario {unknown[0]!r}; the family is {', '.join(ds)}")
    return [from_dict(json.loads(json.dumps(ds[n]))) for n in names]


# --- turns ---------------------------------------------------------------------------------

def passages(sc: Scenario, xy: np.ndarray, radius: float = CELL) -> list:
    """When the robot passed each intersection, from its trajectory xy (T, 2).

    At intersection ``i`` the robot *arrives* at its first sample within ``radius`` (after it
    left intersection ``i-1``) and *leaves* at the next sample farther than ``1.5 radius``.

    Returns one ``(arrive, leave)`` step pair per intersection, None from the first one not
    passed on.
    """
    xy = np.asarray(xy, np.float64)
    out, t = [], 0
    for j in sc.intersections:
        near = np.flatnonzero(np.linalg.norm(xy[t:] - j, axis=1) < radius)
        far = np.flatnonzero(np.linalg.norm(xy[t + near[0]:] - j, axis=1) > 1.5 * radius) if len(near) else []
        if not len(far):
            break
        a = t + near[0]
        out.append((int(a), int(a + far[0])))
        t = a + far[0]
    return out + [None] * (len(sc.intersections) - len(out))


def turns_taken(sc: Scenario, xy: np.ndarray, radius: float = CELL) -> list:
    """Which way the robot turned at each intersection, from its trajectory xy (T, 2).

    The turn is the sign of the cross product of (junction - position just before arriving)
    and (position on leaving - junction), see :func:`passages`. Returns one entry per
    intersection: "left", "right", "straight" or None (not reached).
    """
    xy = np.asarray(xy, np.float64)
    out, prev = [], 0
    for j, p in zip(sc.intersections, passages(sc, xy, radius)):
        if p is None:
            out.append(None)
            continue
        a, b = p
        u, v = j - xy[max(a - 1, prev)], xy[b] - j
        u = j - xy[prev] if np.linalg.norm(u) < 1e-9 else u
        c = u[0] * v[1] - u[1] * v[0]
        cos = abs(c) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12)
        out.append("straight" if cos < 0.5 else ("left" if c > 0 else "right"))
        prev = b
    return out
