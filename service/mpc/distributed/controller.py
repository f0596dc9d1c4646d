"""The distributed formation MPC: one small QP per vehicle, coordinated by shared predictions.

Per tick (same call as :class:`~service.mpc.controller.FormationMPC`):

1. every vehicle's *shared prediction* is its last plan shifted one step and re-propagated from
   the current state with its own model (zero input on the first tick); every vehicle sees the
   same predictions;
2. neighbours are the pairs closer than :func:`.corridor.neighbour_radius` now (k-d tree), the
   obstacles in reach per vehicle follow :func:`service.mpc.reach.reachable_obstacles`;
3. each vehicle's tracking target is its own slot of the formation (Eq. 6, virtual reference)
   or, for consensus (Eq. 7), the mean of the targets its graph neighbours' predictions imply,
   x_j - D_ij, with the terminal weight on its own slot as in the centralized Eq. 7;
4. the engine solves the vehicles' QPs (:mod:`.agent`) - independent of each other within a
   tick, which is what lets them run in parallel - and the plans are stacked into one
   :class:`~service.mpc.result.MPCResult`.

A vehicle whose solve fails brakes inside its own corridor while the others fly their solved
plans: the result then has ``success`` False and names the vehicles in ``braked``; its plan is
still the one to fly (every vehicle's row is either solved or its braking fallback).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..config import MPCConfig
from ..controller import (
    checked_rotations,
    plan_clearance,
    sensed_obstacles,
    shifted_plan,
    solve_inputs,
)
from ..errors import ConfigError
from ..formation import (
    FormationSpec,
    desired_states,
    relative_targets,
    rotations_along,
    same_fleet,
)
from ..model import double_integrator, validate_model
from ..obstacles import Obstacle
from ..reach import reachable_obstacles
from ..result import MPCResult
from .agent import Agent, AgentPlan, AgentTick
from .corridor import (
    cell_rows,
    neighbour_pairs,
    neighbour_radius,
    pair_rows_binding,
    pair_rows_reachable,
    reach_box,
    required_separation,
)
from .engine import AgentFactory, Engine, make_engine

__all__ = ["AgentBuilder", "DistributedMPC"]

Model = tuple[np.ndarray, np.ndarray]
#: A neighbour pair keeps last tick's separating normals while the fresh ones are this close.
KEEP_PAIR_DEG = 8.0
_NO_PAIRS: tuple[np.ndarray, np.ndarray] = (np.zeros(0, dtype=np.int64), np.zeros((0, 1, 3)))
#: fault(vehicle, tick) -> True makes that vehicle's primary solve fail (drills and tests).
FaultHook = Callable[[int, int], bool]


@dataclass(frozen=True, eq=False)
class AgentBuilder:
    """Picklable recipe for vehicle i's agent, so that a worker process can build its own."""

    config: MPCConfig
    a: np.ndarray  # (N, 6, 6)
    b: np.ndarray  # (N, 6, 3)
    stage_scale: np.ndarray  # (N,)

    def __call__(self, i: int) -> Agent:
        return Agent(self.config, self.a[i], self.b[i], float(self.stage_scale[i]))


class DistributedMPC:
    """Distributed formation MPC for N vehicles with FormationMPC's interface.

    ``model`` is one per-vehicle (A, B) for all, or a sequence of N of them (a mixed fleet).
    ``engine`` is where the vehicle problems run: a name registered in ``ENGINES`` or a callable
    ``(agent factory, n) -> Engine`` (how engines living outside the pure core plug in, see
    engine.py); ``fault`` is an optional failure-injection hook. ``thin_rows`` leaves out the
    neighbour rows that cannot bind in the vehicle's reachable box or shape no buffered Voronoi
    cell (corridor.pair_rows_binding, corridor.cell_rows: the same feasible set, fewer rows);
    False sends every neighbour within reach (the reference; each agent still leaves out the
    rows that cannot bind).
    """

    def __init__(self, config: MPCConfig, formation: FormationSpec, *,
                 model: Model | Sequence[Model] | None = None,
                 engine: str | Callable[[AgentFactory, int], Engine] = "local",
                 fault: FaultHook | None = None, thin_rows: bool = True) -> None:
        if not isinstance(config, MPCConfig):
            raise ConfigError(f"config must be an MPCConfig, got {type(config).__name__}")
        if not isinstance(formation, FormationSpec):
            raise ConfigError(f"formation must be a FormationSpec, got {type(formation).__name__}")
        if config.avoidance != "polyhedral":
            raise ConfigError(
                f"the distributed controller implements the polyhedral avoidance method only, "
                f"got MPCConfig.avoidance = {config.avoidance!r}"
            )
        self.config = config
        self.formation = formation
        n = formation.n
        self._a, self._b = _models(model, n, config.dt)
        assert formation.edges is not None
        self._edges = np.array(formation.edges, dtype=np.intp).reshape(-1, 2)
        degree = np.bincount(self._edges.ravel(), minlength=n).astype(float)
        self._consensus = config.formation == "consensus"
        # Consensus: vehicle i's stage term sums over its deg_i edges; a vehicle without edges
        # tracks its own slot instead.
        scale = np.where(degree > 0, 2.0 * degree, 1.0) if self._consensus else np.ones(n)
        self._degree = degree
        builder = AgentBuilder(config, self._a, self._b, scale)
        self._built_config = config  # what the agents were built with (set_config changes limits)
        if isinstance(engine, str):
            self.engine: Engine = make_engine(engine, builder, n)
            self.engine_name = engine
        else:
            self.engine = engine(builder, n)
            self.engine_name = str(getattr(self.engine, "name", type(self.engine).__name__))
        self.separation = required_separation(config)
        # Every vehicle's reachable box (corridor.reach_box): free response phi x0 (N, K, 3, 6)
        # and radii for a_max = 1 (N, K, 3), computed once per distinct model.
        keys = [self._a[i].tobytes() + self._b[i].tobytes() for i in range(n)]
        boxes: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        for i, key in enumerate(keys):
            if key not in boxes:
                boxes[key] = reach_box(self._a[i], self._b[i], config.horizon)
        self._reach_phi = np.stack([boxes[key][0] for key in keys])
        self._reach_rho = np.stack([boxes[key][1] for key in keys])
        self._fault = fault
        self._thin = thin_rows
        self._ticks = 0
        self._previous: MPCResult | None = None
        self._hold: np.ndarray | None = None
        #: Last tick's pair normals (P, K, 3), lower -> higher index, by pair code i N + j
        #: (sorted codes, _pair_normals).
        self._pair_n = _NO_PAIRS

    @property
    def n(self) -> int:
        return self.formation.n

    def reset(self) -> None:
        """Forget the plans, the held heading and every vehicle's solver state."""
        self._previous = None
        self._hold = None
        self._ticks = 0
        self._pair_n = _NO_PAIRS
        self.engine.reset()

    def close(self) -> None:
        """Release the engine's resources (worker processes); the controller is done."""
        self.engine.close()

    def forget_warm_start(self) -> None:
        """Forget the plans, the held heading and the duals but keep every built problem (and
        the engine's workers): for a controller taken up again after another one flew."""
        self._previous = None
        self._hold = None
        self._pair_n = _NO_PAIRS
        self.engine.forget_duals()

    def set_formation(self, formation: FormationSpec) -> None:
        """Fly other offsets of the same fleet (a join stage, take-off -> mission) without a
        rebuild: the offsets only enter the per-tick targets. Needs the same drone count and
        consensus graph (else ConfigError: the degrees weight the built problems)."""
        self.formation = same_fleet(self.formation, formation)

    def set_config(self, config: MPCConfig) -> None:
        """Fly another phase's limits (the join's or the landing's speed limit, a solve budget)
        on the same built problems and workers: the Eq. 5 limits enter only the bounds l / u
        and the required separation, both sent per tick. Any other difference (horizon, dt,
        weights, avoidance) changes the problems: ConfigError, build a new controller."""
        if not isinstance(config, MPCConfig):
            raise ConfigError(f"config must be an MPCConfig, got {type(config).__name__}")
        base = self._built_config
        if dataclasses.replace(config, limits=base.limits,
                               time_budget_s=base.time_budget_s) != base:
            raise ConfigError(
                "set_config takes other limits or solve budget only; this configuration differs "
                "in the problem itself (horizon, dt, weights, avoidance): build a new controller"
            )
        self.config = config
        self.separation = required_separation(config)

    @property
    def builds(self) -> int | None:
        """OSQP setups of the vehicles' problems so far (None for an engine whose agents live
        elsewhere): none should happen in flight after warm_up."""
        agents = getattr(self.engine, "agents", None)
        return None if agents is None else sum(int(a.builds) for a in agents)

    def warm_up(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
                ref_vel: np.ndarray, obstacles: Sequence[Obstacle] = ()) -> MPCResult:
        """Build every vehicle's QP with one solve, then forget its plans and duals."""
        result = self.solve(x0, u_prev, ref_pos, ref_vel, obstacles)
        self._previous = None
        self._hold = None
        self._ticks = 0
        self._pair_n = _NO_PAIRS
        self.engine.forget_duals()
        return result

    # ------------------------------------------------------------------ solve
    def solve(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
              ref_vel: np.ndarray, obstacles: Sequence[Obstacle] = (),
              warm: MPCResult | None = None, *,
              rotations: np.ndarray | None = None) -> MPCResult:
        """Plan K steps for every vehicle; see the module docstring. Raises ConfigError for
        malformed arrays. A vehicle starting within R_drone of an obstacle is not refused (as
        the centralized controller must): its QP leans on slack, fails and it brakes alone.
        ``rotations`` (K + 1, 3, 3): the formation's heading per step, as for FormationMPC."""
        t_start = time.perf_counter()
        cfg = self.config
        n, k = self.n, cfg.horizon
        x0, u_prev, ref_pos, ref_vel, obstacles = solve_inputs(
            n, k, x0, u_prev, ref_pos, ref_vel, obstacles)
        u_prev = np.clip(u_prev, -cfg.limits.a_max, cfg.limits.a_max)
        rots = rotations_along(ref_vel, self._hold) if rotations is None \
            else checked_rotations(rotations, k)
        xd = desired_states(self.formation, ref_pos, ref_vel, rotations=rots)
        guess_u, guess_x = self._predict(x0, warm)
        targets = self._targets(xd, ref_vel, rots, guess_x)
        self._hold = rots[min(1, k)]
        cl0, seen, known = sensed_obstacles(x0, obstacles, cfg)
        reach = reachable_obstacles(x0, known, cfg, clearances=cl0[:, seen])
        per_vehicle: list[list[Obstacle]] = [[] for _ in range(n)]
        keys: list[list[int]] = [[] for _ in range(n)]
        for i, o in reach:
            per_vehicle[i].append(known[o])
            keys[i].append(seen[o])  # its index in ``obstacles``: stable from tick to tick
        radius_pairs = pairs = neighbour_pairs(x0[:, :3], neighbour_radius(cfg))
        rows = None
        if self._thin and len(pairs):
            box = self._reach(x0)
            pairs, rows = self._needed_rows(guess_x, pairs, box)
        normals = self._pair_normals(x0, guess_x, pairs)
        if rows is not None and len(pairs):
            # The exact test with the normals flown (either end's rows may be needed: both
            # ends get the pair, each with its own steps).
            rows &= self._binding(guess_x, pairs, normals, box)
            sent = np.flatnonzero(rows.any(axis=(1, 2)))
            pairs, normals, rows = pairs[sent], normals[sent], rows[sent]
        # Both ends of every pair, by vehicle and then by pair (each vehicle's neighbours in
        # pair order), with the pair's normal from that end: +n for the lower index, -n else.
        n_p = len(pairs)
        owner = np.concatenate([pairs[:, 0], pairs[:, 1]])
        other = np.concatenate([pairs[:, 1], pairs[:, 0]])
        via = np.concatenate([np.arange(n_p), np.arange(n_p)])
        order = np.lexsort((via, owner))
        owner, other, via = owner[order], other[order], via[order]
        sign = np.where(order < n_p, 1.0, -1.0)
        starts = np.searchsorted(owner, np.arange(n + 1)).tolist()
        nbr_x = guess_x[:, other, :3].transpose(1, 0, 2)  # (2 P, K + 1, 3)
        nbr_n = normals[via] * sign[:, None, None]
        nbr_rows = None if rows is None else np.concatenate(
            [rows[:, :, 0], rows[:, :, 1]])[order]  # (2 P, K)
        nbr_list = other.tolist()
        # Limits travel only when a phase flies other ones than the agents were built with.
        limits = None if cfg.limits == self._built_config.limits else cfg.limits
        ticks = [
            AgentTick(
                index=i, x0=x0[i], u_prev=u_prev[i], xd=targets[:, i], guess_u=guess_u[:, i],
                guess_x=guess_x[:, i], separation=self.separation,
                neighbours=tuple(nbr_list[starts[i]: starts[i + 1]]),
                neighbour_x=nbr_x[starts[i]: starts[i + 1]],
                obstacles=tuple(per_vehicle[i]), obstacle_keys=tuple(keys[i]),
                inject_failure=bool(self._fault is not None and self._fault(i, self._ticks)),
                neighbour_rows=None if nbr_rows is None else nbr_rows[starts[i]: starts[i + 1]],
                limits=limits,
                neighbour_n=nbr_n[starts[i]: starts[i + 1]],
            )
            for i in range(n)
        ]
        plans = self.engine.solve(ticks)
        self._ticks += 1
        result = self._assemble(plans, radius_pairs, n_p, reach, known, t_start)
        self._previous = result
        return result

    # ---------------------------------------------------------------- helpers
    def _reach(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's reachable box at steps 1..K (corridor.reach_box): centres and
        per-axis radii (K, N, 3), for this tick's a_max."""
        centre = np.einsum("nkaj,nj->kna", self._reach_phi, x0)
        return centre, self.config.limits.a_max * self._reach_rho.swapaxes(0, 1)

    def _needed_rows(self, guess_x: np.ndarray, pairs: np.ndarray,
                     box: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The pairs (of ``pairs``) that may need a row, and where (P, K, 2: step, lower /
        higher end): rows that can bind somewhere in the vehicle's reachable box for any
        normal the pair may fly (corridor.pair_rows_reachable) and shape a buffered Voronoi
        cell there (corridor.cell_rows, triangulating only the steps that need it). Leaving
        out the others changes no vehicle's feasible set (docs/distributed.md)."""
        pos = guess_x[1:, :, :3]
        centre, radius = box
        wanted = pair_rows_reachable(pos, centre, radius, pairs, self.separation, KEEP_PAIR_DEG)
        rows = wanted & cell_rows(pos, pairs, wanted)
        sent = np.flatnonzero(rows.any(axis=1))
        return pairs[sent], np.repeat(rows[sent][..., None], 2, axis=2)

    def _binding(self, guess_x: np.ndarray, pairs: np.ndarray, normals: np.ndarray,
                 box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(P, K, 2): the pairs' rows with their normals that can bind in the reachable box
        of their end (corridor.pair_rows_binding); ``box``: :meth:`_reach`'s."""
        centre, radius = box
        return pair_rows_binding(normals, guess_x[1:, :, :3], centre, radius, pairs,
                                 self.separation)

    def _pair_normals(self, x0: np.ndarray, guess_x: np.ndarray,
                      pairs: np.ndarray) -> np.ndarray:
        """Unit normals (P, K, 3) from the lower index of each pair toward the higher one at
        steps 1..K, between the shared predictions (corridor.pair_halfspaces' rule, the current
        positions where they coincide, else +x), except that a pair keeps last tick's normals
        while every fresh one is within KEEP_PAIR_DEG of them: its rows' coefficients stay as
        they were, so that OSQP need not refactor. Any unit normal both ends share separates
        them (docs/distributed.md), so this costs no safety; the margin it costs the warm
        start is 1 - cos(KEEP_PAIR_DEG) of the distance."""
        k = self.config.horizon
        if not len(pairs):
            self._pair_n = _NO_PAIRS
            return np.zeros((0, k, 3))
        a, b = pairs[:, 0], pairs[:, 1]
        d = (guess_x[1:, b, :3] - guess_x[1:, a, :3]).swapaxes(0, 1)  # (P, K, 3)
        norm = np.linalg.norm(d, axis=-1)
        bad = norm < 1e-9
        if np.any(bad):
            fb = np.broadcast_to((x0[b, :3] - x0[a, :3])[:, None], d.shape)
            d = np.where(bad[..., None], fb, d)
            norm = np.linalg.norm(d, axis=-1)
            still = norm < 1e-9
            d[still] = (1.0, 0.0, 0.0)
            norm[still] = 1.0
        fresh: np.ndarray = d / norm[..., None]
        cos_keep = math.cos(math.radians(KEEP_PAIR_DEG))
        codes = a.astype(np.int64) * self.n + b
        prev_codes, prev_n = self._pair_n
        if prev_codes.size:
            at = np.minimum(np.searchsorted(prev_codes, codes), prev_codes.size - 1)
            found = np.flatnonzero(prev_codes[at] == codes)
            if found.size:
                old = prev_n[at[found]]
                close = np.all(np.einsum("pka,pka->pk", old, fresh[found]) >= cos_keep, axis=1)
                fresh[found[close]] = old[close]
        order = np.argsort(codes)
        self._pair_n = (codes[order], fresh[order])
        return fresh

    def _predict(self, x0: np.ndarray, warm: MPCResult | None) -> tuple[np.ndarray, np.ndarray]:
        """Shared predictions: the last plan shifted one step (its last input held) and
        re-propagated from x0, zero input without a usable plan. Returns the shifted input
        blocks (C, N, 3), every vehicle's warm start, and the states (K + 1, N, 6)."""
        n, k, c = self.n, self.config.horizon, self.config.control_horizon
        shifted = shifted_plan(warm if warm is not None else self._previous, k, n)
        u = np.zeros((k, n, 3)) if shifted is None else shifted
        x = np.empty((k + 1, n, 6))
        x[0] = x0
        for s in range(k):
            x[s + 1] = (np.einsum("nij,nj->ni", self._a, x[s])
                        + np.einsum("nij,nj->ni", self._b, u[s]))
        return u[:c].copy(), x

    def _targets(self, xd: np.ndarray, ref_vel: np.ndarray, rots: np.ndarray,
                 predicted: np.ndarray) -> np.ndarray:
        """Tracking targets (K + 1, N, 6): Eq. 6 slots, or Eq. 7's neighbour-implied ones
        (terminal row: the own slot, as the centralized Eq. 7 anchors it)."""
        if not self._consensus or not len(self._edges):
            return xd
        drel = relative_targets(self.formation, ref_vel, rotations=rots)  # (K + 1, E, 3)
        d6 = np.zeros((*drel.shape[:2], 6))
        d6[..., :3] = drel
        a, b = self._edges[:, 0], self._edges[:, 1]
        total = np.zeros_like(xd)
        # D_ab = x_b^d - x_a^d: a aims at x_b - D_ab, b at x_a + D_ab.
        per_vehicle = total.swapaxes(0, 1)       # a view (N, K + 1, 6): add.at writes into total
        np.add.at(per_vehicle, a, (predicted[:, b] - d6).swapaxes(0, 1))
        np.add.at(per_vehicle, b, (predicted[:, a] + d6).swapaxes(0, 1))
        out = xd.copy()
        has = self._degree > 0
        out[:-1, has] = total[:-1, has] / self._degree[has][None, :, None]
        return out

    def _assemble(self, plans: list[AgentPlan], pairs: np.ndarray, pair_terms: int,
                  reach: tuple[tuple[int, int], ...], known: tuple[Obstacle, ...],
                  t_start: float) -> MPCResult:
        cfg = self.config
        n, k = self.n, cfg.horizon
        u = np.empty((k, n, 3))
        x = np.empty((k + 1, n, 6))
        for p in sorted(plans, key=lambda p: p.index):
            u[:, p.index] = p.u
            x[:, p.index] = p.x
        by_index = {p.index: p for p in plans}
        braked = tuple(sorted(p.index for p in plans if p.braked))
        min_cl, min_sep = plan_clearance(x, reach, known, pairs[:, 0], pairs[:, 1], cfg)
        status = f"distributed ({self.engine_name}): {n - len(braked)}/{n} vehicles solved"
        if braked:
            detail = "; ".join(f"vehicle {i}: {by_index[i].status}" for i in braked)
            status = f"{status}; braked: {detail}"
        agent_times = np.array([by_index[i].solve_time_s for i in range(n)])
        slacks = [p.slack for p in plans if math.isfinite(p.slack)]
        return MPCResult(
            success=not braked, status=status, method="polyhedral (distributed)", u=u, x=x,
            cost=float(sum(p.cost for p in plans)), solve_time_s=time.perf_counter() - t_start,
            build_time_s=float(sum(p.build_time_s for p in plans)),
            iterations=max((p.iterations for p in plans), default=0),
            n_obstacle_terms=sum(p.n_obstacle_terms for p in plans), n_pair_terms=pair_terms,
            slack=max(slacks, default=0.0), min_clearance_m=min_cl, min_separation_m=min_sep,
            dt=cfg.dt, agent_solve_times_s=agent_times, braked=braked,
        )


def _models(model: Model | Sequence[Model] | None, n: int,
            dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Stacked per-vehicle (A (N, 6, 6), B (N, 6, 3))."""
    if model is None:
        pairs: list[Model] = [double_integrator(dt)] * n
    elif isinstance(model, tuple) and len(model) == 2 and np.ndim(model[0]) == 2:
        pairs = [validate_model(*model)] * n
    else:
        pairs = [validate_model(*m) for m in model]
        if len(pairs) != n:
            raise ConfigError(f"model must give one (A, B) per vehicle: {n}, got {len(pairs)}")
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
