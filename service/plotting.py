"""Fig. 3-6 style plots of a closed-loop run: a top view (x-y) and a side view (along-track vs
altitude), drawn with matplotlib's Agg backend (no display needed).

The top view has x (north) to the right and y (east) up, as the paper's x-y plots. Drawn: every
drone's path (its own colour, line style and marker, so overlapping paths stay apart), start and
end points, the reference path (dashed), the formation shape at a few instants (faint lines
joining each drone to its nearest neighbours in the formation), the obstacles - cylinders as
circles, prisms as polygons, moving ones at their start (solid) and end (faded) positions joined
by an arrow - and the collisions (red crosses where one begins) in the top view; the same paths
against altitude (-z) in the side view, with each obstacle as its footprint along the track
times its altitude band. The side view's horizontal axis is the distance along the reference's
overall horizontal direction (start to end), or north if the reference does not move
horizontally. The legend sits below the views; more than ``MANY_DRONES`` drones are told apart
by a colour bar instead of one legend entry each.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrowPatch, Polygon, Rectangle

from service.simulation.closed_loop import SimulationResult

__all__ = ["collision_points", "plot_result", "save_plot", "shape_edges"]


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


def collision_points(result: SimulationResult, r_drone: float) -> np.ndarray:
    """(K, 3) positions where a collision begins, on the sub-stepped trajectory: the midpoint of
    a pair closer than ``2 r_drone``, or a drone whose clearance to an obstacle drops below 0."""
    from service.simulation.geometry import obstacle_clearance

    traj = result.trajectory
    pos = traj.x[..., :3]
    n = pos.shape[1]
    points: list[np.ndarray] = []

    def onsets(hit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        before = np.vstack([np.zeros((1, hit.shape[1]), bool), hit[:-1]])
        return np.nonzero(hit & ~before)

    if n >= 2:
        i, j = np.triu_indices(n, 1)
        d = np.linalg.norm(pos[:, i] - pos[:, j], axis=-1)
        for k, e in zip(*onsets(d < 2.0 * r_drone), strict=True):
            points.append(0.5 * (pos[k, i[e]] + pos[k, j[e]]))
    t = np.broadcast_to(traj.t[:, None], pos.shape[:2])
    for o in result.obstacles:
        clear = obstacle_clearance(o, pos, t) - r_drone
        for k, e in zip(*onsets(clear < 0.0), strict=True):
            points.append(pos[k, e])
    return np.array(points).reshape(-1, 3)


def _footprint_along(o: Any, axis: np.ndarray, origin: np.ndarray, shift: np.ndarray,
                     ) -> tuple[float, float]:
    """The along-track interval an obstacle's footprint covers (moved by ``shift``)."""
    if hasattr(o, "radius"):
        c = float((np.asarray(o.center) + shift - origin) @ axis)
        return c - o.radius, c + o.radius
    proj = (np.asarray(o.vertices, dtype=float) + shift - origin) @ axis
    return float(proj.min()), float(proj.max())


LINE_STYLES = ("-", "--", "-.", ":")
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">")
MANY_DRONES = 10
"""More drones than this: a colour bar names them instead of one legend entry each."""


def plot_result(result: SimulationResult, title: str | None = None, *,
                r_drone: float | None = None) -> Figure:
    """The top and side views of ``result`` as one figure; with ``r_drone`` the collisions (their
    onsets) are marked with red crosses."""
    fig, (top, side) = plt.subplots(1, 2, figsize=(13, 6.2), layout="constrained")
    pos = result.states[..., :3]
    n = pos.shape[1]
    many = n > MANY_DRONES
    cmap = plt.get_cmap("turbo" if many else "tab10")
    colours = cmap(np.linspace(0.05, 0.95, n)) if many else cmap(np.arange(n) % 10)
    t_end = float(result.times[-1])
    ref = result.reference
    axis = _along_track_axis(ref)
    along = lambda p: (p[..., :2] - ref[0, :2]) @ axis  # noqa: E731

    obstacle_style = {"facecolor": "0.45", "edgecolor": "0.2", "lw": 0.6}
    for o in result.obstacles:
        velocity = np.asarray(o.velocity, dtype=float)
        moving = bool(np.any(velocity != 0.0))
        top.add_patch(_obstacle_patch(o, np.zeros(2), alpha=0.75, zorder=2, **obstacle_style))
        if moving:
            end_shift = velocity * t_end
            top.add_patch(_obstacle_patch(o, end_shift, alpha=0.25, zorder=2, **obstacle_style))
            start = _obstacle_centre(o)
            top.add_patch(
                FancyArrowPatch(start, start + end_shift, arrowstyle="-|>", mutation_scale=14,
                                color="0.2", zorder=3)
            )

    top.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="reference", zorder=4)
    side.plot(along(ref), -ref[:, 2], "k--", lw=1.0)
    # The formation first, faint and below the paths, so that it does not hide their colours.
    edges = shape_edges(result.offsets)
    for k in _formation_instants(len(result.times)):
        for i, j in edges:
            seg = pos[k, [i, j]]
            top.plot(seg[:, 0], seg[:, 1], "-", color="0.55", lw=0.7, alpha=0.6, zorder=3)
            side.plot(along(seg), -seg[:, 2], "-", color="0.55", lw=0.7, alpha=0.6)
    top.plot([], [], "-", color="0.55", lw=0.7, label="formation (5 instants)")
    every = max(1, len(result.times) // 12)
    for i in range(n):
        style = {"color": colours[i], "lw": 1.5, "alpha": 0.9,
                 "ls": LINE_STYLES[(i // 10 if many else i) % len(LINE_STYLES)],
                 "marker": MARKERS[i % len(MARKERS)], "ms": 4, "markevery": (i % every, every)}
        label = None if many else f"drone {i}"
        top.plot(pos[:, i, 0], pos[:, i, 1], zorder=5, label=label, **style)
        side.plot(along(pos[:, i]), -pos[:, i, 2], **style)
    top.plot(pos[0, :, 0], pos[0, :, 1], "o", mfc="white", mec="0.1", ms=5, zorder=7,
             label="start")
    top.plot(pos[-1, :, 0], pos[-1, :, 1], "o", color="0.1", ms=4, zorder=7, label="end")

    # Side view: each obstacle as its along-track footprint times its altitude band (-z_max to
    # -z_min; unbounded ones to the edge of the view), a projection across the track.
    side.ticklabel_format(useOffset=False)
    low, high = side.get_ylim()
    if high - low < 4.0:  # level flight: show a few metres, not millimetre wobbles
        mid = 0.5 * (low + high)
        low, high = mid - 2.0, mid + 2.0
    side.set_ylim(low, high)
    for o in result.obstacles:
        velocity = np.asarray(o.velocity, dtype=float)
        shifts = [np.zeros(2)] + ([velocity * t_end] if np.any(velocity != 0.0) else [])
        for index, shift in enumerate(shifts):
            a, b = _footprint_along(o, axis, ref[0, :2], shift)
            bottom = max(-o.z_max, low - 1.0) if math.isfinite(o.z_max) else low - 1.0
            top_alt = min(-o.z_min, high + 1.0) if math.isfinite(o.z_min) else high + 1.0
            side.add_patch(Rectangle((a, bottom), b - a, top_alt - bottom, zorder=1,
                                     alpha=0.3 if index == 0 else 0.12, **obstacle_style))
    side.autoscale_view(scaley=False)
    top.plot([], [], "s", color="0.45", label="obstacle (faded: moving, at end)")

    if r_drone is not None:
        hits = collision_points(result, r_drone)
        if len(hits):
            mark = {"marker": "X", "color": "red", "mec": "darkred", "ms": 11, "ls": "none",
                    "zorder": 9}
            top.plot(hits[:, 0], hits[:, 1], label=f"collision ({len(hits)})", **mark)
            side.plot(along(hits), -hits[:, 2], **mark)

    # x-y axes as in the paper's figures (x north to the right, y east up).
    top.set_xlabel("x north (m)")
    top.set_ylabel("y east (m)")
    top.set_title("top view")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, alpha=0.3)
    side.set_xlabel("along-track (m)")
    side.set_ylabel("altitude -z (m)")
    side.set_title("side view (obstacles projected across the track)")
    side.grid(True, alpha=0.3)
    handles, labels = top.get_legend_handles_labels()
    # Outside the axes, below both views: it never covers a path or an obstacle.
    fig.legend(handles, labels, loc="outside lower center", fontsize=8,
               ncol=min(len(labels), 8), frameon=False)
    if many:
        bar = fig.colorbar(ScalarMappable(Normalize(-0.5, n - 0.5), cmap), ax=[top, side],
                           location="right", shrink=0.8, pad=0.01)
        bar.set_label("drone index")
    if title is None:
        title = f"{result.scenario}: {result.method} avoidance, {result.formation} formation"
        m = result.metrics
        if m:
            title += f" (collisions {m['collisions']}, min clearance {m['min_clearance_m']:.2f} m)"
    fig.suptitle(title)
    return fig


def save_plot(result: SimulationResult, path: str | Path, title: str | None = None, *,
              r_drone: float | None = None) -> Path:
    """Write the figure of ``result`` as a PNG to ``path``; returns the path."""
    out = Path(path)
    fig = plot_result(result, title, r_drone=r_drone)
    try:
        fig.savefig(out, dpi=110, format="png")
    finally:
        plt.close(fig)
    return out
