"""The centralized formation MPC of Eq. 5, one solve per control tick."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np

from .avoidance import get_method
from .avoidance.selection import WARM_UP_SLOTS
from .config import Limits, MPCConfig
from .cost import TrackingCost
from .errors import ConfigError, ObstacleError
from .fallback import braking_plan
from .formation import (
    FormationSpec,
    desired_states,
    relative_targets,
    rotations_along,
    same_fleet,
)
from .layout import Layout
from .model import (
    double_integrator,
    rollout,
    shift_inputs,
    translation_invariant,
    validate_model,
)
from .obstacles import Cylinder, Obstacle, Prism, clearance, translated, unbounded_cylinder
from .problem import MethodOutput, Problem, Tick
from .reach import reachable_obstacles, reachable_pairs
from .result import MPCResult
from .separation import checked_pair_grow
from .terminal import stage_weights, terminal_weight

#: A plan from a solve cut short by its time budget is used only if it keeps this fraction of
#: the margin (hard methods) and stays within this fraction above v_max: the solver did not
#: certify it, so the controller checks it.
TRUNCATED_MARGIN_FRACTION = 0.5
TRUNCATED_SPEED_TOL = 0.02
TRUNCATED_BOX_TOL_M = 0.01


class FormationMPC:
    """Formation flight MPC for N vehicles (Section II), built once, solved every tick.

    ``model`` optionally replaces Eq. 1 with another linear per-vehicle (A, B), shapes (6, 6) and
    (6, 3), state [p, v], input acceleration-like (bounds apply to it).
    """

    def __init__(self, config: MPCConfig, formation: FormationSpec, *,
                 model: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if not isinstance(config, MPCConfig):
            raise ConfigError(f"config must be an MPCConfig, got {type(config).__name__}")
        if not isinstance(formation, FormationSpec):
            raise ConfigError(f"formation must be a FormationSpec, got {type(formation).__name__}")
        self.config = config
        self.formation = formation
        a, b = double_integrator(config.dt) if model is None else validate_model(*model)
        q, r = stage_weights(config.weights)
        w = terminal_weight(a, b, config.weights)
        layout = Layout(formation.n, config.horizon, config.control_horizon, a, b, config.dt)
        assert formation.edges is not None
        cost = TrackingCost(layout, q, r, w, config.formation, formation.edges)
        self.problem = Problem(config=config, layout=layout, cost=cost, a=a, b=b)
        self.method = get_method(config.avoidance)(self.problem)
        self._previous: MPCResult | None = None
        self._hold: np.ndarray | None = None
        self._pair_cache: tuple[tuple[tuple[int, int], ...], np.ndarray] | None = None
        #: A solve may be posed in a frame centred on the fleet (see _tick).
        self._centred = translation_invariant(self.problem.a)

    @property
    def n(self) -> int:
        return self.formation.n

    def reset(self) -> None:
        """Forget the warm start, the held heading and the solver's duals."""
        self._previous = None
        self._hold = None
        self.method.reset()

    def forget_warm_start(self) -> None:
        """Forget the plan, the held heading and the duals but keep the built problem (unlike
        :meth:`reset`, which may drop the method's solver): for a controller taken up again
        after another one flew (its last plan is no longer the fleet's)."""
        self._previous = None
        self._hold = None
        self.method.forget_duals()

    def set_formation(self, formation: FormationSpec) -> None:
        """Fly another formation of the same fleet without a rebuild: the offsets only enter the
        per-tick targets, so the built problem stays valid when N and the consensus graph stay
        the same (else ConfigError). The warm start is kept (same vehicles, same dynamics)."""
        self.formation = same_fleet(self.formation, formation)

    @property
    def builds(self) -> int:
        """Solver constructions so far (warm-up included); none should happen in flight."""
        return self.method.build_count()

    def warm_up(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
                ref_vel: np.ndarray, obstacles: Sequence[Obstacle] = (), *,
                obstacle_slots: int = WARM_UP_SLOTS) -> MPCResult:
        """Build the solver structure for the worst case before the first control tick.

        Sizes the method's problem for ``obstacle_slots`` obstacles per drone and every pair of
        the fleet (selection.warm_up_pairs), runs one :meth:`solve` (same arguments, no time
        budget) and then forgets its warm-start state (the plan, the held heading and the duals)
        but keeps the built problem, so that no tick in flight pays a construction (an IPOPT
        build takes 0.1-1 s). Returns that solve's result, ``build_time_s`` set to all the
        construction time moved out of the loop.
        """
        if isinstance(obstacle_slots, bool) or not isinstance(obstacle_slots, int) \
                or obstacle_slots < 0:
            raise ConfigError(f"obstacle_slots must be an integer >= 0, got {obstacle_slots!r}")
        tick = self._tick(x0, u_prev, ref_pos, ref_vel, obstacles, None, math.inf)
        build_s = self.method.prepare(tick, obstacle_slots)
        result = self.solve(x0, u_prev, ref_pos, ref_vel, obstacles, budget_s=math.inf)
        self.forget_warm_start()
        return dataclasses.replace(result, build_time_s=build_s + result.build_time_s)

    # ------------------------------------------------------------------ solve
    def solve(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
              ref_vel: np.ndarray, obstacles: Sequence[Obstacle] = (),
              warm: MPCResult | None = None, *, budget_s: float | None = None,
              rotations: np.ndarray | None = None,
              pair_grow: np.ndarray | None = None) -> MPCResult:
        """Plan K steps from ``x0`` (N, 6) after ``u_prev`` (N, 3) toward the reference window
        ``ref_pos`` / ``ref_vel`` (K + 1, 3) around the obstacles as sensed now.

        ``budget_s`` (default ``config.solve_budget_s``) bounds the wall time of the call: the
        solvers stop at it, and a plan they had not finished is used only if it passes the
        checks of :meth:`_finish` (``truncated`` in the result), else the fallback plan is.
        ``rotations`` (K + 1, 3, 3), when given, is the formation's heading per step (a
        turn-limited one, service.heading) instead of Eq. 3's from ``ref_vel``. ``pair_grow``
        (N,) grows the separation every pair must keep by the sum of the two drones' entries
        (position uncertainty, m): a per-tick parameter of the built problem, no rebuild.

        Raises ConfigError for malformed arrays and ObstacleError when a drone starts inside (or
        within R_drone of) an obstacle; a failed solve is a result with success=False.
        """
        t_start = time.perf_counter()
        budget = self.config.solve_budget_s if budget_s is None else float(budget_s)
        if math.isnan(budget) or budget <= 0:
            raise ConfigError(f"budget_s must be > 0 (inf: no limit), got {budget_s!r}")
        tick = self._tick(x0, u_prev, ref_pos, ref_vel, obstacles, warm, t_start + budget,
                          rotations, pair_grow)
        try:
            out = self.method.solve(tick)
        except (ArithmeticError, RuntimeError, np.linalg.LinAlgError, ValueError) as exc:
            out = MethodOutput(u_blocks=np.full(tick.guess_u.shape, np.nan), ok=False,
                               status=f"solver error: {type(exc).__name__}: {exc}", iterations=0)
        result = self._finish(tick, out, t_start)
        self._previous = result
        return result

    def _tick(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
              ref_vel: np.ndarray, obstacles: Sequence[Obstacle], warm: MPCResult | None,
              deadline: float, rotations: np.ndarray | None = None,
              pair_grow: np.ndarray | None = None) -> Tick:
        """Validate one solve's inputs and assemble its Tick (advances the held heading)."""
        cfg = self.config
        n, k = self.n, cfg.horizon
        x0, u_prev, ref_pos, ref_vel, obstacles = solve_inputs(
            n, k, x0, u_prev, ref_pos, ref_vel, obstacles)
        cl0, seen, known = sensed_obstacles(x0, obstacles, cfg)
        self._check_start(x0, obstacles, cl0)
        # The solve is posed in a frame centred on the fleet. OSQP meets a row only to
        # eps_abs + eps_rel |A z| (IPOPT's tolerances are relative too), and in the fleet frame
        # |A z| grows with the fleet's distance from the frame's origin: case2 flown 400 m from
        # it failed 97 of 361 solves on avoidance slack it did not need (1 at the origin).
        # Everything positional moves with the frame (x0, the targets, the sensed obstacles, the
        # position box); the inputs do not, and the plan's states are moved back in _finish.
        origin = np.zeros(3)
        if self._centred:
            origin = np.round(x0[:, :3].mean(axis=0), 1)
        if np.any(origin):
            x0 = x0.copy()
            x0[:, :3] -= origin
            ref_pos = ref_pos - origin
            known = tuple(translated(o, -origin) for o in known)
        lim = cfg.limits
        u_prev = np.clip(u_prev, -lim.a_max, lim.a_max)

        rots = rotations_along(ref_vel, self._hold) if rotations is None \
            else checked_rotations(rotations, k)
        xd = desired_states(self.formation, ref_pos, ref_vel, rotations=rots)
        if cfg.formation == "consensus":
            drel = relative_targets(self.formation, ref_vel, rotations=rots)
        else:
            drel = np.zeros((k + 1, 0, 3))
        self._hold = rots[min(1, k)]

        grow = checked_pair_grow(pair_grow, n)
        guess_u, from_solution = self._guess(warm)
        guess_x = self.problem.plan_states(x0, guess_u)
        return Tick(
            x0=x0, u_prev=u_prev, xd=xd, drel=drel, obstacles=known,
            obstacle_pairs=reachable_obstacles(x0, known, cfg, clearances=cl0[:, seen]),
            pairs=reachable_pairs(x0, cfg, grow),
            guess_u=guess_u, guess_x=guess_x, warm_from_solution=from_solution,
            q=self.problem.cost.gradient(xd, drel), deadline=deadline, pair_grow=grow,
            origin=origin,
        )

    # ---------------------------------------------------------------- helpers
    def _check_start(self, x0: np.ndarray, obstacles: tuple[Obstacle, ...],
                     clearances: np.ndarray) -> None:
        r = self.config.avoidance_params.r_drone
        for m, o in enumerate(obstacles):
            cl = clearances[:, m]
            bad = np.nonzero(cl < r)[0]
            if len(bad):
                i = int(bad[0])
                where = "inside" if cl[i] < 0 else f"within its radius {r:.2f} m of"
                raise ObstacleError(
                    f"drone {i} starts {where} obstacle {o.id!r} (clearance {cl[i]:.2f} m)"
                )

    def _guess(self, warm: MPCResult | None) -> tuple[np.ndarray, bool]:
        """Input blocks (C, N, 3) of the shifted warm plan (or zeros); is it a solution?"""
        n, k, c = self.n, self.config.horizon, self.config.control_horizon
        source = warm if warm is not None else self._previous
        shifted = shifted_plan(source, k, n)
        if source is None or shifted is None:
            return np.zeros((c, n, 3)), False
        return shifted[:c].copy(), bool(source.success)

    def _finish(self, tick: Tick, out: MethodOutput, t_start: float) -> MPCResult:
        cfg = self.config
        prob = self.problem
        ok = bool(out.ok) and bool(np.all(np.isfinite(out.u_blocks)))
        status = out.status
        if ok:
            blocks = project_inputs(out.u_blocks, tick.u_prev, cfg.limits, cfg.dt)
            u = blocks[prob.layout.hold]
            x = prob.plan_states(tick.x0, blocks)
            ok = bool(np.all(np.isfinite(x)))
            if not ok:
                status = f"{status}; non-finite plan"
        min_cl, min_sep = math.inf, math.inf
        truncated = bool(out.truncated)
        if ok:
            min_cl, min_sep = self._plan_clearance(tick, x)
            touching = min(min_cl, min_sep) <= self.method.contact_clearance_m
            if truncated:
                ok, status = self._check_truncated(x, min(min_cl, min_sep), status,
                                                   tick.origin)
                touching = touching and ok
            if touching and self.method.hard:
                ok = False
                status = (f"{status}; plan comes within R_drone of an obstacle or drone "
                          f"(clearance {min(min_cl, min_sep):.3f} m)")
            elif touching:
                status = f"{status}; plan penetrates (clearance {min(min_cl, min_sep):.3f} m)"
        age = 0
        if ok:
            cost = prob.cost.value(x, u, tick.xd, tick.drel)
        else:
            u, x, how, age = self._fallback(tick)
            status = f"{status}; fallback: {how}"
            cost = prob.cost.value(x, u, tick.xd, tick.drel)
            if not math.isfinite(cost):
                cost = math.inf
        if np.any(tick.origin):
            x = x.copy()
            x[..., :3] += tick.origin  # back into the caller's frame
        elapsed = time.perf_counter() - t_start
        return MPCResult(
            success=bool(ok), status=status, method=self.method.name, u=u, x=x, cost=cost,
            solve_time_s=elapsed, build_time_s=out.build_time_s, iterations=int(out.iterations),
            n_obstacle_terms=int(out.n_obstacle_terms), n_pair_terms=int(out.n_pair_terms),
            slack=float(out.slack), min_clearance_m=min_cl, min_separation_m=min_sep, dt=cfg.dt,
            age=age, truncated=truncated, model=(prob.a, prob.b),
        )

    def _check_truncated(self, x: np.ndarray, clearance_m: float, status: str,
                         origin: np.ndarray) -> tuple[bool, str]:
        """Accept the plan of a solve cut short only if it keeps the speed box (within
        TRUNCATED_SPEED_TOL), the position box (within TRUNCATED_BOX_TOL_M) and, for the hard
        methods, TRUNCATED_MARGIN_FRACTION of the margin
        to every obstacle and drone in the problem."""
        cfg = self.config
        speed = float(np.max(np.abs(x[1:, :, 3:]), initial=0.0))
        if speed > cfg.limits.v_max * (1.0 + TRUNCATED_SPEED_TOL):
            return False, f"{status}; truncated plan exceeds v_max ({speed:.2f} m/s)"
        pos = x[1:, :, :3] + origin
        lo = np.array(cfg.limits.p_min) - TRUNCATED_BOX_TOL_M
        hi = np.array(cfg.limits.p_max) + TRUNCATED_BOX_TOL_M
        if np.any(pos < lo) or np.any(pos > hi):
            return False, f"{status}; truncated plan leaves the position box"
        need = TRUNCATED_MARGIN_FRACTION * cfg.avoidance_params.margin
        if self.method.hard and clearance_m < need:
            return False, (f"{status}; truncated plan too close (clearance {clearance_m:.3f} m "
                           f"< {need:.3f} m)")
        return True, f"{status}; truncated at the time budget, plan checked"

    def _fallback(self, tick: Tick) -> tuple[np.ndarray, np.ndarray, str, int]:
        """The plan a failed result carries, so that it is finite throughout and the next solve
        has a warm start: the previous plan shifted one step (re-propagated from x0) while it has
        steps left, keeps the speed box and stays clear of the known obstacles and drones; else
        braking. It is no flight policy: what is flown after a failed solve is decided once, by
        the caller (service.control.decision.decide_for, for the service and simulate alike)."""
        prev = self._previous
        k = self.config.horizon
        v_max = self.config.limits.v_max
        if prev is not None and np.all(np.isfinite(prev.u)) and prev.age + 1 < k:
            u = shift_inputs(prev.u)
            x = self._propagate_full(tick.x0, u)
            if (np.all(np.isfinite(x)) and np.max(np.abs(x[1:, :, 3:])) <= v_max + 1e-6
                    and min(self._plan_clearance(tick, x)) > 0.0):
                return u, x, "shifted previous plan", prev.age + 1
        u, x = braking_plan(tick.x0, self.config.limits, self.config.dt, k)
        x = self._propagate_full(tick.x0, u)
        if not np.all(np.isfinite(x)):
            u, x = braking_plan(tick.x0, self.config.limits, self.config.dt, k)
        return u, x, "braking", 0

    def _propagate_full(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        return rollout(self.problem.a, self.problem.b, x0, u)

    def _plan_clearance(self, tick: Tick, x: np.ndarray) -> tuple[float, float]:
        """Smallest obstacle clearance and pair separation of the plan ``x`` over steps 1..,
        both minus the drone radii. One vectorised clearance call per obstacle: a moving
        obstacle at t is the t = 0 one shifted by v t, so the points are shifted back instead."""
        ij = (self._pair_index(tick.pairs) if tick.pairs
              else np.zeros((2, 0), dtype=np.intp))
        return plan_clearance(x, tick.obstacle_pairs, tick.obstacles, ij[0], ij[1], self.config)

    def _pair_index(self, pairs: tuple[tuple[int, int], ...]) -> np.ndarray:
        """(2, P) index arrays of ``pairs``, cached while the pair set stays the same."""
        cached = self._pair_cache
        if cached is not None and cached[0] == pairs:
            return cached[1]
        ij = np.array(pairs, dtype=np.intp).T.reshape(2, -1)
        self._pair_cache = (pairs, ij)
        return ij


def project_inputs(blocks: np.ndarray, u_prev: np.ndarray, limits: Limits,
                   dt: float) -> np.ndarray:
    """Remove solver-tolerance violations: clip each block into the input box and within
    jerk_max * dt of the previous one (u_prev for the first); always feasible since u_prev is
    inside the box."""
    step = limits.jerk_max * dt
    out = np.array(blocks, dtype=float)
    prev = u_prev
    for ci in range(out.shape[0]):
        lo = np.maximum(-limits.a_max, prev - step)
        hi = np.minimum(limits.a_max, prev + step)
        out[ci] = np.clip(out[ci], lo, hi)
        prev = out[ci]
    return out


def solve_inputs(n: int, k: int, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
                 ref_vel: np.ndarray, obstacles: Sequence[Obstacle],
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[Obstacle, ...]]:
    """One solve's inputs checked (ConfigError naming the field) and as float arrays: x0 (N, 6),
    u_prev (N, 3), ref_pos / ref_vel (K + 1, 3), obstacles a tuple of Cylinder / Prism. Shared by
    the centralized and the distributed controller, which take the same inputs."""
    x0 = _array("x0", x0, (n, 6))
    u_prev = _array("u_prev", u_prev, (n, 3))
    ref_pos = _array("ref_pos", ref_pos, (k + 1, 3))
    ref_vel = _array("ref_vel", ref_vel, (k + 1, 3))
    obstacles = tuple(obstacles)
    for o in obstacles:
        if not isinstance(o, Cylinder | Prism):
            raise ConfigError(f"obstacles must be Cylinder or Prism, got {type(o).__name__}")
    return x0, u_prev, ref_pos, ref_vel, obstacles


def shifted_plan(source: MPCResult | None, k: int, n: int) -> np.ndarray | None:
    """The inputs (K, N, 3) of the plan ``source`` shifted one step, its last input held; None
    without a plan or with a non-finite one. ConfigError when its u is not (K, N, 3)."""
    if source is None:
        return None
    u = np.asarray(source.u, dtype=float)
    if u.shape != (k, n, 3):
        raise ConfigError(f"warm.u must be (K, N, 3) = ({k}, {n}, 3), got {u.shape}")
    if not np.all(np.isfinite(u)):
        return None
    return shift_inputs(u)


def plan_clearance(x: np.ndarray, obstacle_pairs: Sequence[tuple[int, int]],
                   obstacles: Sequence[Obstacle], pair_i: np.ndarray, pair_j: np.ndarray,
                   cfg: MPCConfig) -> tuple[float, float]:
    """Smallest obstacle clearance of the (drone, obstacle index) combinations and smallest
    separation of the drone pairs (pair_i[p], pair_j[p]) of the plan ``x`` (K + 1, N, 6) over
    steps 1.., both minus the drone radii (inf where there are none). One vectorised clearance
    call per obstacle: a moving obstacle at t is the t = 0 one shifted by v t, so the points are
    shifted back instead. Shared by the centralized and the distributed controller."""
    ap = cfg.avoidance_params
    min_cl = math.inf
    if obstacle_pairs:
        groups: dict[int, list[int]] = {}
        cyl_i: list[int] = []
        cyl_o: list[Cylinder] = []
        for i, o in obstacle_pairs:
            ob = obstacles[o]
            if unbounded_cylinder(ob):
                cyl_i.append(i)
                cyl_o.append(ob)
            else:
                groups.setdefault(o, []).append(i)
        steps = x.shape[0] - 1
        if cyl_i:
            # Every unbounded cylinder at once (the forests' obstacles): the horizontal
            # distance to its axis, where it is at each step, less its radius.
            t = cfg.dt * np.arange(1, steps + 1)
            pts = x[1:, cyl_i, :2] - t[:, None, None] * np.array([c.velocity for c in cyl_o])
            cl_c = (np.linalg.norm(pts - np.array([c.center for c in cyl_o]), axis=-1)
                    - np.array([c.radius for c in cyl_o]))
            min_cl = float(np.min(cl_c)) - ap.r_drone
        for oi, drones in groups.items():
            ob = obstacles[oi]
            pts = x[1:, drones, :3]
            vx, vy = ob.velocity
            if vx != 0.0 or vy != 0.0:
                t = cfg.dt * np.arange(1, steps + 1)
                pts = pts.copy()
                pts[..., 0] -= vx * t[:, None]
                pts[..., 1] -= vy * t[:, None]
            cl = float(np.min(clearance(ob, pts))) - ap.r_drone
            min_cl = min(min_cl, cl)
    min_sep = math.inf
    if len(pair_i):
        d = x[1:, pair_i, :3] - x[1:, pair_j, :3]
        min_sep = math.sqrt(float(np.min(np.einsum("spa,spa->sp", d, d)))) - 2.0 * ap.r_drone
    return min_cl, min_sep


def sensed_obstacles(x0: np.ndarray, obstacles: tuple[Obstacle, ...], cfg: MPCConfig,
                     ) -> tuple[np.ndarray, list[int], tuple[Obstacle, ...]]:
    """Clearance (N, M) of every drone now to every given obstacle (computed once for the start
    check, the sensing range and the reach test), and sensed(): the indices of the obstacles
    within sensing range of at least one drone and those obstacles."""
    cl0 = (np.stack([clearance(o, x0[:, :3]) for o in obstacles], axis=1) if obstacles
           else np.zeros((x0.shape[0], 0)))
    seen = [m for m in range(len(obstacles))
            if float(np.min(cl0[:, m])) <= cfg.avoidance_params.sensing_range]
    return cl0, seen, tuple(obstacles[m] for m in seen)


def checked_rotations(rotations: np.ndarray, k: int) -> np.ndarray:
    """A caller's heading per step (K + 1, 3, 3), checked (ConfigError naming the field)."""
    return _array("rotations", rotations, (k + 1, 3, 3))


def _array(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ConfigError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite")
    return arr
