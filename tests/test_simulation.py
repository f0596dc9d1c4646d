"""Plant integration and the closed loop's fallbacks (shifted plan, then braking, never NaN)."""

import dataclasses
import math

import numpy as np
import pytest

from service.mpc import FormationMPC, MPCResult
from service.scenario import load_scenario
from service.simulation import Plant, PlantConfig, simulate


def test_plant_integrates_the_double_integrator_exactly() -> None:
    x0 = np.array([[1.0, 2.0, -10.0, 0.5, -0.5, 0.0], [0.0, 0.0, -5.0, 0.0, 0.0, 1.0]])
    u = np.array([[0.3, -0.2, 0.1], [-1.0, 0.0, 0.5]])
    for substeps in (1, 7):
        plant = Plant(PlantConfig(substeps=substeps), x0, dt=0.1)
        for _ in range(20):
            plant.step(u)
        t = 2.0
        np.testing.assert_allclose(plant.x[:, :3], x0[:, :3] + x0[:, 3:] * t + 0.5 * u * t * t,
                                   atol=1e-12)
        np.testing.assert_allclose(plant.x[:, 3:], x0[:, 3:] + u * t, atol=1e-12)
        traj = plant.trajectory()
        assert traj.t.shape == (20 * substeps + 1,) and traj.a.shape == (20 * substeps, 2, 3)
        assert traj.t[-1] == pytest.approx(2.0)


def test_actuator_lag_is_first_order() -> None:
    tau, dt = 0.2, 0.1
    plant = Plant(PlantConfig(actuator_tau=tau, substeps=10), np.zeros((1, 6)), dt=dt)
    plant.step(np.array([[1.0, 0.0, 0.0]]))
    assert plant.accel[0, 0] == pytest.approx(1.0 - np.exp(-dt / tau), rel=1e-12)
    for _ in range(30):
        plant.step(np.array([[1.0, 0.0, 0.0]]))
    assert plant.accel[0, 0] == pytest.approx(1.0, abs=1e-6)
    # The lag makes the drone lag behind an ideal one.
    ideal = 0.5 * 3.1**2
    assert plant.x[0, 0] < ideal - 0.1


def test_measurement_noise_is_seeded_and_leaves_the_truth_alone() -> None:
    cfg = PlantConfig(position_noise=0.05, velocity_noise=0.02)
    x0 = np.zeros((200, 6))
    a, b = Plant(cfg, x0, 0.1, seed=3), Plant(cfg, x0, 0.1, seed=3)
    ma, mb = a.measure(), b.measure()
    np.testing.assert_array_equal(ma, mb)
    np.testing.assert_array_equal(a.x, x0)
    assert np.std(ma[:, :3]) == pytest.approx(0.05, rel=0.15)
    assert np.std(ma[:, 3:]) == pytest.approx(0.02, rel=0.15)
    assert not np.array_equal(Plant(cfg, x0, 0.1, seed=4).measure(), ma)


def test_plant_rejects_bad_input() -> None:
    plant = Plant(PlantConfig(), np.zeros((2, 6)), 0.1)
    with pytest.raises(ValueError, match="finite"):
        plant.step(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="substeps"):
        PlantConfig(substeps=0)


class FailingMPC:
    """A real FormationMPC whose result is replaced by a failure (NaN plan) on chosen ticks."""

    def __init__(self, scenario, fail_ticks) -> None:
        self.inner = FormationMPC(scenario.mpc, scenario.formation)
        self.fail_ticks = set(fail_ticks)
        self.tick = 0
        self.results: list[MPCResult] = []

    def reset(self) -> None:
        self.inner.reset()
        self.tick = 0

    def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None) -> MPCResult:
        result = self.inner.solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm=warm)
        if self.tick in self.fail_ticks:
            result = dataclasses.replace(result, success=False, status="injected failure",
                                         u=np.full_like(result.u, np.nan))
        self.results.append(result)
        self.tick += 1
        return result


@pytest.fixture(scope="module")
def short_case2():
    return load_scenario("case2", duration_s=4.0)


def test_failed_solves_fly_the_shifted_plan(short_case2) -> None:
    ctrl = FailingMPC(short_case2, range(10, 14))
    result = simulate(short_case2, controller=ctrl)
    assert result.fallbacks[10:14] == ("shifted",) * 4
    assert set(result.fallbacks[:10] + result.fallbacks[14:]) == {"none"}
    assert result.metrics["solver_failures"] == 4
    assert result.metrics["fallbacks_shifted"] == 4 and result.metrics["fallbacks_braking"] == 0
    # Tick 10 + s applies step s + 1 of the plan solved at tick 9.
    last_good = ctrl.results[9]
    for s in range(4):
        np.testing.assert_allclose(result.inputs[10 + s], last_good.u[1 + s], atol=1e-12)
    assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.inputs))


def test_persistent_failure_brakes_after_the_plan_is_exhausted(short_case2) -> None:
    c = short_case2.mpc.control_horizon
    ctrl = FailingMPC(short_case2, range(5, 10_000))
    result = simulate(short_case2, controller=ctrl)
    assert result.fallbacks[5:5 + c] == ("shifted",) * c
    assert set(result.fallbacks[5 + c:]) == {"braking"}
    assert result.metrics["solver_failures"] == len(result.fallbacks) - 5
    assert result.metrics["fallbacks_braking"] == len(result.fallbacks) - 5 - c
    assert np.all(np.isfinite(result.inputs)) and np.all(np.isfinite(result.states))
    a_max = short_case2.mpc.limits.a_max
    assert np.max(np.abs(result.inputs)) <= a_max + 1e-9
    # Braking slows the fleet: speeds fall monotonically once braking has begun.
    speed = np.linalg.norm(result.states[5 + c + 1:, :, 3:], axis=-1).max(axis=1)
    assert np.all(np.diff(speed) <= 1e-9) and speed[-1] < speed[0]


def test_failure_without_any_plan_brakes_at_once(short_case2) -> None:
    moving = dataclasses.replace(short_case2, initial_states=short_case2.initial_states.copy())
    moving.initial_states[:, 3] = 1.0  # flying north at 1 m/s
    result = simulate(moving, controller=FailingMPC(moving, range(10_000)))
    assert set(result.fallbacks) == {"braking"}
    np.testing.assert_allclose(result.states[-1, :, 3:], 0.0, atol=1e-9)


def test_closed_loop_result_shapes_and_sensing() -> None:
    # No wall-clock budget: on a loaded machine a budgeted tick can be cut short, and this test
    # is about shapes and sensing, not speed.
    short_case2 = load_scenario("case2", duration_s=4.0, time_budget_s=float("inf"))
    result = simulate(short_case2)
    t = len(result.times) - 1
    n, k = short_case2.n_drones, short_case2.mpc.horizon
    assert t == 40 and result.states.shape == (t + 1, n, 6) and result.inputs.shape == (t, n, 3)
    assert result.plans.shape == (t, k + 1, n, 6) and result.desired.shape == (t + 1, n, 3)
    np.testing.assert_allclose(result.plans[:, 0], result.states[:-1], atol=1e-9)
    assert result.metrics["ticks"] == t and result.metrics["solver_failures"] == 0


def test_a_refused_solve_is_a_failure_not_a_crash(short_case2) -> None:
    from service.mpc import Cylinder

    x0 = short_case2.initial_states
    trap = Cylinder(id="trap", center=(float(x0[0, 0]), float(x0[0, 1])), radius=0.5)
    scenario = dataclasses.replace(short_case2, obstacles=(trap,), duration_s=1.0)
    result = simulate(scenario)
    assert result.metrics["solver_failures"] == 10
    assert set(result.fallbacks) == {"braking"}
    assert all(s.startswith("refused") for s in result.statuses)
    assert result.metrics["collisions"] >= 1 and not result.metrics["completed"]


def test_plant_flies_the_stub_response_models() -> None:
    # PX4: open loop against 1 /s drag, a constant 1 m/s² settles at 1 m/s (not 10 m/s after 10 s).
    x0 = np.zeros((1, 6))
    px4 = Plant(PlantConfig(response="preset=px4,drift=0,noise=0"), x0, dt=0.1)
    ideal = Plant(PlantConfig(response="lag"), x0, dt=0.1)
    for _ in range(100):
        px4.step(np.array([[1.0, 0.0, 0.0]]))
        ideal.step(np.array([[1.0, 0.0, 0.0]]))
    assert px4.x[0, 3] == pytest.approx(1.0, abs=0.01)
    assert ideal.x[0, 3] == pytest.approx(10.0, abs=1e-9)
    # ArduCopter: keeps its velocity at zero command; the trajectory joins its states exactly.
    ardu = Plant(PlantConfig(response="ardupilot"), x0, dt=0.1)
    for k in range(60):
        ardu.step(np.array([[1.0 if k < 10 else 0.0, 0.0, 0.0]]))
    assert ardu.x[0, 3] == pytest.approx(1.0, rel=0.1)
    traj = ardu.trajectory()
    # The last piece, p + v h + a h^2 / 2 over its length h, ends on the recorded last state.
    h = traj.t[-1] - traj.t[-2]
    p, v, a = traj.x[-2, 0, :3], traj.x[-2, 0, 3:], traj.a[-1, 0]
    assert p + v * h + 0.5 * a * h * h == pytest.approx(traj.x[-1, 0, :3], abs=1e-9)


@pytest.mark.parametrize("bad", ["betaflight", "gain=abc", 3])
def test_plant_response_is_validated_naming_the_field(bad: object) -> None:
    with pytest.raises(ValueError, match=r"PlantConfig\.response"):
        PlantConfig(response=bad)  # type: ignore[arg-type]


class BuildCounting(FormationMPC):
    """FormationMPC remembering how many solver builds warm_up left behind."""

    after_warm_up: int | None = None

    def warm_up(self, *args, **kwargs):
        result = super().warm_up(*args, **kwargs)
        self.after_warm_up = self.builds
        return result


@pytest.mark.parametrize(("case", "method"), [("case2", "polyhedral"),
                                              ("case2", "penalty-linear"),
                                              ("case2", "log-barrier"),
                                              ("crossing", "polyhedral")])
def test_no_solver_is_built_in_flight_after_warm_up(case, method) -> None:
    scenario = load_scenario(case, avoidance=method)
    if case == "crossing":
        scenario = dataclasses.replace(scenario, duration_s=15.0)  # the squares have met by then
    ctrl = BuildCounting(scenario.mpc, scenario.formation)
    simulate(scenario, controller=ctrl)
    assert ctrl.after_warm_up is not None and ctrl.after_warm_up >= 1
    assert ctrl.builds == ctrl.after_warm_up


@pytest.mark.slow
def test_penalty_linear_crosses_without_collision() -> None:
    """With the half-space backstop the penalty method keeps every pair 2 R_drone apart on
    crossing (the penalty alone collided 4 times there before this change)."""
    scenario = load_scenario("crossing", avoidance="penalty-linear", time_budget_s=math.inf)
    m = simulate(scenario).metrics
    assert m["collisions"] == 0, m
    assert m["min_separation_m"] >= 2 * scenario.mpc.avoidance_params.r_drone, m
