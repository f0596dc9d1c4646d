"""Fig. 3-6 style plots of a closed-loop run: a top view (x-y) and a side view (along-track vs
altitude), drawn with matplotlib's Agg backend (no display needed).

The top view has x (north) to the right and y (east) up, as the paper's x-y plots. Drawn: every
drone's path, the reference path (dashed), the formation shape at a few instants (lines joining
each drone to its nearest neighbours in the formation), the obstacles - cylinders as circles,
prisms as polygons, moving ones at their start (solid) and end (faded) positions joined by an
arrow - in the top view, and the same paths against altitude (-z) in the side view. The side
view's horizontal axis is the distance along the reference's overall horizontal direction (start
to end), or north if the reference does not move horizontally.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrowPatch, Polygon

from service.simulation.closed_loop import SimulationResult

__all__ = ["plot_result", "save_plot", "shape_edges"]


def _along_track_axis(reference: np.ndarray) -> np.ndarray:
    direction = reference[-1, :2] - reference[0, :2]
    norm = float(np.linalg.norm(direction))
    return direction / norm if norm > 1e-6 else np.array([1.0, 0.0])


def _obstacle_patch(obstacle: Any, shift: np.ndarray, **style: Any) -> Any:
    if hasattr(obstacle, "radius"):
        return Circle(np.asarray(obstacle.center) + shift, obstacle.radius, **style)
    return Polygon(np.asarray(obstacle.vertices) + shift, closed=True, **style)


def _obstacle_centre(obstacle: Any) -> np.ndarray:
    if hasattr(obstacle, "radius"):
        return np.asarray(obstacle.center, dtype=float)
    return np.asarray(obstacle.vertices, dtype=float).mean(axis=0)


def shape_edges(offsets: np.ndarray) -> list[tuple[int, int]]:
    """Pairs to join when drawing the formation: each drone with its nearest neighbours in the
    formation (within 5 % of its nearest distance) - the sides of a polygon, the lines of a grid,
    and separate shapes for separate groups."""
    n = offsets.shape[0]
    if n < 2:
        return []
    d = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1) + np.diag(np.full(n, np.inf))
    nearest = d.min(axis=1)
    return [(i, j) for i in range(n) for j in range(i + 1, n)
            if d[i, j] <= 1.05 * nearest[i] or d[i, j] <= 1.05 * nearest[j]]


def _formation_instants(n_ticks: int, count: int = 5) -> np.ndarray:
    return np.unique(np.linspace(0, n_ticks - 1, count).round().astype(int))


def plot_result(result: SimulationResult, title: str | None = None) -> Figure:
    """The top and side views of ``result`` as one figure."""
    fig, (top, side) = plt.subplots(1, 2, figsize=(13, 5.5), constrained_layout=True)
    pos = result.states[..., :3]
    n = pos.shape[1]
    colours = plt.get_cmap("tab10" if n <= 10 else "tab20")(np.arange(n) % (10 if n <= 10 else 20))
    t_end = float(result.times[-1])

    for o in result.obstacles:
        velocity = np.asarray(o.velocity, dtype=float)
        moving = bool(np.any(velocity != 0.0))
        top.add_patch(_obstacle_patch(o, np.zeros(2), color="0.35", alpha=0.8, zorder=2))
        if moving:
            end_shift = velocity * t_end
            top.add_patch(_obstacle_patch(o, end_shift, color="0.35", alpha=0.25, zorder=2))
            start = _obstacle_centre(o)
            top.add_patch(
                FancyArrowPatch(start, start + end_shift, arrowstyle="-|>", mutation_scale=14,
                                color="0.2", zorder=3)
            )
    top.plot([], [], "s", color="0.35", label="obstacle (faded: moving, at end)")

    ref = result.reference
    top.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference", zorder=4)
    axis = _along_track_axis(ref)
    along = lambda p: (p[..., :2] - ref[0, :2]) @ axis  # noqa: E731
    side.plot(along(ref), -ref[:, 2], "k--", lw=1.2, label="reference")
    for i in range(n):
        top.plot(pos[:, i, 0], pos[:, i, 1], color=colours[i], lw=1.3, label=f"drone {i}", zorder=5)
        side.plot(along(pos[:, i]), -pos[:, i, 2], color=colours[i], lw=1.3, label=f"drone {i}")
    edges = shape_edges(result.offsets)
    for k in _formation_instants(len(result.times)):
        for i, j in edges:
            seg = pos[k, [i, j]]
            top.plot(seg[:, 0], seg[:, 1], "-", color="0.5", lw=0.8, zorder=6)
            side.plot(along(seg), -seg[:, 2], "-", color="0.5", lw=0.8)
        top.plot(pos[k, :, 0], pos[k, :, 1], "o", color="0.2", ms=3, zorder=7)
        side.plot(along(pos[k]), -pos[k, :, 2], "o", color="0.2", ms=3)
    top.plot([], [], "o-", color="0.4", ms=3, lw=0.8, label="formation")

    # x-y axes as in the paper's figures (x north to the right, y east up).
    top.set_xlabel("x north (m)")
    top.set_ylabel("y east (m)")
    top.set_title("top view")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, alpha=0.3)
    side.ticklabel_format(useOffset=False)
    low, high = side.get_ylim()
    if high - low < 4.0:  # level flight: show a few metres, not millimetre wobbles
        mid = 0.5 * (low + high)
        side.set_ylim(mid - 2.0, mid + 2.0)
    side.set_xlabel("along-track (m)")
    side.set_ylabel("altitude -z (m)")
    side.set_title("side view")
    side.grid(True, alpha=0.3)
    handles, labels = top.get_legend_handles_labels()
    legend_cols = 1 if len(labels) <= 8 else 2
    top.legend(handles, labels, loc="best", fontsize=7, ncol=legend_cols, framealpha=0.8)
    if title is None:
        title = f"{result.scenario}: {result.method} avoidance, {result.formation} formation"
        m = result.metrics
        if m:
            title += f" (collisions {m['collisions']}, min clearance {m['min_clearance_m']:.2f} m)"
    fig.suptitle(title)
    return fig


def save_plot(result: SimulationResult, path: str | Path, title: str | None = None) -> Path:
    """Write the figure of ``result`` as a PNG to ``path``; returns the path."""
    out = Path(path)
    fig = plot_result(result, title)
    try:
        fig.savefig(out, dpi=110, format="png")
    finally:
        plt.close(fig)
    return out
