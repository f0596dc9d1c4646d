"""Counters and safety figures of the control loop (what GET /api/metrics reports)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.control.stats import Rolling
from service.mpc import Cylinder, Prism, clearance


@dataclass
class LoopMetrics:
    tick_hz: float
    deadline_ms: float
    ticks: int = 0
    skipped_ticks: int = 0
    solver_failures: int = 0
    late_solves: int = 0
    shifted: int = 0
    brake: int = 0
    collisions: int = 0
    loop_errors: int = 0               # ticks (and fallback steps) that raised; the loop went on
    last_error: str | None = None
    last_error_tick: int | None = None
    min_separation_m: float | None = None
    min_clearance_m: float | None = None
    formation_error_m: float | None = None
    period_ms: Rolling = field(default_factory=Rolling)
    jitter_ms: Rolling = field(default_factory=Rolling)
    solve_ms: Rolling = field(default_factory=Rolling)
    separation_limit_m: float = 0.6
    clearance_limit_m: float = 0.3
    worst_separation_m: float | None = None
    worst_clearance_m: float | None = None
    overloaded: bool = False           # most recent solves late (service.control.overload)
    _colliding: set[tuple[str, ...]] = field(default_factory=set)
    new_collisions: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        solve = self.solve_ms.summary()
        return {
            "ticks": self.ticks, "skipped_ticks": self.skipped_ticks, "tick_hz": self.tick_hz,
            "tick_period_ms": self.period_ms.summary(), "tick_jitter_ms": self.jitter_ms.summary(),
            "solve_ms": {"last": self.solve_ms.last, **solve}, "deadline_ms": self.deadline_ms,
            "solver_failures": self.solver_failures, "late_solves": self.late_solves,
            "controller_overloaded": self.overloaded,
            "fallbacks": {"shifted": self.shifted, "brake": self.brake},
            "min_separation_m": self.min_separation_m, "min_clearance_m": self.min_clearance_m,
            "formation_error_m": self.formation_error_m, "collisions": self.collisions,
            "loop_errors": self.loop_errors, "last_error": self.last_error,
            "last_error_tick": self.last_error_tick,
            "worst_separation_m": self.worst_separation_m,
            "worst_clearance_m": self.worst_clearance_m,
            "safety": {"separation_m": self.separation_limit_m,
                       "clearance_m": self.clearance_limit_m},
        }

    def update_safety(self, sysids: tuple[int, ...], positions: np.ndarray,
                      obstacles: list[Cylinder | Prism],
                      silent: dict[int, tuple[float, float, float]] | None = None,
                      ) -> list[dict[str, object]]:
        """Separation / clearance of this tick; counts collision onsets; returns warnings.

        ``silent`` are vehicles no longer heard from, at their last reported positions: they
        are still bodies to keep clear of (their obstacles are inflated for planning, so they
        are not scored as obstacles here).
        """
        warnings: list[dict[str, object]] = []
        colliding: set[tuple[str, ...]] = set()
        silent = silent or {}
        all_ids = (*sysids, *silent)
        if silent:
            positions = np.vstack([positions, np.array(list(silent.values()), float)])
        n = len(all_ids)
        n_active = len(sysids)
        self.min_separation_m = None
        if n >= 2 and n_active >= 1:
            d = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=2)
            iu = np.triu_indices(n, 1)
            keep = iu[0] < n_active                 # silent-silent pairs are not ours to score
            iu = (iu[0][keep], iu[1][keep])
            sysids = all_ids
            if len(iu[0]):
                self.min_separation_m = float(d[iu].min())
            for i, j in zip(*iu, strict=True):
                if d[i, j] < 2.0 * self.separation_limit_m:
                    warnings.append({"kind": "separation", "ids": [sysids[i], sysids[j]],
                                     "distance_m": float(d[i, j])})
                if d[i, j] < self.separation_limit_m:
                    colliding.add(("pair", str(sysids[i]), str(sysids[j])))
        self.min_clearance_m = None
        best = math.inf
        positions = positions[:n_active]
        for obs in obstacles:
            inside_z = (positions[:, 2] >= obs.z_min) & (positions[:, 2] <= obs.z_max)
            if not inside_z.any():
                continue
            c = np.asarray(clearance(obs, positions), float)
            for i in np.flatnonzero(inside_z):
                best = min(best, float(c[i]))
                if c[i] < 2.0 * self.clearance_limit_m:
                    warnings.append({"kind": "clearance", "ids": [sysids[i]],
                                     "distance_m": float(c[i]), "obstacle": obs.id})
                if c[i] < self.clearance_limit_m:
                    colliding.add(("obstacle", str(sysids[i]), obs.id))
        if math.isfinite(best):
            self.min_clearance_m = best
        for attr, value in (("worst_separation_m", self.min_separation_m),
                            ("worst_clearance_m", self.min_clearance_m)):
            old = getattr(self, attr)
            if value is not None and (old is None or value < old):
                setattr(self, attr, value)
        onsets = colliding - self._colliding
        self.collisions += len(onsets)
        self.new_collisions = [
            f"vehicles {a} and {b} closer than {self.separation_limit_m:.2f} m" if kind == "pair"
            else f"vehicle {a} within {self.clearance_limit_m:.2f} m of obstacle {b}"
            for kind, a, b in sorted(onsets)]
        self._colliding = colliding
        return warnings
