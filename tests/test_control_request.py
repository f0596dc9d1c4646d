"""service.control.request: settings and formation built once per change, the solve request."""

from dataclasses import replace

import numpy as np

from service.control.request import SetupCache, clip_speed, solve_request
from service.mission.plan import build_hold_plan, build_takeoff_plan
from service.mpc import MPCConfig


def plan_for(ids):
    pos = np.array([[0.0, 3.0 * i, -5.0] for i in range(len(ids))])
    return build_hold_plan(pitched(build_takeoff_plan(tuple(ids), pos, 5.0, 1.0)),
                           pos.mean(axis=0))


def pitched(plan):
    """``plan`` flown with Eq. 3's heading (a take-off is flown level)."""
    return replace(plan, level=False)


def test_settings_and_formation_are_rebuilt_only_when_their_inputs_change():
    cache = SetupCache(0.1)
    base = MPCConfig(horizon=6, control_horizon=3)
    cfg = cache.config(base, None)
    assert cfg.dt == 0.1 and cache.config(base, None) is cfg
    assert cache.config(replace(base), None) is cfg           # equal settings: same object
    slow = cache.config(base, 1.0)
    assert slow.limits.v_max == 1.0 and slow is not cfg
    assert cache.config(base, 99.0).limits.v_max == base.limits.v_max   # only ever tighter
    plan = plan_for([1, 2, 3])
    cfg = cache.config(base, None)
    setup = cache.setup(cfg, plan, (1, 2, 3))
    assert cache.setup(cfg, plan, (1, 2, 3)) is setup
    assert setup.formation.offsets.shape == (3, 3) and setup.key[1] == (1, 2, 3)
    fewer = cache.setup(cfg, plan, (1, 3))
    assert fewer is not setup and fewer.formation.offsets.shape == (2, 3)
    assert cache.setup(cfg, plan_for([1, 3]), (1, 3)) is not fewer    # another plan


def test_the_request_starts_inside_the_speed_box_and_carries_the_window():
    cache = SetupCache(0.1)
    cfg = cache.config(MPCConfig(horizon=6, control_horizon=3), None)
    plan = plan_for([1, 2])
    x0 = np.zeros((2, 6))
    x0[0, 3] = 10.0 * cfg.limits.v_max
    req, ref_pos, ref_vel = solve_request(cache.setup(cfg, plan, (1, 2)), plan, 0.0, x0,
                                          np.zeros((2, 3)), (), None)
    assert ref_pos.shape == ref_vel.shape == (7, 3)
    assert req.x0[0, 3] < cfg.limits.v_max and x0[0, 3] == 10.0 * cfg.limits.v_max
    np.testing.assert_array_equal(clip_speed(x0, 2.0)[1], x0[1])


def test_a_moving_plan_is_flown_on_its_turn_limited_heading_kept_per_reference():
    cache = SetupCache(0.1)
    cfg = cache.config(MPCConfig(horizon=6, control_horizon=3), None)
    ids = (1, 2, 3)
    pos = np.array([[0.0, 3.0 * i, -5.0] for i in range(3)])
    plan = pitched(build_takeoff_plan(ids, pos, 10.0, 1.0))   # a climb: the reference moves
    setup = cache.setup(cfg, plan, ids)
    assert setup.heading is not None
    req, _, _ = solve_request(setup, plan, 2.0, np.zeros((3, 6)), np.zeros((3, 3)), (), None,
                              np.array([0.0, 0.1, 0.2]))
    np.testing.assert_array_equal(req.rotations,
                                  setup.heading.rotations(2.0 + 0.1 * np.arange(7)))
    np.testing.assert_array_equal(req.pair_grow, [0.0, 0.1, 0.2])
    # One profile per reference and a_max: a phase's speed limit (another setup) reuses it.
    slow = cache.setup(cache.config(MPCConfig(horizon=6, control_horizon=3), 0.5), plan, ids)
    assert slow is not setup and slow.heading is setup.heading
    # A static plan has none: the core holds its last heading.
    assert cache.setup(cfg, plan_for([1, 2, 3]), ids).heading is None


def test_another_a_max_continues_the_heading_being_flown() -> None:
    cache = SetupCache(0.1)
    ids = (1, 2, 3)
    pos = np.array([[0.0, 3.0 * i, -5.0] for i in range(3)])
    plan = pitched(build_takeoff_plan(ids, pos, 10.0, 1.0))
    base = MPCConfig(horizon=6, control_horizon=3)
    first = cache.setup(cache.config(base, None), plan, ids).heading
    assert first is not None
    first.angles(np.array([3.0]))
    slower = replace(base, limits=replace(base.limits, a_max=base.limits.a_max / 2.0))
    second = cache.setup(cache.config(slower, None), plan, ids).heading
    assert second is not None and second is not first and second.w_max < first.w_max
    np.testing.assert_array_equal(second.angles(np.arange(0.0, 3.0, 0.1)),
                                  first.angles(np.arange(0.0, 3.0, 0.1)))
    # Back to the first a_max: the newest profile (the one flown) is continued, not the old one.
    third = cache.setup(cache.config(base, None), plan, ids).heading
    assert third is not None and third is not first and third.w_max == first.w_max


def test_the_takeoff_climbs_a_ground_layout_level_and_the_hold_after_it_too() -> None:
    """Eq. 3 pitches the formation with a vertical reference (case2's square stands up while
    it climbs); the take-off's offsets are the layout on the ground, so the take-off is flown
    level: a north-south row climbs as a row, none of it commanded below the ground."""
    from service.mpc.formation import desired_states

    ground = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    ids = (1, 2, 3, 4)
    plan = build_takeoff_plan(ids, ground, 10.0, 1.0)
    cache = SetupCache(0.1)
    x0 = np.zeros((4, 6))
    x0[:, :3] = ground
    for flown in (plan, build_hold_plan(plan, plan.goal)):
        cfg = cache.config(MPCConfig(), None)
        setup = cache.setup(cfg, flown, ids)
        req, ref_pos, ref_vel = solve_request(setup, flown, 3.0, x0, np.zeros((4, 3)), (), None)
        assert req.rotations is not None
        xd = desired_states(setup.formation, ref_pos, ref_vel, rotations=req.rotations)
        for s in (0, cfg.horizon):
            np.testing.assert_allclose(xd[s, :, :3] - ref_pos[s], ground - ground.mean(axis=0),
                                       atol=1e-12)
