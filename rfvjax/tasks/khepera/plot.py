"""Top-down figures of a scenario: walls, lamps (on/off), start, target, intersections, trajectories."""

from __future__ import annotations

import numpy as np

from rfvjax.tasks.khepera import robot
from rfvjax.tasks.khepera.scenario import Scenario

__all__ = ["plot_scenario", "plot_internal"]


def plot_scenario(sc: Scenario, trajectories=(), labels=None, alive=None, ax=None, title: str | None = None,
                  show_light_range: bool = True):
    """Draws the arena from above; returns the matplotlib Figure.

    Args:
      sc: the scenario.
      trajectories: poses or positions, each (T, >=2) in metres (e.g. ``trajectory["pose"][p, e]``).
      labels: one legend label per trajectory.
      alive: optional (T,) bool per trajectory; the first False step is marked as a bump (red x).
      ax: an existing Axes to draw into.
      show_light_range: shade the 25 cm disc around each lamp that is on.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    fig = None
    if ax is None:
        lo_x, lo_y, hi_x, hi_y = sc.bounds
        w = 7.0
        fig, ax = plt.subplots(figsize=(w, max(2.5, w * (hi_y - lo_y) / (hi_x - lo_x))))
    else:
        fig = ax.figure
    c, u, h = robot.wall_boxes(sc.walls, sc.wall_thickness)
    for ci, ui, hi in zip(c, u, h):
        n = np.array([-ui[1], ui[0]])
        corners = [ci + sx * hi[0] * ui + sy * hi[1] * n for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        ax.add_patch(Polygon(corners, closed=True, facecolor="0.35", edgecolor="0.35", lw=0.5))
    for p, on in zip(sc.lamps, sc.lamp_on):
        if on and show_light_range:
            ax.add_patch(Circle(p, robot.LIGHT_RANGE, facecolor="gold", alpha=0.12, edgecolor="none"))
        ax.plot(*p, "o", ms=9, mfc="gold" if on else "white", mec="darkorange" if on else "0.4", mew=1.5, zorder=5)
    for k, (p, turn) in enumerate(zip(sc.intersections, sc.turns)):
        ax.annotate(f"{k + 1}{turn[0].upper()}", p, ha="center", va="center", fontsize=8, color="0.3", zorder=4)
    x, y, th = sc.start
    ax.add_patch(Circle((x, y), robot.RADIUS, facecolor="none", edgecolor="tab:blue", lw=1.2, zorder=5))
    ax.arrow(x, y, 0.6 * robot.RADIUS * np.cos(th), 0.6 * robot.RADIUS * np.sin(th), width=0.004, color="tab:blue",
             zorder=6)
    ax.plot(*sc.target, marker="*", ms=16, color="tab:green", mec="darkgreen", zorder=6, label="target")
    labels = list(labels) if labels is not None else [None] * len(trajectories)
    alive = list(alive) if alive is not None else [None] * len(trajectories)
    for k, tr in enumerate(trajectories):
        tr = np.asarray(tr)
        line, = ax.plot(tr[:, 0], tr[:, 1], lw=1.6, label=labels[k], zorder=7)
        ax.plot(tr[-1, 0], tr[-1, 1], "o", ms=4, color=line.get_color(), zorder=8)
        if alive[k] is not None and not np.all(alive[k]):
            b = int(np.argmin(np.asarray(alive[k])))
            ax.plot(tr[b, 0], tr[b, 1], "x", ms=10, mew=2.5, color="red", zorder=9)
    ax.set_aspect("equal")
    lo_x, lo_y, hi_x, hi_y = sc.bounds
    ax.set_xlim(lo_x, hi_x)
    ax.set_ylim(lo_y, hi_y)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    turns = ", ".join(sc.turns)
    lamps = "".join("1" if o else "0" for o in sc.lamp_on)
    ax.set_title(title if title is not None else f"scenario {sc.name}: lamps {lamps} -> {turns}", fontsize=10)
    if any(lbl for lbl in labels):
        ax.legend(loc="upper right", fontsize=8)
    return fig


def plot_internal(h, lamp_seen=None, intersections=(), ax=None, title: str | None = None, dt: float = 0.1):
    """The internal unit over time, with the steps a lamp was seen shaded and intersections marked.

    Args:
      h: (T,) internal unit values.
      lamp_seen: optional (T,) bool, e.g. light input G > 0.
      intersections: step indices at which the robot passed an intersection.
    """
    import matplotlib.pyplot as plt

    h = np.asarray(h).reshape(-1)
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 2.6))
    else:
        fig = ax.figure
    t = np.arange(len(h))
    if lamp_seen is not None:
        seen = np.asarray(lamp_seen, bool)
        ax.fill_between(t, 0, 1, where=seen, color="gold", alpha=0.35, step="mid", label="lamp seen")
    for k, s in enumerate(intersections):
        ax.axvline(s, color="0.4", ls="--", lw=1, label="intersection" if k == 0 else None)
    ax.plot(t, h, color="tab:purple", lw=1.5, label="internal unit y1")
    ax.set_ylim(min(-0.05, float(h.min()) - 0.05), max(1.05, float(h.max()) + 0.05))
    ax.set_xlim(0, len(h))
    ax.set_xlabel(f"control step ({dt:g} s)")
    ax.set_ylabel("y1")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    return fig
