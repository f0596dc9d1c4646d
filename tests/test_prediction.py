"""service.control.prediction: states predicted over the link delay against closed forms."""

import math

import numpy as np
import pytest

from service.control.prediction import (
    COMMAND_HOLD_S,
    MAX_LEAD_S,
    CommandLog,
    ResponseModel,
    VehicleDelay,
    predict_fleet,
    predict_state,
)

X0 = np.array([1.0, -2.0, -10.0, 1.5, -0.5, 0.2])


def test_without_commands_it_coasts() -> None:
    out = predict_state(X0, 10.0, 10.4, [], uplink_s=0.2)
    np.testing.assert_allclose(out[:3], X0[:3] + 0.4 * X0[3:])
    np.testing.assert_allclose(out[3:], X0[3:])


def test_commands_act_after_the_uplink_delay() -> None:
    u = np.array([1.0, -2.0, 0.5])
    # Sent 0.1 s before the fix; with 0.2 s uplink it acts from 0.1 s after the fix.
    out = predict_state(X0, 0.0, 0.4, [(-0.1, u)], uplink_s=0.2)
    h = 0.3
    np.testing.assert_allclose(out[:3], X0[:3] + 0.4 * X0[3:] + 0.5 * u * h * h)
    np.testing.assert_allclose(out[3:], X0[3:] + u * h)


def test_the_command_in_force_at_the_fix_and_a_later_one() -> None:
    u1, u2 = np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0])
    # u1 acts from -0.2 (before the fix), u2 from 0.15; the fix at 0, target 0.35.
    out = predict_state(np.zeros(6), 0.0, 0.35, [(-0.3, u1), (0.05, u2)], uplink_s=0.1)
    v1 = 0.15 * 1.0
    p1 = 0.5 * 0.15**2
    p2 = p1 + v1 * 0.2 - 0.5 * 0.2**2
    assert out[0] == pytest.approx(p2)
    assert out[3] == pytest.approx(v1 - 0.2)


def test_dead_time_adds_to_the_uplink() -> None:
    u = np.array([0.0, 1.0, 0.0])
    model = ResponseModel(dead_time_s=0.1)
    out = predict_state(np.zeros(6), 0.0, 0.5, [(0.0, u)], uplink_s=0.2, model=model)
    assert out[1] == pytest.approx(0.5 * 0.2**2)     # acts from 0.3 s
    assert out[4] == pytest.approx(0.2)


def test_gain_and_drag_match_the_closed_form() -> None:
    k, d = 0.95, 1.2
    model = ResponseModel(gain=k, drag=d)
    u = np.array([1.0, 0.0, -0.5])
    renewed = [(-0.2 + 0.1 * k, u) for k in range(8)]     # the same input, streamed at 10 Hz
    out = predict_state(X0, 0.0, 0.6, renewed, uplink_s=0.0, model=model)
    v_inf = k * u / d
    e = math.exp(-d * 0.6)
    np.testing.assert_allclose(out[3:], v_inf + (X0[3:] - v_inf) * e)
    np.testing.assert_allclose(out[:3], X0[:3] + v_inf * 0.6 + (X0[3:] - v_inf) * (1 - e) / d)
    # And a fine numerical integration of v' = K u - D v agrees.
    p, v, h = X0[:3].copy(), X0[3:].copy(), 1e-5
    for _ in range(int(0.6 / h)):
        a = k * u - d * v
        p, v = p + v * h + 0.5 * a * h * h, v + a * h
    np.testing.assert_allclose(out[:3], p, atol=1e-4)


def test_a_command_not_renewed_expires() -> None:
    u = np.array([2.0, 0.0, 0.0])
    out = predict_state(np.zeros(6), 0.0, 1.0, [(0.0, u)], uplink_s=0.0)
    # It acts for COMMAND_HOLD_S, then the autopilot no longer follows it.
    assert out[3] == pytest.approx(2.0 * COMMAND_HOLD_S)
    assert out[0] == pytest.approx(0.5 * 2.0 * COMMAND_HOLD_S**2
                                   + 2.0 * COMMAND_HOLD_S * (1.0 - COMMAND_HOLD_S))


def test_a_fix_from_the_future_is_left_alone_and_the_lead_is_capped() -> None:
    np.testing.assert_array_equal(predict_state(X0, 5.0, 4.9, [], 0.1), X0)
    far = predict_state(X0, 0.0, 100.0, [], 0.1)
    np.testing.assert_allclose(far[:3], X0[:3] + MAX_LEAD_S * X0[3:])


def test_fleet_is_predicted_to_one_common_time() -> None:
    x0 = np.array([[0.0, 0, 0, 1.0, 0, 0], [5.0, 0, 0, 0, 1.0, 0]])
    delays = [VehicleDelay(fix_age_s=0.1, uplink_s=0.2),
              VehicleDelay(fix_age_s=0.3, uplink_s=0.1, model=ResponseModel(dead_time_s=0.2))]
    out, lead = predict_fleet(x0, 50.0, delays, [[], []])
    assert lead == pytest.approx(0.3)       # the later of 0.2 and 0.1 + 0.2
    assert out[0, 0] == pytest.approx(0.0 + 1.0 * (0.1 + 0.3))
    assert out[1, 1] == pytest.approx(1.0 * (0.3 + 0.3))
    with pytest.raises(ValueError, match="2 states, 1 delays"):
        predict_fleet(x0, 0.0, delays[:1], [[], []])


def test_command_log_keeps_a_window_and_what_was_in_force_before_it() -> None:
    log = CommandLog(keep_s=0.97)
    for k in range(30):
        log.record(3, 0.05 + k * 0.1, (k, 0.0, 0.0))
    times = [t for t, _ in log.commands(3)]
    # Window [1.98, 2.95]: kept from 2.05 on, plus 1.95, the one in force at its start.
    assert times[0] == pytest.approx(1.95) and times[1] == pytest.approx(2.05)
    assert log.commands(3)[-1][1].tolist() == [29.0, 0.0, 0.0]
    log.forget(3)
    assert log.commands(3) == []


def test_response_model_names_a_bad_field() -> None:
    with pytest.raises(ValueError, match="drag"):
        ResponseModel(drag=-1.0)
    with pytest.raises(ValueError, match="dead_time_s"):
        ResponseModel(dead_time_s=math.nan)


def test_position_uncertainty_grows_with_the_age_of_the_fix_and_is_bounded() -> None:
    from service.control.prediction import MAX_UNCERTAINTY_M, position_uncertainty_m

    near = position_uncertainty_m(0.15)      # a local link: a few centimetres
    lossy = position_uncertainty_m(0.55)     # 0.2 s each way, a 0.1 s dead time
    assert 0.0 < near < 0.06 < lossy < MAX_UNCERTAINTY_M
    assert position_uncertainty_m(0.7) > lossy
    assert position_uncertainty_m(5.0) == MAX_UNCERTAINTY_M
    assert position_uncertainty_m(-1.0) == 0.0 and position_uncertainty_m(float("nan")) == 0.0
