"""A vehicle's QP of the distributed MPC (service.mpc.distributed.agent) solved in its own frame:
its plan does not depend on where the fleet frame's origin is.

Live swarm64 took off from a 315 m line of stubs with the fleet frame at vehicle 1's home. OSQP
meets a row only to eps_rel of the problem's largest row value, which in the fleet frame is the
vehicle's distance from the origin; every vehicle more than ~120 m out "leaned" on 1-1.8 cm of
corridor slack on rows it cleared by metres, counted as failed and braked (the take-off timed
out). These ticks are that take-off's, at the live distances.
"""

import dataclasses
from typing import Any

import numpy as np
import pytest

from service.mpc import Cylinder, MPCConfig
from service.mpc.avoidance.polyhedral import FAR_BOUND, SLACK_TOL
from service.mpc.config import Limits
from service.mpc.distributed import DistributedMPC, agent
from service.mpc.formation import FormationSpec
from service.mpc.model import double_integrator

CFG = MPCConfig(horizon=20, control_horizon=10,
                limits=Limits(a_max=3.0, v_max=3.0, jerk_max=30.0))


def _climb(east: float, n: int = 6, seed: int = 3):
    """The first tick of a vertical take-off of ``n`` vehicles on the ground 5 m apart in a
    line starting ``east`` m from the origin: measured velocities with the stubs' estimate noise
    (~0.2 m/s), the reference at their centroid starting up. Returns the solve's arguments."""
    rng = np.random.default_rng(seed)
    x0 = np.zeros((n, 6))
    x0[:, 1] = east + 5.0 * np.arange(n)
    x0[:, :3] += rng.normal(0.0, 0.02, (n, 3))
    x0[:, 3:] = rng.normal(0.0, 0.2, (n, 3))
    centroid = x0[:, :3].mean(axis=0)
    offsets = x0[:, :3] - centroid
    offsets[:, 2] = 0.0
    k = CFG.horizon
    t = CFG.dt * np.arange(k + 1)
    ref_pos = np.tile(centroid, (k + 1, 1))
    ref_pos[:, 2] = -0.5 * 0.8 * t**2   # the take-off's climb, 0.8 m/s² from rest (NED: up < 0)
    ref_vel = np.zeros((k + 1, 3))
    ref_vel[:, 2] = -0.8 * t
    return FormationSpec(offsets=offsets), x0, np.zeros((n, 3)), ref_pos, ref_vel


@pytest.mark.parametrize("east", [0.0, 150.0, 300.0])
def test_a_line_far_from_the_origin_climbs_without_leaning_on_its_corridor(east: float) -> None:
    spec, x0, u_prev, ref_pos, ref_vel = _climb(east)
    result = DistributedMPC(CFG, spec).solve(x0, u_prev, ref_pos, ref_vel)
    # Neighbours 5 m apart climbing straight up need no slack at all, wherever they stand.
    assert result.braked == ()
    assert result.success
    assert result.slack < 0.1 * SLACK_TOL
    assert np.all(result.u[0, :, 2] < -0.5)  # every vehicle starts to climb


def _near_obstacle(shift: np.ndarray):
    """Three vehicles flying past a cylinder close enough that its rows and their pair rows
    bind, the whole tick translated by ``shift`` (3,)."""
    x0 = np.array([[0.0, 0.0, -5.0, 2.0, 0.0, 0.0],
                   [0.0, 1.6, -5.0, 2.0, 0.0, 0.0],
                   [-1.4, 0.8, -5.0, 2.0, 0.0, 0.0]])
    offsets = np.array([[0.0, -0.9, 0.0], [0.0, 0.9, 0.0], [-1.4, 0.0, 0.0]])
    k = CFG.horizon
    t = CFG.dt * np.arange(k + 1)
    ref_pos = np.stack([2.0 * t, 0.8 + 0.0 * t, -5.0 + 0.0 * t], axis=1)
    ref_vel = np.tile([2.0, 0.0, 0.0], (k + 1, 1))
    x0[:, :3] += shift
    ref_pos = ref_pos + shift
    cyl = Cylinder("tree", center=(3.0 + shift[0], 0.8 + shift[1]), radius=0.6)
    return FormationSpec(offsets=offsets), x0, np.zeros((3, 3)), ref_pos, ref_vel, (cyl,)


def test_the_plan_does_not_depend_on_where_the_frame_origin_is() -> None:
    near = _near_obstacle(np.zeros(3))
    far = _near_obstacle(np.array([700.0, -900.0, 0.0]))
    a = DistributedMPC(CFG, near[0]).solve(*near[1:5], near[5])
    b = DistributedMPC(CFG, far[0]).solve(*far[1:5], far[5])
    assert a.n_obstacle_terms > 0 and a.n_pair_terms > 0
    assert a.braked == () and b.braked == ()
    assert b.slack < 0.1 * SLACK_TOL
    # The same problem: the same plan, to the solver's tolerance at the vehicles' own scale.
    np.testing.assert_allclose(b.u, a.u, atol=5e-3)
    np.testing.assert_allclose(b.x[..., :3] - far[1][None, :, :3] + near[1][None, :, :3],
                               a.x[..., :3], atol=5e-3)


@pytest.mark.parametrize("east", [0.0, 400.0])
def test_a_finite_position_box_stays_absolute_in_the_vehicles_frame(east: float) -> None:
    # An altitude ceiling 3 m up (NED z >= -3) and a fence 1 m ahead (x <= east + 1): asked to
    # climb to 10 m and fly on, the plan stops at both, in the fleet frame.
    limits = dataclasses.replace(CFG.limits, p_min=(-np.inf, -np.inf, -3.0),
                                 p_max=(east + 1.0, np.inf, np.inf))
    cfg = dataclasses.replace(CFG, limits=limits)
    x0 = np.array([[east, 50.0, -1.0, 0.0, 0.0, 0.0]])
    k = cfg.horizon
    ref_pos = np.tile([east + 6.0, 50.0, -10.0], (k + 1, 1))
    result = DistributedMPC(cfg, FormationSpec(offsets=np.zeros((1, 3)))).solve(
        x0, np.zeros((1, 3)), ref_pos, np.zeros((k + 1, 3)))
    assert result.braked == ()
    z, x = result.x[:, 0, 2], result.x[:, 0, 0]
    assert z.min() >= -3.0 - 1e-2 and z.min() < -2.5     # climbed up to the ceiling, not past
    assert x.max() <= east + 1.0 + 1e-2 and x.max() > east + 0.5


def test_a_model_that_is_not_translation_invariant_is_solved_in_the_fleet_frame() -> None:
    # A position that feeds back into the dynamics (a spring to the origin) cannot be moved:
    # the agent keeps the fleet frame for it, and its plan follows its own model.
    a, b = double_integrator(CFG.dt)
    spring = a.copy()
    spring[3, 0] = -0.05
    x0 = np.array([[2.0, 0.0, -5.0, 0.0, 0.0, 0.0]])
    k = CFG.horizon
    ctrl = DistributedMPC(CFG, FormationSpec(offsets=np.zeros((1, 3))), model=(spring, b))
    assert not ctrl.engine.agents[0].translation_invariant
    assert DistributedMPC(CFG, FormationSpec(offsets=np.zeros((1, 3)))).engine.agents[0] \
        .translation_invariant
    result = ctrl.solve(x0, np.zeros((1, 3)), np.tile([2.0, 0.0, -5.0], (k + 1, 1)),
                        np.zeros((k + 1, 3)))
    # Holding x = 2 against the spring takes a steady +0.05 x 2 / dt push on the x axis.
    assert result.braked == ()
    assert result.u[-1, 0, 0] == pytest.approx(0.05 * 2.0 / CFG.dt, rel=0.2)


def _join_at_its_limit(ctrl: DistributedMPC, ticks: int = 4) -> float:
    """Three vehicles past the cylinder asked for more than the join's 1 m/s: the fastest
    planned speed over ``ticks`` ticks."""
    _spec, x0, u_prev, ref_pos, ref_vel, obstacles = _near_obstacle(np.zeros(3))
    x0 = x0.copy()
    x0[:, 3] = 0.9
    ref_pos = ref_pos.copy()
    ref_pos[:, 0] *= 3.0
    fastest = 0.0
    for _ in range(ticks):
        res = ctrl.solve(x0, u_prev, ref_pos, ref_vel, obstacles)
        assert res.braked == (), res.status
        fastest = max(fastest, float(np.abs(res.x[1:, :, 3:]).max()))
        x0, u_prev = res.x[1], res.u[0]
    return fastest


JOIN = dataclasses.replace(CFG, limits=dataclasses.replace(CFG.limits, v_max=1.0))


def test_a_vehicles_qp_is_polished() -> None:
    """A vehicle's KKT system is small: its QPs are polished. (Where a polish is refused and
    ADMM's iterate passes v_max, it is solved on: tests/test_engines.py's join flies into that
    at its 1.6 stage.)"""
    ctrl = DistributedMPC(JOIN, _near_obstacle(np.zeros(3))[0])
    assert _join_at_its_limit(ctrl) <= 1.0 + 1e-6
    assert sum(a.polished for a in ctrl.engine.agents) > 0


def test_a_solve_admm_does_not_finish_is_finished_by_the_interior_point_method(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """ADMM stops after AGENT_ADMM_MAX_ITER iterations and PIQP solves the same QP
    (service/mpc/interior.py): with ADMM allowed one iteration, every vehicle flies the plan
    ADMM finds when it is let run to a tight tolerance. (At the agents' own tolerance, ADMM
    stops this cold first tick "solved" after 555-590 iterations, unpolished, with inputs up
    to 1 m/s^2 off that optimum.)"""
    spec, x0, u_prev, ref_pos, ref_vel, obstacles = _near_obstacle(np.zeros(3))
    base = dict(agent.AGENT_OSQP_SETTINGS)
    # Read when a QP is built, at its first solve.
    monkeypatch.setattr(agent, "AGENT_OSQP_SETTINGS",
                        {**base, "max_iter": 1_000_000, "eps_abs": 1e-9, "eps_rel": 1e-9})
    full = DistributedMPC(CFG, spec)
    ref = full.solve(x0, u_prev, ref_pos, ref_vel, obstacles)
    monkeypatch.setattr(agent, "AGENT_OSQP_SETTINGS", {**base, "max_iter": 1})
    capped = DistributedMPC(CFG, spec)
    res = capped.solve(x0, u_prev, ref_pos, ref_vel, obstacles)
    assert ref.braked == res.braked == (), res.status
    assert np.abs(res.u - ref.u).max() < 1e-4
    assert [a.interior + a.iterate_polished for a in full.engine.agents] == [0, 0, 0]
    assert [a.interior + a.iterate_polished for a in capped.engine.agents] == [1, 1, 1]


def test_a_polished_admm_iterate_is_flown_only_where_it_is_the_optimum(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Where ADMM stops short, OSQP's polish of its iterate is flown only where it passes the
    KKT test (service/mpc/optimality.py): every such plan over 20 s of forest is PIQP's
    optimum of the same QP, and some ticks are finished that way. (Over these 20 s, 47 of the
    270 polishes OSQP accepts fail the test, their inputs up to 0.28 m/s^2 off the optimum.)"""
    from service.scenario import load_scenario
    from service.simulation.closed_loop import simulate

    flown: list[float] = []
    rejected = [0]
    original = agent.Agent._polish_iterate

    def checked(self: agent.Agent, q: np.ndarray, a_mat: Any) -> np.ndarray | None:
        z = original(self, q, a_mat)
        if z is None:
            rejected[0] += 1
            return None
        ref = self._interior(q, a_mat)
        assert ref.solved
        nu = self.layout.nu
        flown.append(float(np.max(np.abs(z[:nu] - ref.x[:nu]))))
        return z

    monkeypatch.setattr(agent.Agent, "_polish_iterate", checked)
    scenario = load_scenario("forest", duration_s=20.0)
    ctrl = DistributedMPC(scenario.mpc, scenario.formation)
    simulate(scenario, controller=ctrl)
    assert len(flown) > 0 and rejected[0] > 0, (len(flown), rejected)
    assert max(flown) < 1e-3, max(flown)          # inputs, m/s^2
    assert sum(a.iterate_polished for a in ctrl.engine.agents) == len(flown)


def test_a_slot_without_a_row_is_a_never_binding_inequality_not_a_loose_row() -> None:
    """OSQP gives loose rows (no finite bound) another step size than inequalities and
    refactors its KKT system when a row changes kind: a slot a row leaves (or has not taken
    yet) keeps a finite bound no plan reaches, so rows coming and going cost no refactor (a
    third of forest's vector updates refactored, 0.6 ms a tick)."""
    spec, x0, u_prev, ref_pos, ref_vel, obstacles = _near_obstacle(np.zeros(3))
    ctrl = DistributedMPC(CFG, spec)
    ctrl.solve(x0, u_prev, ref_pos, ref_vel, obstacles)
    agents = ctrl.engine.agents
    assert sum(len(a._slot_of) for a in agents) > 0          # the obstacle and pairs took slots
    res = ctrl.solve(x0, u_prev, ref_pos, ref_vel, ())       # the obstacle's rows leave
    assert res.braked == ()
    for a in agents:
        half = a._lo[a._row_half: a._row_slack]
        assert np.all(half >= -FAR_BOUND) and np.all(np.isfinite(half))
