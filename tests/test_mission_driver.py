"""service.mission.driver against a scripted fake bridge (no sockets): the lifecycle's I/O side."""

import asyncio
from dataclasses import dataclass, replace

import numpy as np
import pytest

from mavlink_bridge.clock import ManualClock
from service.config import ServiceConfig
from service.mission.driver import REJOIN_UNCERTAINTY_M, MissionDriver
from service.mission.machine import MissionConflict, MissionState
from service.mission.spec import MissionSpec, Waypoint

S = MissionState
SCALE = 50.0          # the driver's waits are simulated seconds: run them 50x faster


@dataclass(frozen=True)
class V:
    sysid: int
    autopilot: str
    position: tuple
    velocity: tuple = (0.0, 0.0, 0.0)
    armed: bool = False
    lost: bool = False
    mode: str = "LOITER"
    landed_state: str = "on_ground"
    local_offset: tuple | None = (0.0, 0.0, 0.0)
    last_position_time: float = 0.0


@dataclass(frozen=True)
class Outcome:
    ok: bool
    detail: str


class FakeBridge:
    """Refuses arming twice (estimator not ready), then obeys; takeoff/land move vehicles."""

    def __init__(self, autopilots):
        self.v = {i + 1: V(i + 1, ap, (0.0, 5.0 * i, 0.0)) for i, ap in enumerate(autopilots)}
        self.calls: list[tuple[str, tuple]] = []
        self.arm_refusals = 2
        self.refuse_mode: set[int] = set()

    async def set_offboard(self, sysid):
        return (await self.for_all("set_offboard", (sysid,)))[sysid]

    def snapshot(self):
        return dict(self.v)

    async def for_all(self, op, sysids, **kw):
        sysids = tuple(sysids)
        self.calls.append((op, sysids))
        out = {}
        for s in sysids:
            if op == "arm" and self.arm_refusals > 0:
                out[s] = Outcome(False, "Arming denied: estimator not ready")
                continue
            if op == "set_offboard" and s in self.refuse_mode:
                out[s] = Outcome(False, "DENIED (MAV_RESULT 2)")
                continue
            out[s] = Outcome(True, "accepted")
            if op == "arm":
                self.v[s] = replace(self.v[s], armed=True)
            elif op == "set_offboard":
                mode = "OFFBOARD" if self.v[s].autopilot == "px4" else "GUIDED"
                self.v[s] = replace(self.v[s], mode=mode)
            elif op == "takeoff":
                self.takeoff_alt = kw["altitude_m"]      # climbs when climb() is called
            elif op == "land":
                p = self.v[s].position
                self.v[s] = replace(self.v[s], position=(p[0], p[1], 0.0), armed=False,
                                    landed_state="on_ground")
            elif op == "disarm":
                self.v[s] = replace(self.v[s], armed=False)
        if op == "arm" and self.arm_refusals > 0:
            self.arm_refusals -= 1
        return out

    def climb(self, alt):
        """The PX4 climb (flown by the controller) and the ArduPilot takeoff, completed."""
        for s, v in self.v.items():
            self.v[s] = replace(v, position=(v.position[0], v.position[1], -alt),
                                landed_state="in_air")


class Clock:
    def __init__(self):
        self.t0 = asyncio.get_running_loop().time()

    def __call__(self):
        return (asyncio.get_running_loop().time() - self.t0) * SCALE


async def wait_for(pred, limit_s=5.0):
    for _ in range(int(limit_s / 0.01)):
        if pred():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached")


def make(autopilots=("px4", "ardupilot"), **config):
    bridge = FakeBridge(autopilots)
    events = []
    cfg = ServiceConfig(time_scale=SCALE, links=("udpin://127.0.0.1:1",), settle_timeout_s=2.0,
                        **config)
    drv = MissionDriver(bridge, cfg, lambda name: None, now=Clock(),
                        emit=lambda kind, msg, level, v: events.append((kind, msg)),
                        formation_error=lambda: 0.1, expected_vehicles=len(autopilots))
    legs = (Waypoint((0, 2.5, -4), 2.0), Waypoint((6, 2.5, -4), 2.0))
    spec = MissionSpec("waypoints", 4.0, legs)
    drv.set_mission(spec)
    drv.ticking = True                 # the test's stand-in for the control loop

    async def tick():
        while True:
            if drv.ticking:
                drv.demand(drv.now(), bridge.snapshot())
            await asyncio.sleep(0.1 / SCALE)

    drv.ticker = asyncio.get_running_loop().create_task(tick())
    return drv, bridge, events


async def test_lifecycle_mixed_fleet_with_arming_retries():
    drv, bridge, events = make()
    drv.command("start")
    assert drv.state == S.PREPARING
    # Keep-alive position setpoints go out before the mode switch.
    await wait_for(lambda: set(drv.demand(drv.now(), bridge.snapshot()).hold) == {1, 2})
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    ops = [op for op, _ in bridge.calls]
    assert ops[:4] == ["set_offboard", "arm", "arm", "arm"]        # refused twice, retried
    assert bridge.v[1].mode == "OFFBOARD" and bridge.v[2].mode == "GUIDED"
    assert ("takeoff", (2,)) in bridge.calls                       # ArduPilot: NAV_TAKEOFF
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.plan is not None and d.send == {1}                    # PX4 climbs on setpoints
    bridge.climb(4.0)
    await wait_for(lambda: drv.state == S.FLYING)
    assert drv.demand(drv.now(), bridge.snapshot()).send == {1, 2}

    drv.command("pause")
    t_pause = drv.now()
    held = drv.demand(t_pause, bridge.snapshot())
    p0 = held.plan.reference.sample(np.array([0.0]))[0][0]
    p1 = held.plan.reference.sample(np.array([5.0]))[0][0]
    np.testing.assert_allclose(p0, p1)                             # frozen while paused
    with pytest.raises(MissionConflict):
        drv.command("pause")
    drv.command("resume")
    await wait_for(lambda: drv.state == S.HOLDING, limit_s=10)
    assert drv.progress() == 1.0
    drv.command("land")
    await wait_for(lambda: drv.state == S.COMPLETED)
    assert not any(v.armed for v in bridge.v.values())
    assert [k for k, _ in events].count("mission_state") >= 6


async def test_a_takeoff_timeout_names_the_lowest_vehicles_and_an_overloaded_controller():
    # The fleet never climbs (the controller could not keep up): the failure says which
    # vehicles lag and why, not only that the altitude was not reached.
    drv, bridge, events = make(("px4", "px4"), takeoff_timeout_s=2.0)
    bridge.arm_refusals = 0
    drv.overload = lambda: "controller overloaded: 40 of the last 50 solves missed their 80 ms"
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    await wait_for(lambda: any(k == "command_failed" for k, _ in events), limit_s=10)
    failed = next(msg for k, msg in events if k == "command_failed")
    assert failed.startswith("takeoff: formation altitude 4.0 m not reached in 2.0 s")
    assert "(lowest: vehicle 1 at 0.0 m, vehicle 2 at 0.0 m)" in failed
    assert failed.endswith("; controller overloaded: 40 of the last 50 solves missed their 80 ms")


async def test_abort_holds_then_lands_and_ends_aborted():
    drv, bridge, _ = make(("px4",))
    bridge.arm_refusals = 0
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    bridge.climb(4.0)
    await wait_for(lambda: drv.state == S.FLYING)
    drv.command("abort")
    assert drv.state == S.LANDING
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.plan is not None and d.send == {1}                    # holding with the controller
    assert "land" not in [op for op, _ in bridge.calls]
    await wait_for(lambda: drv.state == S.ABORTED)
    assert ("land", (1,)) in bridge.calls


async def test_hand_over_stops_the_setpoints_and_ends_aborted():
    drv, bridge, events = make(("px4",))
    bridge.arm_refusals = 0
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    bridge.climb(4.0)
    await wait_for(lambda: drv.state == S.FLYING)
    assert drv.demand(drv.now(), bridge.snapshot()).send == {1}
    drv.hand_over("operator sent hold to the fleet")
    assert drv.state == S.ABORTED
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.plan is None and not d.send and not d.hold            # nothing more is sent
    await asyncio.sleep(0.2)
    assert "land" not in [op for op, _ in bridge.calls]            # the autopilot holds
    assert any("operator sent hold" in msg for _, msg in events)


async def test_arming_timeout_aborts_with_the_reason():
    drv, bridge, _ = make(("px4",))
    bridge.arm_refusals = 10**6
    drv.command("start")
    await wait_for(lambda: drv.state == S.ABORTED, limit_s=10)
    assert "estimator not ready" in drv.machine.message
    assert ("disarm", (1,)) in bridge.calls


def test_governor_rate_slows_with_the_formation_error_but_never_stops():
    from service.mission.pacing import GOVERNOR_FULL_M, GOVERNOR_MIN_RATE, GOVERNOR_SLOW_M
    from service.mission.pacing import governor_rate as rate

    assert rate(None) == 1.0 and rate(0.0) == 1.0 and rate(GOVERNOR_FULL_M) == 1.0
    mid = rate(0.5 * (GOVERNOR_FULL_M + GOVERNOR_SLOW_M))
    assert GOVERNOR_MIN_RATE < mid < 1.0
    assert rate(GOVERNOR_SLOW_M) == rate(50.0) == GOVERNOR_MIN_RATE > 0.0


async def test_reference_waits_for_a_lagging_fleet():
    """While flying, the reference time advances at the governor's rate: a fleet far from its
    slots (it braked, or detoured) is not left chasing a reference that ran ahead."""
    from service.mission.pacing import GOVERNOR_MIN_RATE
    from service.mission.plan import build_mission_plan

    bridge = FakeBridge(("px4", "px4"))
    clock = [0.0]
    err = [0.1]
    cfg = ServiceConfig(links=("udpin://127.0.0.1:1",))
    drv = MissionDriver(bridge, cfg, lambda name: None, now=lambda: clock[0],
                        emit=lambda *a: None, formation_error=lambda: err[0],
                        expected_vehicles=2)
    spec = MissionSpec("waypoints", 4.0, (Waypoint((0, 2.5, -4), 2.0),
                                          Waypoint((20, 2.5, -4), 2.0)))
    drv.set_mission(spec)
    positions = np.array([v.position for v in bridge.v.values()])
    plan = build_mission_plan(spec, (1, 2), positions, lambda name: None)
    drv.machine.state = S.FLYING
    drv.mission_plan = plan
    drv.set_plan(plan, 0.0)
    for s in (1, 2):
        bridge.v[s] = replace(bridge.v[s], mode="OFFBOARD", armed=True, landed_state="in_air")
        drv.supervisor.engage(s, 0.0)

    def t_ref(t):
        clock[0] = t
        return drv.demand(t, bridge.snapshot()).t_ref

    assert t_ref(0.0) == 0.0
    assert t_ref(1.0) == pytest.approx(1.0)             # in formation: full speed
    err[0] = 10.0                                       # far behind
    assert t_ref(2.0) == pytest.approx(1.0 + GOVERNOR_MIN_RATE)
    assert t_ref(3.0) == pytest.approx(1.0 + 2 * GOVERNOR_MIN_RATE)
    assert drv.reference_delay_s == pytest.approx(2 * (1 - GOVERNOR_MIN_RATE))
    err[0] = 0.2                                        # caught up
    assert t_ref(4.0) == pytest.approx(2.0 + 2 * GOVERNOR_MIN_RATE)
    assert drv.progress() == pytest.approx((2.0 + 2 * GOVERNOR_MIN_RATE) / plan.duration)
    drv.machine.state = S.PAUSED                        # not governed outside FLYING
    err[0] = 10.0
    before = drv.reference_delay_s
    drv.demand(5.0, bridge.snapshot())
    assert drv.reference_delay_s == before
    # Nobody flown by the mission (both switched to LOITER): the reference does not move.
    drv.machine.state = S.FLYING
    err[0] = 0.2
    t_before = t_ref(6.0)
    for s in (1, 2):
        bridge.v[s] = replace(bridge.v[s], mode="AUTO.LOITER")
    assert t_ref(7.0) == pytest.approx(t_before)
    assert t_ref(9.0) == pytest.approx(t_before)
    assert drv.demand(9.0, bridge.snapshot()).controlled == frozenset()


async def test_a_vehicle_whose_mode_cannot_be_set_is_left_out_not_the_mission():
    """Issue 8: a foreign vehicle included at start refused its mode and the whole mission was
    aborted, with disarm sent to airborne vehicles."""
    drv, bridge, events = make(("px4", "px4", "px4"))
    bridge.arm_refusals = 0
    bridge.refuse_mode = {3}
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    assert drv.sysids == (1, 2)
    assert "mode switch refused" in drv.supervisor.excluded[3]
    assert ("vehicle_excluded", "vehicle 3 left out of the mission: mode switch refused: "
            "vehicle 3: DENIED (MAV_RESULT 2)") in events
    assert not any(op == "arm" and 3 in ids for op, ids in bridge.calls)
    assert 3 not in drv.demand(drv.now(), bridge.snapshot()).hold


async def test_too_few_left_fails_and_never_disarms_an_airborne_vehicle():
    drv, bridge, _events = make(("px4", "px4"))
    bridge.arm_refusals = 0
    bridge.refuse_mode = {2}
    bridge.v[1] = replace(bridge.v[1], position=(0.0, 0.0, -10.0), armed=True,
                          landed_state="in_air")          # already flying (a restart)
    drv.command("start")
    await wait_for(lambda: drv.state == S.ABORTED)
    assert "at least 2 needed" in drv.machine.message
    assert ("disarm", (2,)) in bridge.calls                # on the ground: fine
    assert not any(op == "disarm" and 1 in ids for op, ids in bridge.calls)
    assert ("hold", (1,)) in bridge.calls                  # airborne: told to hold


async def test_preparing_waits_for_the_local_frame_and_says_so():
    drv, bridge, _events = make(("ardupilot",))
    bridge.arm_refusals = 0
    bridge.v[1] = replace(bridge.v[1], local_offset=None)
    drv.command("start")
    await wait_for(lambda: "local frame origin" in drv.machine.message)
    assert drv.state == S.PREPARING
    assert drv.demand(drv.now(), bridge.snapshot()).hold == {}   # nothing it cannot take
    assert not bridge.calls
    bridge.v[1] = replace(bridge.v[1], local_offset=(0.0, 0.0, 0.0))
    await wait_for(lambda: drv.state == S.TAKING_OFF)


async def fly_until_a_failsafe_takes_2(drv, bridge) -> None:
    """Start, climb, fly the mission; then vehicle 2 leaves OFFBOARD for LOITER (a failsafe)."""
    bridge.arm_refusals = 0
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    bridge.climb(4.0)
    await wait_for(lambda: drv.state == S.FLYING and drv.plan is drv.mission_plan, limit_s=10)
    bridge.v[2] = replace(bridge.v[2], mode="AUTO.LOITER")


async def test_released_vehicle_is_an_obstacle_then_reengaged_with_a_stream_first():
    drv, bridge, events = make(("px4", "px4"))
    await fly_until_a_failsafe_takes_2(drv, bridge)
    drv.formation_error = lambda: 3.0                           # it drifted off its slot
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.controlled == {1} and d.send == {1}
    assert [o.sysid for o in d.obstacles] == [2] and 2 in d.watch
    assert "left OFFBOARD" in drv.supervisor.released[2]
    calls = len(bridge.calls)
    await wait_for(lambda: 2 in drv.demand(drv.now(), bridge.snapshot()).hold)
    assert len(bridge.calls) == calls                           # stream before the mode
    await wait_for(lambda: 2 in drv.supervisor.engaged)
    assert bridge.calls[-1] == ("set_offboard", (2,))
    assert any(k == "vehicle_reengaged" for k, _ in events)
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.controlled == {1, 2} and not d.obstacles
    assert d.v_max == drv.config.join_speed                     # re-joins slowly
    drv.formation_error = lambda: 0.2
    assert drv.demand(drv.now(), bridge.snapshot()).v_max is None   # back in formation


async def test_a_rejoin_lasts_until_the_vehicle_itself_is_back_in_its_slot():
    """The fleet's mean formation error hid a vehicle still metres off (the other three in
    their slots): the join speed ended while it crossed the formation. Now its own slot error
    ends the rejoin, and until then its pairs keep a grown separation."""
    drv, bridge, _events = make(("px4", "px4"))
    errors: dict[int, float] = {}
    drv.slot_error = errors.get
    await fly_until_a_failsafe_takes_2(drv, bridge)
    drv.demand(drv.now(), bridge.snapshot())
    await wait_for(lambda: 2 in drv.supervisor.engaged)
    drv.formation_error = lambda: 0.2                 # the mean says "in formation" ...
    d = drv.demand(drv.now(), bridge.snapshot())      # ... but 2 is not in a solve yet
    assert d.v_max == drv.config.join_speed
    assert d.uncertainty == {2: REJOIN_UNCERTAINTY_M}
    errors.update({1: 0.05, 2: 2.5})                  # in the solve, 2.5 m off its slot
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.v_max == drv.config.join_speed and d.uncertainty == {2: REJOIN_UNCERTAINTY_M}
    errors[2] = 0.3                                   # back in its slot
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.v_max is None and d.uncertainty == {}


async def test_no_reengagement_when_the_mission_says_no():
    drv, bridge, events = make(("px4", "px4"))
    drv.set_mission(replace(drv.spec, reengage=False))
    await fly_until_a_failsafe_takes_2(drv, bridge)
    drv.demand(drv.now(), bridge.snapshot())
    await asyncio.sleep(5.0 / SCALE * 2)
    assert 2 in drv.supervisor.released
    assert not any(k == "vehicle_reengaging" for k, _ in events)


async def test_a_foreign_vehicle_near_the_formation_is_avoided_and_scored():
    """Issue 8: an unknown system id appearing mid-flight 1.5 m from vehicle 1 was neither
    avoided nor counted in separation."""
    drv, bridge, _ = make(("px4", "px4"))
    bridge.arm_refusals = 0
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    bridge.climb(4.0)
    await wait_for(lambda: drv.state == S.FLYING and drv.plan is drv.mission_plan, limit_s=10)
    p1 = bridge.v[1].position
    bridge.v[77] = V(77, "px4", (p1[0] + 1.5, p1[1], p1[2]), (0.0, -0.5, 0.0), armed=True,
                     mode="POSCTL", landed_state="in_air")
    d = drv.demand(drv.now(), bridge.snapshot())
    assert d.controlled == {1, 2} and 77 not in d.send
    [obstacle] = [o for o in d.obstacles if o.sysid == 77]
    assert obstacle.id == "vehicle-77" and obstacle.velocity == (0.0, -0.5)
    assert 77 in d.watch


async def test_progress_follows_what_the_loop_flies_not_the_clock():
    """Issue 12: the loop had died, yet the mission reported flying with progress rising to 1
    and then 'holding: reference ended'. Progress is the reference time last flown."""
    drv, bridge, _ = make(("px4",))
    bridge.arm_refusals = 0
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    bridge.climb(4.0)
    await wait_for(lambda: drv.plan is drv.mission_plan and drv.progress() > 0.0, limit_s=10)
    drv.ticking = False                                  # the loop dies
    await asyncio.sleep(0.01)
    frozen = drv.progress()
    await asyncio.sleep(15.0 / SCALE)                    # no tick for 15 simulated s
    assert drv.progress() == frozen < 1.0 and drv.state == S.FLYING
    assert "control loop is not ticking" in drv.machine.message
    drv.ticking = True                                   # ticking again: it flies on
    await wait_for(lambda: drv.state == S.HOLDING, limit_s=10)
    assert drv.progress() == 1.0


async def test_the_controller_is_built_before_the_mode_switch_and_the_take_off():
    drv, bridge, events = make()
    bridge.arm_refusals = 0
    asked = []
    gate = asyncio.Event()

    async def prepare(demands):
        asked.append((list(demands), list(bridge.calls)))
        await gate.wait()
        return None

    drv.prepare_controller = prepare
    drv.command("start")
    await wait_for(lambda: "building the controller" in drv.machine.message)
    await asyncio.sleep(0.5 / SCALE * 10)
    assert drv.state == S.PREPARING and not bridge.calls     # waits for the build
    gate.set()
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    (demands, calls_then), = asked
    assert calls_then == []
    # The take-off's vehicles and offsets, at the join's speed limit and the flight's own.
    assert [d.v_max for d in demands] == [drv.config.join_speed, None]
    assert all(d.plan.sysids == (1, 2) and d.controlled == {1, 2} for d in demands)
    assert any("controller built for 2 vehicles" in m for _, m in events)


async def test_a_controller_that_cannot_be_built_ahead_says_so_and_the_mission_goes_on():
    drv, bridge, events = make()
    bridge.arm_refusals = 0

    async def prepare(demands):
        return "ConfigError: horizon too long"

    drv.prepare_controller = prepare
    drv.command("start")
    await wait_for(lambda: drv.state == S.TAKING_OFF)
    assert any("not built ahead of flight (ConfigError: horizon too long)" in m
               for _, m in events)


async def test_the_mission_waits_on_the_injected_clock():
    """At real time (time scale 1) the arming timeout passes in no wall time on a ManualClock:
    every wait of the mission sleeps on the clock it is given."""
    clock = ManualClock()
    bridge = FakeBridge(("px4",))
    bridge.arm_refusals = 10**6
    cfg = ServiceConfig(links=("udpin://127.0.0.1:1",), settle_timeout_s=2.0)
    drv = MissionDriver(bridge, cfg, lambda name: None, now=clock.now,
                        emit=lambda kind, msg, level, v: None, formation_error=lambda: 0.1,
                        expected_vehicles=1, clock=clock)
    drv.set_mission(MissionSpec("waypoints", 4.0, (Waypoint((0, 2.5, -4), 2.0),
                                                   Waypoint((6, 2.5, -4), 2.0))))
    drv.command("start")
    # A driver sleeping in real time would still be arming after these steps (they take no
    # wall time), so the mission can end only on this clock.
    for _ in range(round(3 * cfg.arm_timeout_s / 0.1)):
        if drv.state == S.ABORTED:
            break
        drv.demand(clock.now(), bridge.snapshot())     # the control tick's stand-in
        clock.advance(0.1)
        for _ in range(3):
            await asyncio.sleep(0)
    assert drv.state == S.ABORTED and "estimator not ready" in drv.machine.message
    assert clock.now() >= cfg.arm_timeout_s
    await drv.close()


async def test_close_while_a_new_sequence_waits_for_the_old_one_ends_both():
    """close() during the hand-over from a cancelled sequence to the next ends the next one
    too: the cancel is not swallowed by the wait for the old sequence to wind down."""
    drv, bridge, _ = make()
    release = asyncio.Event()
    switching = asyncio.Event()
    obey = bridge.for_all

    async def mode_switch_winding_down(op, sysids, **kw):
        if op != "set_offboard":
            return await obey(op, sysids, **kw)
        switching.set()
        try:
            await asyncio.sleep(3600)   # no answer from the autopilot yet
        except asyncio.CancelledError:
            await release.wait()        # e.g. the command's retries still finishing
            raise

    bridge.for_all = mode_switch_winding_down
    drv.command("start")
    await asyncio.wait_for(switching.wait(), 5.0)   # the start sequence is in its mode switch
    drv.command("abort")             # cancels it; the disarm sequence waits for it
    await asyncio.sleep(0.05)
    closing = asyncio.create_task(drv.close())
    await asyncio.sleep(0.05)
    release.set()
    await asyncio.wait_for(closing, 5.0)
    assert not [t for t in asyncio.all_tasks() if t.get_name() == "mission"]   # none running
    assert drv.state == S.ABORTED and bridge.calls == []   # the disarm sequence never ran
    drv.ticker.cancel()
