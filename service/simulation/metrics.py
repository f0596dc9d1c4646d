"""Closed-loop metrics, with separation and clearance checked in continuous time.

Definitions (all distances in metres, between centres unless stated):

* separation of drones i, j: ``|p_i(t) - p_j(t)|``; a drone-drone collision is separation
  ``< 2 R_drone`` (paper Eq. 8).
* clearance of drone i to obstacle o: the signed distance from the drone *centre* to the obstacle
  surface minus ``R_drone`` (see :mod:`service.simulation.geometry`; the same signed distance as
  ``service.mpc.clearance``). The drone touches the obstacle when clearance ``< 0``.
* a collision *event* is a maximal stretch of time during which one pair (or one drone and one
  obstacle) stays in collision; ``collisions`` counts events, not samples.

Formation error (goal-offset scenarios such as ``crossing`` and ``swap`` start the drones far
from their slots, so the distance to the slot measures the trip, not the formation):

* shape error of drone i at a tick: its offset from its desired position (paper Eq. 3) after
  removing the fleet's common offset, ``|(p_i - d_i) - mean_j (p_j - d_j)|``. A formation that is
  translated as a whole (lagging or leading the reference) has no shape error.
* the formation has *joined* at the first tick at which every drone's shape error is within
  ``goal_tolerance_m`` (``formation_join_s``; 0 when the drones start in formation, None if the
  formation never forms).
* ``formation_error_rms_m``: RMS shape error over drones and the ticks from the join on (None if
  never joined): how well the fleet holds its shape once it has it.
* ``tracking_error_rms_m``: RMS of ``|p_i - d_i|`` over the whole run (what
  ``formation_error_rms_m`` used to be: includes the common lag and the join trip).
* ``formation_error_final_m``: the largest ``|p_i - d_i|`` at the last tick.

The minima are taken over the exact piecewise-quadratic trajectory of the plant, not only at the
samples. For each segment a Lipschitz lower bound of the distance is computed from its endpoint
values and the largest relative speed on it, ``(d0 + d1 - L h) / 2`` (the speed is linear on a
segment, so ``L = max(|v0|, |v1|)`` bounds it, and the distance functions are 1-Lipschitz in the
position). Only segments whose bound falls below the minimum found at the samples (or below the
collision threshold) are refined, by evaluating the exact quadratic at ``REFINE_POINTS`` points;
with segments of at most a few centimetres the remaining error is below a millimetre.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .geometry import obstacle_clearance
from .plant import Trajectory

__all__ = [
    "METRIC_KEYS",
    "REFINE_POINTS",
    "clearance_report",
    "fleet_metrics",
    "formation_report",
    "separation_report",
]

REFINE_POINTS = 65

METRIC_KEYS = (
    "completed",
    "collisions",
    "min_separation_m",
    "min_clearance_m",
    "formation_error_rms_m",
    "formation_error_final_m",
    "formation_join_s",
    "tracking_error_rms_m",
    "time_to_goal_s",
    "control_effort",
    "solve_ms_median",
    "solve_ms_p95",
    "solve_ms_p99",
    "solve_ms_max",
    "solver_failures",
    "ticks",
)


def _events(in_collision: np.ndarray) -> int:
    """Number of maximal runs of True along axis 0, summed over the other axis."""
    if in_collision.size == 0:
        return 0
    previous = np.vstack([np.zeros((1, in_collision.shape[1]), bool), in_collision[:-1]])
    return int(np.count_nonzero(in_collision & ~previous))


def _refine(
    traj: Trajectory,
    distance_end: np.ndarray,
    speed_end: np.ndarray,
    threshold: float,
    distance_at: Any,
) -> tuple[float, int]:
    """Continuous-time minimum of a distance (S + 1, E) and the events below ``threshold``.

    ``distance_at(k, e, s)`` returns the exact distance for segments ``k``, entities ``e`` (both
    (M,)) at fractions ``s`` (P,) as an (M, P) array.
    """
    if distance_end.shape[1] == 0:
        return math.inf, 0
    h = np.diff(traj.t)[:, None]
    lipschitz = np.maximum(speed_end[:-1], speed_end[1:])
    bound = 0.5 * (distance_end[:-1] + distance_end[1:] - lipschitz * h)
    sampled_min = float(distance_end.min())
    interest = max(sampled_min, threshold)
    k, e = np.nonzero(bound < interest)
    segment_min = np.minimum(distance_end[:-1], distance_end[1:])
    if k.size:
        s = np.linspace(0.0, 1.0, REFINE_POINTS)
        refined = np.empty(k.size)
        for lo in range(0, k.size, 4096):  # bounded memory on long runs
            sl = slice(lo, lo + 4096)
            refined[sl] = distance_at(k[sl], e[sl], s).min(axis=1)
        segment_min[k, e] = np.minimum(segment_min[k, e], refined)
    # A run of the plant cannot start a segment in collision without the previous one ending in
    # it, so events are runs of consecutive colliding segments.
    return float(segment_min.min()), _events(segment_min < threshold)


def separation_report(traj: Trajectory, r_drone: float) -> tuple[float, int]:
    """(minimum separation over continuous time, number of drone-drone collision events)."""
    n = traj.x.shape[1]
    i, j = np.triu_indices(n, 1)
    rel = traj.x[:, i] - traj.x[:, j]  # (S + 1, P, 6)
    distance_end = np.linalg.norm(rel[..., :3], axis=-1)
    speed_end = np.linalg.norm(rel[..., 3:], axis=-1)

    def distance_at(k: np.ndarray, e: np.ndarray, s: np.ndarray) -> np.ndarray:
        tau = (traj.t[k + 1] - traj.t[k])[:, None, None] * s[None, :, None]
        r = rel[k, e]
        a = traj.a[k, i[e]] - traj.a[k, j[e]]
        p = r[:, None, :3] + r[:, None, 3:] * tau + 0.5 * a[:, None] * tau * tau
        return np.linalg.norm(p, axis=-1)

    return _refine(traj, distance_end, speed_end, 2.0 * r_drone, distance_at)


def clearance_report(
    traj: Trajectory, obstacles: Sequence[Any], r_drone: float
) -> tuple[float, int]:
    """(minimum clearance over continuous time, number of drone-obstacle collision events)."""
    n = traj.x.shape[1]
    if not obstacles or n == 0:
        return math.inf, 0
    pos, vel = traj.x[..., :3], traj.x[..., 3:]
    t = np.broadcast_to(traj.t[:, None], pos.shape[:2])
    columns, speeds = [], []
    for obstacle in obstacles:
        columns.append(obstacle_clearance(obstacle, pos, t) - r_drone)
        v_obs = np.array([*obstacle.velocity, 0.0])
        speeds.append(np.linalg.norm(vel - v_obs, axis=-1))
    distance_end = np.concatenate(columns, axis=1)  # (S + 1, M * N), obstacle-major
    speed_end = np.concatenate(speeds, axis=1)

    def distance_at(k: np.ndarray, e: np.ndarray, s: np.ndarray) -> np.ndarray:
        o, d = np.divmod(e, n)
        tau = (traj.t[k + 1] - traj.t[k])[:, None] * s[None, :]
        x = traj.x[k, d]
        a = traj.a[k, d]
        tt = tau[..., None]
        p = x[:, None, :3] + x[:, None, 3:] * tt + 0.5 * a[:, None] * tt * tt
        times = traj.t[k, None] + tau
        out = np.empty((k.size, s.size))
        for index in np.unique(o):
            rows = o == index
            out[rows] = obstacle_clearance(obstacles[index], p[rows], times[rows])
        return out - r_drone

    return _refine(traj, distance_end, speed_end, 0.0, distance_at)


def formation_report(
    tick_times: np.ndarray, positions: np.ndarray, desired: np.ndarray, join_tolerance_m: float
) -> tuple[float | None, float | None]:
    """(join time, RMS shape error from the join on), see the module docstring.

    ``positions`` and ``desired`` are (T + 1, N, 3) at ``tick_times``.
    """
    offset = positions - desired
    shape = np.linalg.norm(offset - offset.mean(axis=1, keepdims=True), axis=-1)  # (T + 1, N)
    formed = np.nonzero(np.all(shape <= join_tolerance_m, axis=1))[0]
    if formed.size == 0:
        return None, None
    first = int(formed[0])
    return float(tick_times[first]), float(np.sqrt(np.mean(shape[first:] ** 2)))


def fleet_metrics(
    *,
    trajectory: Trajectory,
    tick_times: np.ndarray,
    tick_states: np.ndarray,
    desired_positions: np.ndarray,
    inputs: np.ndarray,
    dt: float,
    obstacles: Sequence[Any],
    r_drone: float,
    goal_tolerance_m: float,
    solve_times_s: Sequence[float],
    solver_failures: int,
    fallbacks: Mapping[str, int],
) -> dict[str, Any]:
    """Every metric of docs/architecture.md plus the collision and fallback breakdown.

    ``tick_states`` (T + 1, N, 6) and ``desired_positions`` (T + 1, N, 3) at ``tick_times``;
    ``inputs`` (T, N, 3) the commands applied. ``time_to_goal_s`` is the first tick time from which
    every drone stays within the goal tolerance of its final desired position (None if never);
    ``min_clearance_m`` is ``inf`` without obstacles.
    """
    min_sep, sep_events = separation_report(trajectory, r_drone)
    min_clear, clear_events = clearance_report(trajectory, obstacles, r_drone)
    error = np.linalg.norm(tick_states[..., :3] - desired_positions, axis=-1)  # (T + 1, N)
    goal_error = np.linalg.norm(tick_states[..., :3] - desired_positions[-1], axis=-1)
    at_goal = np.all(goal_error <= goal_tolerance_m, axis=1)
    time_to_goal: float | None = None
    if at_goal[-1]:
        last_out = np.nonzero(~at_goal)[0]
        first = 0 if last_out.size == 0 else int(last_out[-1]) + 1
        time_to_goal = float(tick_times[first])
    collisions = sep_events + clear_events
    join_s, shape_rms = formation_report(
        tick_times, tick_states[..., :3], desired_positions, goal_tolerance_m
    )
    solve_ms = np.asarray(solve_times_s, dtype=float) * 1e3
    return {
        "completed": bool(at_goal[-1] and collisions == 0),
        "collisions": collisions,
        "drone_collisions": sep_events,
        "obstacle_collisions": clear_events,
        "min_separation_m": min_sep,
        "min_clearance_m": min_clear,
        "formation_error_rms_m": shape_rms,
        "formation_error_final_m": float(error[-1].max()),
        "formation_join_s": join_s,
        "tracking_error_rms_m": float(np.sqrt(np.mean(error**2))),
        "time_to_goal_s": time_to_goal,
        "control_effort": float(np.sum(inputs**2) * dt),
        "solve_ms_median": float(np.median(solve_ms)) if solve_ms.size else math.nan,
        "solve_ms_p95": float(np.percentile(solve_ms, 95)) if solve_ms.size else math.nan,
        "solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms.size else math.nan,
        "solve_ms_max": float(solve_ms.max()) if solve_ms.size else math.nan,
        "solver_failures": int(solver_failures),
        "fallbacks_shifted": int(fallbacks.get("shifted", 0)),
        "fallbacks_braking": int(fallbacks.get("braking", 0)),
        "ticks": int(inputs.shape[0]),
    }
