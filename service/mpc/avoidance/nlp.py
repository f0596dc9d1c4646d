"""Shared CasADi/IPOPT machinery of the two NLP methods (explicit, log-barrier).

(penalty-linear, the third method of Eq. 8-10, is a QP: l is linearised at the warm start, see
penalty_linear.py.) A subclass supplies its obstacle and pair terms (Eq. 8 as constraint rows,
Eq. 10 as cost terms), which of them enter a tick, and any check of the returned plan.

The NLP is built ONCE per structure (obstacle slots per drone, prism edge count, z-bounds, the
reserved pair set) with every tick-varying quantity as a parameter or a bound: the tracking
gradient q, the obstacle geometry per slot, activation weights, the dynamics right-hand side, the
jerk bounds against u_prev and the trust-region box. Per tick only ``solver(x0=, p=, lbg=, ubg=,
lbx=, ubx=, lam_*0=)`` runs (SX, expanded). Variables are the sparse layout of layout.py.

Obstacle distance (any slot, smooth): with terms t = [circle: ||p_xy - c(t)|| - R,
prism faces: n_e^T p_xy - b_e(t), top: z_min - p_z, bottom: p_z - z_max] (unused terms disabled
far below zero), the signed distance used is
    sd = LSE_beta(t) - log(m) / beta,   LSE_beta(t) = log(sum exp(beta t)) / beta,
m = number of live terms. LSE >= max and LSE <= max + log(m)/beta, so sd <= max(t), and max(t) is
itself a lower bound of the true (3D) distance to the convex solid: sd never overstates the
clearance (conservative by at most log(m)/beta = 0.07 m for a square prism at beta = 20 / m), and
for an infinite cylinder sd is the exact Eq. 11 distance.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..config import AvoidanceParams
from ..obstacles import Cylinder, Obstacle, Prism
from ..problem import MethodOutput, Problem, Tick
from ..separation import pair_separation
from .base import AvoidanceMethod
from .selection import grow_slots, reserved_pairs, slot_assignment, warm_up_pairs

BETA = 20.0
OFF = -1e3  # value of a disabled distance term
FAR = 1e3   # distance of a parked (unused) obstacle slot
EPS = 1e-9


#: Share of the time left at the IPOPT call that IPOPT may use; the rest is kept for the
#: polyhedral QP plan should IPOPT run out with an unusable iterate.
NLP_SHARE = 0.7
#: Least time (s) left for that QP to be worth starting.
MIN_QP_S = 0.005
#: IPOPT is started only when its share of the time left holds its initialisation and this many
#: iterations, each sized by its tail: the longest of the last ITERATION_WINDOW initialisations
#: and iterations, timed between the iteration callback's calls (forest log-barrier: iterations
#: of 25-130 ms of CPU where the median said 25, the slow ones an inertia correction's repeated
#: factorisations, none interruptible; the window spans a few solves), each shrunk by
#: ITERATION_DECAY for every tick that skipped IPOPT for want of time (so that a slow spell
#: that has passed ages out).
ITERATION_HEADROOM = 1.0
ITERATION_WINDOW = 24
ITERATION_DECAY = 0.8
#: A cut-short iterate is used if it keeps R_drone + this fraction of the margin (the
#: controller's own check of truncated plans, controller.TRUNCATED_MARGIN_FRACTION).
TRUNCATED_MARGIN_FRACTION = 0.5
#: Edges per prism slot and obstacle slots per drone reserved before flight: every slot and face
#: is evaluated at every IPOPT iteration, so fewer than the QP's (selection.WARM_UP_SLOTS); a
#: tick that needs more flies the QP's plan.
WARM_UP_EDGES = 4
NLP_WARM_UP_SLOTS = 2
#: IPOPT return statuses of a solve stopped by the time budget (last iterate returned). The
#: iteration cap (MPCConfig.max_iter) stays a failure: a cap is a choice, not the clock.
CUT_SHORT = ("User_Requested_Stop", "Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")


class _Deadline(ca.Callback):
    """IPOPT's per-iteration callback: asks it to stop once ``deadline`` (perf_counter s) has
    passed, so that one solve never runs past its budget (the options of a built nlpsol are
    fixed; this is how a per-call limit reaches IPOPT)."""

    def __init__(self, nx: int, ng: int) -> None:
        ca.Callback.__init__(self)
        self.nx, self.ng = nx, ng
        self.deadline = math.inf
        #: perf_counter at each call (IPOPT calls it after its initialisation and after every
        #: iteration), and the expected wall time of one iteration: the stop is asked for when
        #: the next iteration would end past ``deadline``, since none can be interrupted.
        self.stamps: list[float] = []
        self.next_iteration_s = 0.0
        self.construct("mpc_deadline", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: Sequence[ca.DM]) -> list[float]:
        now = time.perf_counter()
        self.stamps.append(now)
        return [1.0 if now + self.next_iteration_s > self.deadline else 0.0]


#: (obstacle combos, pairs, weight per combo, weight per pair, lbx, ubx) of one tick.
Selection = tuple[
    list[tuple[int, int]], tuple[tuple[int, int], ...], dict[tuple[int, int], float],
    dict[tuple[int, int], float], np.ndarray, np.ndarray,
]


@dataclass(frozen=True)
class Structure:
    slots: int
    edges: int
    bounded: bool
    pairs: tuple[tuple[int, int], ...]


class SlotParams:
    """Named parameters of one obstacle slot (as do-mpc names its parameters): the base
    quantities of the module docstring's distance, then (nx, ny, b) per prism face."""

    BASE = ("cx", "cy", "radius", "vx", "vy", "z_min", "z_max", "shift", "weight")
    EDGE = ("nx", "ny", "b")

    def __init__(self, edges: int) -> None:
        self.edges = edges
        self.size = len(self.BASE) + len(self.EDGE) * edges
        self._base = {name: m for m, name in enumerate(self.BASE)}

    def __getitem__(self, name: str) -> int:
        """Index of a base parameter."""
        return self._base[name]

    def edge(self, e: int, name: str) -> int:
        """Index of parameter ``name`` (nx, ny, b) of face ``e``."""
        return len(self.BASE) + len(self.EDGE) * e + self.EDGE.index(name)

    def faces(self, name: str) -> slice:
        """Indices of parameter ``name`` of every face."""
        return slice(self.edge(0, name), None, len(self.EDGE))


def ipopt_options(max_iter: int, hessian: str = "exact") -> dict[str, str | int | float | bool]:
    """IPOPT's options; ``hessian``: "exact" or "limited-memory" (MPCConfig.nlp_hessian)."""
    return {
        "expand": True,
        "print_time": False,
        "error_on_fail": False,
        # The log barrier is undefined inside obstacles by design; IPOPT backtracks on NaN.
        "show_eval_warnings": False,
        "calc_lam_p": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": 1e-4,
        "ipopt.acceptable_tol": 1e-3,
        "ipopt.acceptable_iter": 3,
        "ipopt.constr_viol_tol": 1e-5,
        "ipopt.max_iter": int(max_iter),
        "ipopt.mu_strategy": "adaptive",
        # Warm start from the shifted plan and the previous tick's multipliers; a small mu_init
        # keeps IPOPT from pushing a near-optimal guess back into the interior.
        "ipopt.warm_start_init_point": "yes",
        "ipopt.warm_start_bound_push": 1e-6,
        "ipopt.warm_start_mult_bound_push": 1e-6,
        "ipopt.mu_init": 1e-4,
        "ipopt.hessian_approximation": hessian,
        "ipopt.hessian_constant": "no",
        "ipopt.linear_solver": "mumps",
        # The KKT systems here are well scaled (unit dynamics rows, O(1) weights); MUMPS's own
        # row/column scaling and permuting cost more than they return: same iterations, about
        # 15-25 % less time per solve (measured on case2 with N = 4 and N = 16).
        "ipopt.mumps_scaling": 0,
        "ipopt.mumps_permuting_scaling": 0,
        # An iteration whose KKT system has the wrong inertia refactors it with a growing
        # Hessian perturbation until it has the right one, and no stop interrupts that: by 8x
        # steps from 1e-4 (IPOPT's defaults) reaching 100 took 8 factorisations and 300 ms on forest
        # log-barrier (one iteration is ~25 ms). Starting at 1 (IPOPT: 1e-4) in 100x steps
        # reaches it in 3 (forest log-barrier CPU p99 per tick 90-100 -> 65 ms); the larger
        # first perturbation only shortens those iterations' steps.
        "ipopt.perturb_inc_fact": 100.0,
        "ipopt.first_hessian_perturbation": 1.0,
    }


class NLPAvoidance(AvoidanceMethod):
    """Base of the NLP methods: subclasses choose the terms and which combinations are active."""

    #: True: the terms are constraint rows term >= 0 (Eq. 8); False: they are added to the cost.
    rows: bool = True
    #: IPOPT's Hessian unless MPCConfig.nlp_hessian says otherwise.
    hessian: str = "exact"

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        self._structure: Structure | None = None
        self._pair_i = np.zeros(0, dtype=np.intp)     # the structure's pairs, as index arrays
        self._pair_j = np.zeros(0, dtype=np.intp)
        self._solver: ca.Function | None = None
        self._duals: tuple[np.ndarray, np.ndarray] | None = None
        lay = problem.layout
        self._lin = sp.vstack([lay.dynamics, lay.jerk], format="csc")
        self._stop: _Deadline | None = None
        #: Set by prepare(): in flight a structure that does not fit flies the QP plan instead
        #: of a rebuild (an IPOPT build takes 0.1-1 s).
        self._prepared = False
        self._qp: AvoidanceMethod | None = None
        #: Wall times (s) of the recent IPOPT initialisations (call to first callback) and
        #: iterations (between callbacks).
        self._inits_s: deque[float] = deque(maxlen=ITERATION_WINDOW)
        self._iterations_s: deque[float] = deque(maxlen=ITERATION_WINDOW)

    def _hessian(self) -> str:
        chosen = self.problem.config.nlp_hessian
        return self.hessian if chosen == "method" else chosen

    def iteration_s(self) -> float:
        """Expected wall time (s) of one IPOPT iteration: the longest of the recent ones (0
        before the first), shrunk while IPOPT is skipped for want of time."""
        return max(self._iterations_s, default=0.0)

    def init_s(self) -> float:
        """Expected wall time (s) of IPOPT's initialisation, likewise."""
        return max(self._inits_s, default=0.0)

    def _record(self, started: float) -> None:
        """Time the call that started at ``started`` from its callback stamps."""
        assert self._stop is not None
        stamps = self._stop.stamps
        if stamps:
            self._inits_s.append(stamps[0] - started)
            self._iterations_s.extend(np.diff(stamps).tolist())

    def _age_timings(self) -> None:
        self._inits_s = deque((ITERATION_DECAY * v for v in self._inits_s),
                              maxlen=ITERATION_WINDOW)
        self._iterations_s = deque((ITERATION_DECAY * v for v in self._iterations_s),
                                   maxlen=ITERATION_WINDOW)

    def build_count(self) -> int:
        return self.builds + (self._qp.build_count() if self._qp is not None else 0)

    def _fallback_qp(self) -> AvoidanceMethod:
        if self._qp is None:
            from .polyhedral import PolyhedralAvoidance

            self._qp = PolyhedralAvoidance(self.problem)
        return self._qp

    def prepare(self, tick: Tick, obstacle_slots: int) -> float:
        t0 = time.perf_counter()
        old = self._structure or Structure(0, 0, False, ())
        sensed_edges = max((len(o.vertices) for o in tick.obstacles if isinstance(o, Prism)),
                           default=0)
        pairs = tuple(sorted(set(warm_up_pairs(self.problem, tick)) | set(old.pairs)))
        slots = min(obstacle_slots, NLP_WARM_UP_SLOTS)
        self._build(Structure(grow_slots(old.slots, slots),
                              max(old.edges, sensed_edges, WARM_UP_EDGES) if slots else 0,
                              old.bounded or any(_bounded(o) for o in tick.obstacles), pairs))
        self._fallback_qp().prepare(tick, obstacle_slots)
        self._prepared = True
        return time.perf_counter() - t0

    def reset(self) -> None:
        self._duals = None
        if self._qp is not None:
            self._qp.reset()

    def forget_duals(self) -> None:
        self._duals = None
        if self._qp is not None:
            self._qp.forget_duals()

    # ----------------------------------------------------------- subclass API
    def select(self, tick: Tick) -> Selection:
        """Which obstacles / pairs enter this tick, their weights and the variable bounds."""
        raise NotImplementedError

    def prepare_guess(self, tick: Tick, u0: np.ndarray, combos: list[tuple[int, int]],
                      pairs: tuple[tuple[int, int], ...]) -> np.ndarray | None:
        """Initial guess of the inputs (flat); the warm start unless a method must repair it;
        None when the method has no usable one (the QP's plan is flown instead)."""
        return u0

    def obstacle_term(self, sd: ca.SX, weight: ca.SX, ap: AvoidanceParams) -> ca.SX:
        """The obstacle rows / cost terms of smooth distance ``sd`` with slot weight ``weight``."""
        raise NotImplementedError

    def pair_term(self, dist2: ca.SX, weight: ca.SX, ap: AvoidanceParams,
                  separation: ca.SX) -> ca.SX:
        """The pair rows / cost terms of squared centre distance ``dist2``; ``separation`` is
        the centre distance the pair must keep this tick (a parameter: 2 R_drone + margin,
        grown by the pair's position uncertainty, service.mpc.separation)."""
        raise NotImplementedError

    def check_plan(self, z: np.ndarray, tick: Tick, combos: list[tuple[int, int]],
                   pairs: tuple[tuple[int, int], ...], status: str) -> tuple[bool, str]:
        """A converged solution's own check (ok, status); the default accepts it."""
        return True, status

    # ------------------------------------------------------------------ build
    def _build(self, st: Structure) -> float:
        t0 = time.perf_counter()
        prob = self.problem
        lay = prob.layout
        n, k = lay.n, lay.k
        ap = prob.config.avoidance_params
        dt = prob.config.dt
        w = ca.SX.sym("z", lay.nz)
        q = ca.SX.sym("q", lay.nz)
        slot = SlotParams(st.edges)
        npar = slot.size
        op = ca.SX.sym("obs", n * st.slots * npar)
        pp = ca.SX.sym("pair", len(st.pairs))
        ps = ca.SX.sym("separation", len(st.pairs))
        f = 0.5 * ca.dot(w, ca.mtimes(_dm(prob.cost.hessian), w)) + ca.dot(q, w)
        pos_idx = lay.pos_idx()
        g = [ca.mtimes(_dm(self._lin), w)]
        obstacle_g, pair_g = [], []
        # Built vectorised, one SX column per quantity over all rows: obstacle rows ordered
        # (drone i, slot, step s), pair rows (pair m, step s); each row is the scalar formula of
        # the module docstring.
        if st.slots:
            ii, sl, ss = (a.ravel() for a in np.meshgrid(
                np.arange(n), np.arange(st.slots), np.arange(1, k + 1), indexing="ij"))
            base = (ii * st.slots + sl) * npar

            def par(m: int) -> ca.SX:
                return _take(op, base + m)

            cx, cy, rad, vx, vy, zmin, zmax, shift, weight = (par(slot[name])
                                                              for name in SlotParams.BASE)
            t = ca.DM(ss * dt)
            px, py, pz = (_take(w, pos_idx[ss, ii, a]) for a in range(3))
            dx, dy = px - cx - vx * t, py - cy - vy * t
            terms = [ca.sqrt(dx * dx + dy * dy + EPS) - rad]
            for e in range(st.edges):
                nx, ny, b = (par(slot.edge(e, name)) for name in SlotParams.EDGE)
                terms.append(nx * px + ny * py - b - (nx * vx + ny * vy) * t)
            if st.bounded:
                terms += [zmin - pz, pz - zmax]
            sd = terms[0] if len(terms) == 1 else _soft_max(terms) - shift
            expr = self.obstacle_term(sd, weight, ap)
            if self.rows:
                obstacle_g.append(expr)
            else:
                f = _add_terms(f, expr)
        if st.pairs:
            mm, ss = (a.ravel() for a in np.meshgrid(np.arange(len(st.pairs)), np.arange(1, k + 1),
                                                     indexing="ij"))
            pi = np.array([p[0] for p in st.pairs])[mm]
            pj = np.array([p[1] for p in st.pairs])[mm]
            d = [_take(w, pos_idx[ss, pj, a]) - _take(w, pos_idx[ss, pi, a])
                 for a in range(3)]
            dist2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            expr = self.pair_term(dist2, _take(pp, mm), ap, _take(ps, mm))
            if self.rows:
                pair_g.append(expr)
            else:
                f = _add_terms(f, expr)
        g_all = ca.vertcat(*g, *obstacle_g, *pair_g)
        nlp = {"x": w, "p": ca.vertcat(q, op, pp, ps), "f": f, "g": g_all}
        self.builds += 1
        self._stop = _Deadline(lay.nz, int(g_all.numel()))
        self._solver = ca.nlpsol(f"mpc_{self.name.replace('-', '_')}", "ipopt", nlp,
                                 {**ipopt_options(prob.config.max_iter,
                                                  self._hessian()),
                                  "iteration_callback": self._stop})
        self._structure = st
        self._pair_i = np.array([p[0] for p in st.pairs], dtype=np.intp)
        self._pair_j = np.array([p[1] for p in st.pairs], dtype=np.intp)
        self._slot = slot
        self._duals = None
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ solve
    def solve(self, tick: Tick) -> MethodOutput:
        prob = self.problem
        lay = prob.layout
        n = lay.n
        combos, pairs, wc, wp, lbx, ubx = self.select(tick)
        counts = np.bincount([i for i, _ in combos], minlength=n)
        need = int(counts.max()) if combos else 0
        in_reach = [tick.obstacles[o] for _, o in combos]
        edges = max((len(ob.vertices) for ob in in_reach if isinstance(ob, Prism)), default=0)
        bounded = any(_bounded(tick.obstacles[o]) for _, o in combos)
        st = self._structure
        build = 0.0
        misfit = (st is None or need > st.slots or edges > st.edges
                  or (bounded and not st.bounded) or not set(pairs) <= set(st.pairs))
        if misfit and self._prepared:
            # Sized at warm-up and still too small: no rebuild on the control path.
            out = self._fallback_qp().solve(tick)
            out.status = (f"{out.status} (polyhedral QP plan: the {self.name} problem sized at "
                          "warm-up has no room for this tick's obstacles / pairs)")
            return out
        if misfit:
            old = st or Structure(0, 0, False, ())
            # Reserve generously so that rebuilds (an IPOPT rebuild costs ticks) stay rare: the
            # pair set only grows, at least one obstacle slot once any obstacle is in reach, and the
            # faces / z-bounds of every sensed obstacle, not only of those in reach now.
            # Unused slots, faces and pairs are parked or disabled (no effect on the optimum).
            reserve = reserved_pairs(tick, pairs, self.reserve_pairs(tick), old.pairs)
            sensed_edges = max((len(o.vertices) for o in tick.obstacles
                                if isinstance(o, Prism)), default=0)
            st = Structure(grow_slots(old.slots, max(need, int(bool(tick.obstacle_pairs)))),
                           max(old.edges, edges, sensed_edges),
                           old.bounded or bounded or any(_bounded(o) for o in tick.obstacles),
                           reserve)
            build = self._build(st)
        assert self._solver is not None and self._structure is not None
        st = self._structure
        obs_par = self._obstacle_params(tick, combos, wc, st)
        pair_index = {p: m for m, p in enumerate(st.pairs)}
        pair_par = np.zeros(len(st.pairs))
        for p, weight in wp.items():
            pair_par[pair_index[p]] = weight
        pair_sep = pair_separation(prob.config.avoidance_params, tick.pair_grow,
                                   self._pair_i, self._pair_j)
        lbg, ubg = self._constraint_bounds(tick, combos, pairs, st)
        guess = self.prepare_guess(tick, tick.guess_u.ravel(), combos, pairs)
        if guess is None:
            # IPOPT would stop at once on it (Invalid_Number_Detected): the QP plan instead, in
            # the time there is.
            out = self._fallback_qp().solve(tick)
            out.status = (f"{out.status} (polyhedral QP plan: no initial guess inside the "
                          f"{self.name} domain)")
            out.build_time_s += build
            return out
        u0 = guess
        z0 = lay.pack(u0, prob.plan_states(tick.x0, u0.reshape(lay.c, n, 3)))
        args: dict[str, np.ndarray] = dict(
            x0=z0, p=np.concatenate([tick.q, obs_par, pair_par, pair_sep]), lbg=lbg, ubg=ubg,
            lbx=lbx, ubx=ubx,
        )
        if self._duals is not None and tick.warm_from_solution:
            args["lam_x0"], args["lam_g0"] = self._duals
        # The budget is for solving: a construction (none in flight after warm_up) extends it.
        deadline = tick.deadline + build
        assert self._stop is not None
        now = time.perf_counter()
        if deadline - now < MIN_QP_S:
            # The guess (a repair QP included) used the budget: IPOPT's first iteration alone
            # would outlast it. Its iterate would be the guess: that, checked by the controller.
            return MethodOutput(
                u_blocks=u0.reshape(lay.c, n, 3), ok=True,
                status=f"ipopt: not started, no time ({1e3 * max(deadline - now, 0.0):.1f} ms "
                       "left of the budget); the initial guess is its iterate", iterations=0,
                build_time_s=build, n_obstacle_terms=len(combos), n_pair_terms=len(pairs),
                truncated=True)
        iteration_s = self.iteration_s()
        expected_s = self.init_s() + ITERATION_HEADROOM * iteration_s
        if math.isfinite(deadline) and NLP_SHARE * (deadline - now) < expected_s \
                and deadline - now >= MIN_QP_S:
            # IPOPT checks its stop only between iterations: one that does not fit in its share
            # would run past the deadline (case2 log-barrier: 40-60 ms for a single iteration
            # on a loaded machine, budget 50 ms). The QP plan in the time there is instead.
            self._age_timings()
            out = self._fallback_qp().solve(tick)
            out.status = (f"{out.status} (polyhedral QP plan: IPOPT not started, "
                          f"{1e3 * (deadline - now):.1f} ms left and its start and an iteration "
                          f"take {1e3 * expected_s:.1f} ms)")
            out.build_time_s += build
            return out
        self._stop.deadline = now + NLP_SHARE * (deadline - now) if math.isfinite(deadline) \
            else math.inf
        self._stop.stamps = []
        self._stop.next_iteration_s = iteration_s
        started = time.perf_counter()
        sol: dict[str, ca.DM] = self._solver(**args)
        self._record(started)
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        truncated = status in CUT_SHORT
        ok = bool(stats.get("success", False)) or status in (
            "Solve_Succeeded", "Solved_To_Acceptable_Level")
        z = np.asarray(sol["x"]).ravel()
        if np.all(np.isfinite(z)):
            self._duals = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
        else:
            ok = truncated = False
            self._duals = None
        iterations = int(stats.get("iter_count", 0))
        if truncated:
            x = prob.plan_states(tick.x0, z[: lay.nu].reshape(lay.c, n, 3))
            slack = (1.0 - TRUNCATED_MARGIN_FRACTION) * prob.config.avoidance_params.margin
            # Stopped before its first iteration, IPOPT's iterate is only the initial guess: the
            # QP's plan is a fresh one where there is the time for it.
            if iterations > 0 and min_l(prob, tick, x, combos, pairs) >= -slack:
                ok = True
                status = f"{status}, cut short after {iterations} iterations"
            elif iterations > 0 and deadline - time.perf_counter() < MIN_QP_S:
                # One IPOPT iteration can outlast the share it was given: then no QP either, the
                # controller's fallback flies.
                ok = False
                status = (f"{status} after {iterations} iterations, iterate unusable and no time "
                          "left for the QP plan")
            else:
                # Out of time with an iterate too close to something: the QP's plan, in what
                # is left of the budget.
                out = self._fallback_qp().solve(tick)
                what = "with an unusable iterate" if iterations else "before its first one"
                out.status = (f"{out.status} (polyhedral QP plan: IPOPT {status} after "
                              f"{iterations} iterations {what})")
                out.iterations += iterations
                out.build_time_s += build
                return out
        elif ok:
            ok, status = self.check_plan(z, tick, combos, pairs, status)
        return MethodOutput(
            u_blocks=z[: lay.nu].reshape(lay.c, n, 3), ok=ok, status=f"ipopt: {status}",
            iterations=iterations, build_time_s=build,
            n_obstacle_terms=len(combos), n_pair_terms=len(pairs), truncated=truncated,
        )

    def reserve_pairs(self, tick: Tick) -> tuple[tuple[int, int], ...]:
        return ()

    def _constraint_bounds(self, tick: Tick, combos: list[tuple[int, int]],
                           pairs: tuple[tuple[int, int], ...],
                           st: Structure) -> tuple[np.ndarray, np.ndarray]:
        lay = self.problem.layout
        k = lay.k
        rhs = lay.dynamics_rhs(tick.x0)
        jl, jh = lay.jerk_bounds(tick.u_prev, self.problem.config.limits)
        lbg = [rhs, jl]
        ubg = [rhs, jh]
        if self.rows:
            obs_lb = np.full((lay.n, st.slots, k), -np.inf)
            for members in slot_assignment(combos, lay.n).values():
                for i, sl in members:
                    obs_lb[i, sl] = 0.0
            active = set(pairs)
            pair_lb = np.array([[0.0 if p in active else -np.inf] * k for p in st.pairs])
            lbg += [obs_lb.ravel(), pair_lb.ravel()]
            ubg += [np.full(obs_lb.size, np.inf), np.full(pair_lb.size, np.inf)]
        return np.concatenate(lbg), np.concatenate(ubg)

    def _obstacle_params(self, tick: Tick, combos: list[tuple[int, int]],
                         weights: dict[tuple[int, int], float], st: Structure) -> np.ndarray:
        n = self.problem.layout.n
        slot = self._slot
        par = np.zeros((n, st.slots, slot.size))
        # Parked slots: a small cylinder far away, weight 0, every other term disabled.
        par[:, :, slot["cx"]] = tick.x0[:, None, 0] + FAR
        par[:, :, slot["cy"]] = tick.x0[:, None, 1]
        par[:, :, slot["radius"]] = 1.0
        par[:, :, slot["z_min"]] = -FAR
        par[:, :, slot["z_max"]] = FAR
        par[:, :, slot.faces("b")] = -OFF
        for o, members in slot_assignment(combos, n).items():
            obstacle = tick.obstacles[o]
            row = _slot_row(obstacle, st, slot)
            for i, sl in members:
                par[i, sl] = row
                par[i, sl, slot["weight"]] = weights.get((i, o), 1.0)
        return par.ravel()


def _bounded(o: Obstacle) -> bool:
    return not (math.isinf(o.z_min) and math.isinf(o.z_max))


def _slot_row(o: Obstacle, st: Structure, slot: SlotParams) -> np.ndarray:
    row = np.zeros(slot.size)
    row[slot.faces("b")] = -OFF  # disabled faces: n = 0, b = 1e3 -> term = -1e3
    live = 1
    if isinstance(o, Cylinder):
        cx, cy, radius = o.center[0], o.center[1], o.radius
    else:
        centroid = np.mean(np.array(o.vertices), axis=0)
        cx, cy, radius = centroid[0], centroid[1], FAR  # circle term disabled (sd - 1e3)
        normals, offsets = o.edges()
        for e, (nv, b) in enumerate(zip(normals, offsets, strict=True)):
            row[[slot.edge(e, "nx"), slot.edge(e, "ny"), slot.edge(e, "b")]] = [nv[0], nv[1], b]
        live = len(offsets)
    row[[slot["cx"], slot["cy"], slot["radius"]]] = [cx, cy, radius]
    row[[slot["vx"], slot["vy"]]] = o.velocity
    row[slot["z_min"]] = o.z_min if math.isfinite(o.z_min) else -FAR
    row[slot["z_max"]] = o.z_max if math.isfinite(o.z_max) else FAR
    if st.bounded and _bounded(o):
        live += int(math.isfinite(o.z_min)) + int(math.isfinite(o.z_max))
    row[slot["shift"]] = math.log(live) / BETA
    return row


def _take(v: ca.SX, idx: np.ndarray) -> ca.SX:
    """Column of the elements ``idx`` of ``v`` (also for a 1 x 1 ``v``, whose indexing would
    otherwise return a row)."""
    return ca.vec(v[[int(i) for i in idx]])


def _add_terms(f: ca.SX, terms: ca.SX) -> ca.SX:
    """f + terms[0] + terms[1] + ... in row order (the summation order of a scalar loop)."""
    for r in range(terms.numel()):
        f = f + terms[r]
    return f


def _soft_max(terms: list[ca.SX]) -> ca.SX:
    """log-sum-exp with the max shifted out (exact and overflow-free)."""
    top = terms[0]
    for t in terms[1:]:
        top = ca.fmax(top, t)
    total = ca.SX(0.0)
    for t in terms:
        total = total + ca.exp(BETA * (t - top))
    return top + ca.log(total) / BETA


def smooth_distance(o: Obstacle, points: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The NLP's signed distance sd (module docstring) in numpy, for points (P, 3) at times (P,)."""
    shift = np.outer(times, o.velocity)
    pxy = points[:, :2] - shift
    if isinstance(o, Cylinder):
        terms = [np.linalg.norm(pxy - np.array(o.center), axis=1) - o.radius]
    else:
        normals, offsets = o.edges()
        terms = list((pxy @ normals.T - offsets[None]).T)
    if _bounded(o):
        if math.isfinite(o.z_min):
            terms.append(o.z_min - points[:, 2])
        if math.isfinite(o.z_max):
            terms.append(points[:, 2] - o.z_max)
    t = np.array(terms)
    if len(t) == 1:
        return np.asarray(t[0])
    top = np.max(t, axis=0)
    lse = top + np.log(np.sum(np.exp(BETA * (t - top)), axis=0)) / BETA
    return np.asarray(lse - math.log(len(t)) / BETA)


def _dm(matrix: sp.spmatrix) -> ca.DM:
    csc = sp.csc_matrix(matrix)
    csc.sort_indices()
    sparsity = ca.Sparsity(csc.shape[0], csc.shape[1], csc.indptr.tolist(), csc.indices.tolist())
    return ca.DM(sparsity, csc.data.tolist())


def min_l(problem: Problem, tick: Tick, x: np.ndarray, combos: list[tuple[int, int]],
           pairs: tuple[tuple[int, int], ...]) -> float:
    """Smallest barrier argument l (clearance - R_drone - margin) of the plan over the terms."""
    ap = problem.config.avoidance_params
    k = problem.layout.k
    times = problem.config.dt * np.arange(1, k + 1)
    lmin = math.inf
    for i, o in combos:
        cl = smooth_distance(tick.obstacles[o], x[1:, i, :3], times)
        lmin = min(lmin, float(np.min(cl)) - ap.r_drone - ap.margin)
    for i, j in pairs:
        d = np.linalg.norm(x[1:, i, :3] - x[1:, j, :3], axis=-1)
        need = float(pair_separation(ap, tick.pair_grow, np.array([i]), np.array([j]))[0])
        lmin = min(lmin, float(np.min(d)) - need)
    return lmin
