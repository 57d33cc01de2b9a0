"""The bridge's pure parts: frames and signs, scaling, clamps, the anchor, the safety
pieces, the profiles and the ``[[bridge]]`` table (no process, no network)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from config_helpers import load_toml
from hypothesis import given, settings
from hypothesis import strategies as st
from nhfleet.agents.errors import ConfigError
from nhfleet.bridge.frames import (
    BodyVelocity,
    ClampStats,
    PoseAnchor,
    body_velocity,
    clamp,
    flu_to_frd,
    frd_to_ned,
    heading_hold,
    position_hold,
    scaled,
    theta_of_yaw_ned,
    wrap_pi,
    yaw_ned_of_theta,
)
from nhfleet.bridge.profiles import ARDUPILOT_ROVER, PX4, profile
from nhfleet.bridge.safety import EstopLatch, Geofence, Watchdog
from nhfleet.net.config.bridge import FEEDBACK_HEADING_TAU_S, HOLD_GAIN_PER_S, parse_bridges
from nhfleet.net.config.scenario import parse_scenario

angles = st.floats(-6.0, 6.0)


@settings(max_examples=200, deadline=None)
@given(angles, angles, angles, st.floats(-50, 50), st.floats(0.1, 2.0))
def test_body_velocity_is_eq2_rotated_into_the_body_frame(theta, b1, b2, nu1, l_r) -> None:
    v = body_velocity((1.0, -2.0, theta, b1, b2), (nu1, 3.0, -4.0), l_r)
    # by hand from Eq. (2): forward = -2 l nu1 s1 s2, left = l nu1 sin(b1 + b2)
    s1, s2 = math.sin(b1), math.sin(b2)
    assert v.forward == pytest.approx(-2 * l_r * nu1 * s1 * s2, abs=1e-9)
    assert v.left == pytest.approx(l_r * nu1 * math.sin(b1 + b2), abs=1e-9)
    assert v.yaw_rate == pytest.approx(nu1 * math.sin(b2 - b1), abs=1e-12)
    # and back into the world frame it is (xdot, ydot) of Eq. (2)
    xdot = -l_r * nu1 * (s1 * math.sin(theta + b2) + s2 * math.sin(theta + b1))
    ydot = l_r * nu1 * (s1 * math.cos(theta + b2) + s2 * math.cos(theta + b1))
    c, s = math.cos(theta), math.sin(theta)
    assert c * v.forward - s * v.left == pytest.approx(xdot, abs=1e-9)
    assert s * v.forward + c * v.left == pytest.approx(ydot, abs=1e-9)


def test_frames_and_signs() -> None:
    # theta = 0 points east: NED yaw pi/2; theta = pi/2 (north): yaw 0
    assert yaw_ned_of_theta(0.0) == pytest.approx(math.pi / 2)
    assert yaw_ned_of_theta(math.pi / 2) == pytest.approx(0.0)
    assert theta_of_yaw_ned(yaw_ned_of_theta(1.234)) == pytest.approx(1.234)
    # a CCW turn is a negative NED yaw rate; left is negative FRD y
    assert flu_to_frd(BodyVelocity(1.0, 0.5, 0.3)) == (1.0, -0.5, -0.3)
    # facing east (yaw pi/2), forward is east and right is south
    vn, ve = frd_to_ned(1.0, 0.0, math.pi / 2)
    assert (vn, ve) == pytest.approx((0.0, 1.0), abs=1e-12)
    vn, ve = frd_to_ned(0.0, 1.0, math.pi / 2)
    assert (vn, ve) == pytest.approx((-1.0, 0.0), abs=1e-12)
    assert wrap_pi(3 * math.pi) == pytest.approx(-math.pi)


def test_scaling_scales_lengths_and_time_but_not_turn_radius_of_time() -> None:
    v = scaled(BodyVelocity(2.0, 1.0, 0.5), scale=0.25, time_scale=2.0)
    assert (v.forward, v.left, v.yaw_rate) == pytest.approx((1.0, 0.5, 1.0))
    # the turn radius v / r scales with the scale alone
    assert v.forward / v.yaw_rate == pytest.approx(0.25 * 2.0 / 0.5)


def test_clamp_keeps_curvature_and_drops_lateral_for_a_rover() -> None:
    out = clamp(BodyVelocity(4.0, 3.0, 2.0), max_speed=1.0, max_yaw_rate=1.0, lateral=True)
    assert out.clamped and out.sent.speed == pytest.approx(1.0)
    assert out.sent.yaw_rate / out.sent.speed == pytest.approx(2.0 / 5.0)
    rover = clamp(BodyVelocity(0.5, 3.0, 2.0), max_speed=1.0, max_yaw_rate=1.0, lateral=False)
    assert rover.sent.left == 0.0 and rover.lateral_dropped == 3.0
    assert rover.sent.yaw_rate == pytest.approx(1.0) and rover.sent.forward == pytest.approx(0.25)
    calm = clamp(BodyVelocity(0.1, 0.0, 0.1), 1.0, 1.0, lateral=False)
    assert not calm.clamped and calm.sent == BodyVelocity(0.1, 0.0, 0.1)
    bad = clamp(BodyVelocity(math.nan, 0.0, 1.0), 1.0, 1.0, lateral=True)
    assert bad.sent == BodyVelocity(0.0, 0.0, 0.0)


def test_heading_hold_turns_the_vehicle_toward_its_robots_heading() -> None:
    """The yaw rate gains ``gain x (theta_robot - theta_vehicle)``, the error wrapped: a
    vehicle behind turns faster, one ahead slower, one across the wrap the short way;
    gain 0 sends the rates as they are."""
    v = BodyVelocity(0.4, 0.1, 0.3)
    assert heading_hold(v, 1.0, 1.0, 2.0) == v
    assert heading_hold(v, 1.2, 1.0, 0.0) == v
    behind = heading_hold(v, 1.2, 1.0, 2.0)
    assert (behind.forward, behind.left) == (0.4, 0.1)
    assert behind.yaw_rate == pytest.approx(0.3 + 2.0 * 0.2)
    assert heading_hold(v, 1.0, 1.2, 2.0).yaw_rate == pytest.approx(0.3 - 0.4)
    # pi - 0.1 against -pi + 0.1: 0.2 rad the short way (clockwise), not 2 pi - 0.2
    across = heading_hold(v, math.pi - 0.1, -math.pi + 0.1, 1.0)
    assert across.yaw_rate == pytest.approx(0.3 - 0.2)


@settings(max_examples=200, deadline=None)
@given(theta=st.floats(-10.0, 10.0), ex=st.floats(-3.0, 3.0), ey=st.floats(-3.0, 3.0),
       gain=st.floats(0.1, 20.0), scale=st.floats(0.1, 10.0))
def test_position_hold_adds_the_error_in_the_world_frame(theta, ex, ey, gain, scale) -> None:
    """Turned into the world by the vehicle's heading (as the setpoint is, by its yaw), the
    correction is ``gain x scale x (robot - vehicle)``: vehicle m/s toward the robot, whatever
    the heading; the yaw rate is untouched, and gain 0 sends ``v`` as it is."""
    v = BodyVelocity(0.4, -0.2, 0.3)
    robot, vehicle = (1.0 + ex, -2.0 + ey), (1.0, -2.0, theta)
    out = position_hold(v, robot, vehicle, gain, scale)
    c, s = math.cos(theta), math.sin(theta)

    def world(b: BodyVelocity) -> tuple[float, float]:
        return c * b.forward - s * b.left, s * b.forward + c * b.left

    (wx, wy), (vx, vy) = world(out), world(v)
    assert wx - vx == pytest.approx(gain * scale * ex, abs=1e-9)
    assert wy - vy == pytest.approx(gain * scale * ey, abs=1e-9)
    assert out.yaw_rate == v.yaw_rate
    assert position_hold(v, robot, vehicle, 0.0, scale) == v


def test_clamp_stats_time_weighted() -> None:
    stats = ClampStats()
    for cmd in (BodyVelocity(0.5, 0.0, 0.1), BodyVelocity(3.0, 2.0, 0.1)):
        stats.add(cmd, clamp(cmd, 1.0, 1.0, lateral=False), 0.1)
    j = stats.to_json()
    assert j["setpoints"] == 2 and j["clamped_s"] == pytest.approx(0.1)
    assert j["clamped_fraction"] == pytest.approx(0.5)
    assert j["lateral_unfollowed_max_m_s"] == 2.0 and j["lateral_unfollowed_m"] == \
        pytest.approx(0.2)
    assert j["diff_speed_max_m_s"] == pytest.approx(math.hypot(2.0, 2.0))


@settings(max_examples=100, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), angles, st.floats(-5, 5), st.floats(-5, 5),
       angles, st.floats(0.2, 3.0))
def test_anchor_maps_the_vehicle_pose_rigidly(x0, y0, th0, n0, e0, yaw0, scale) -> None:
    a = PoseAnchor(x0, y0, th0, n0, e0, yaw0, scale)
    assert a.to_sim(n0, e0, yaw0) == pytest.approx((x0, y0, th0), abs=1e-9)
    # driving 1 m forward on the vehicle moves the robot 1/scale forward along theta0
    dn, de = math.cos(yaw0), math.sin(yaw0)
    x, y, _th = a.to_sim(n0 + dn, e0 + de, yaw0)
    assert (x - x0, y - y0) == pytest.approx((math.cos(th0) / scale, math.sin(th0) / scale),
                                             abs=1e-9)
    # a clockwise (NED +) yaw of the vehicle is a clockwise (theta -) turn of the robot
    assert a.to_sim(n0, e0, yaw0 + 0.1)[2] == pytest.approx(th0 - 0.1, abs=1e-9)


def test_watchdog_and_estop_latch() -> None:
    w = Watchdog(0.2)
    assert not w.fresh(0.0)
    w.feed(10.0)
    assert w.fresh(10.1) and not w.fresh(10.25)
    with pytest.raises(ValueError):
        Watchdog(0.0)
    e = EstopLatch()
    assert e.engage("operator") and not e.engage("again") and e.engaged
    assert e.reason == "operator" and e.engagements == 1
    assert e.clear() and not e.engaged and not e.clear()


def test_geofence_circle_and_polygon_with_lookahead() -> None:
    c = Geofence.circle(0.0, 0.0, 10.0, margin_m=1.0, lookahead_s=2.0)
    assert c.violation(0.0, 0.0) is None
    assert c.violation(9.5, 0.0) is not None  # inside, but within the margin
    assert c.violation(5.0, 0.0, 1.0, 0.0) is None  # 7 m in 2 s: still 3 m inside
    assert "would reach" in c.violation(7.0, 0.0, 1.5, 0.0)
    square = Geofence.polygon([(0, 0), (0, 10), (10, 10), (10, 0)], lookahead_s=1.0)
    assert square.clearance(5.0, 5.0) == pytest.approx(5.0)
    assert square.clearance(-1.0, 5.0) == pytest.approx(-1.0)
    assert square.violation(5.0, 9.5, 0.0, 1.0) is not None
    concave = Geofence.polygon([(0, 0), (0, 10), (10, 10), (10, 8), (2, 8), (2, 0)])
    assert concave.clearance(5.0, 4.0) < 0 < concave.clearance(1.0, 4.0)
    with pytest.raises(ValueError):
        Geofence.polygon([(0, 0), (1, 1)])


def test_profiles() -> None:
    assert ARDUPILOT_ROVER.frame == 8 and ARDUPILOT_ROVER.type_mask == 1511
    assert not ARDUPILOT_ROVER.lateral and ARDUPILOT_ROVER.drive_mode == (1.0, 15.0, 0.0)
    assert ARDUPILOT_ROVER.is_mode(15, ARDUPILOT_ROVER.drive_mode)
    assert ARDUPILOT_ROVER.is_mode(4, ARDUPILOT_ROVER.hold_mode)
    # 1511: position (7), vz (32), acceleration (448) and yaw (1024) ignored
    assert ARDUPILOT_ROVER.type_mask == 7 | 32 | 448 | 1024
    assert PX4.type_mask == 7 | 448 | 1024 and PX4.lateral and PX4.prestream_s > 1.0
    assert PX4.is_mode(6 << 16, PX4.drive_mode)
    assert PX4.is_mode((4 << 16) | (3 << 24), PX4.hold_mode)
    assert not PX4.is_mode(4 << 16 | (4 << 24), PX4.hold_mode)
    with pytest.raises(KeyError, match="known"):
        profile("mavros")


def _with_bridge(**fields):
    data = load_toml("paper-case1-eq22")
    data["bridge"] = [{"robot": 1, "mavlink": "tcp:127.0.0.1:5760", **fields}]
    return data


def test_bridge_table_loads_with_defaults() -> None:
    sc = parse_scenario(_with_bridge(geofence_circle_m=[0, 0, 5]), "b.toml")
    (b,) = parse_bridges(sc.raw["bridge"], "b.toml", sc.n)
    assert b.profile == "ardupilot-rover" and b.rate_hz == 10.0 and not b.arm
    assert b.geofence_circle_m == (0.0, 0.0, 5.0)


@pytest.mark.parametrize("fields, needle", [
    ({"robot": 7}, "[[bridge]] #1 robot: must be in 1..4"),
    ({"profile": "mavros"}, "[[bridge]] #1 profile: must be one of"),
    ({"profile": "px4", "rate_hz": 2.0}, "rate_hz: PX4 leaves offboard below 2 Hz"),
    ({"mavlink": " "}, "mavlink: must be a pymavlink connection string"),
    ({"speed": 1.0}, "[[bridge]] #1 speed: unknown field"),
    ({"stale_after_s": 1.0}, "stale_after_s: must be in"),
    ({"geofence_circle_m": [0, 0, -1]}, "radius > 0"),
    ({"geofence_polygon_m": [[0, 0], [1, 1]]}, "at least 3"),
    ({"arm": "yes"}, "arm: must be true or false"),
    ({"feedback_heading_tau_s": 10.0}, 'applies to feedback = "pose"'),
    ({"profile": "px4", "feedback": "position", "feedback_heading_tau_s": 10.0},
     'feedback is position: remove it, or set feedback = "pose"'),
    ({"feedback": "pose", "feedback_heading_tau_s": 301.0}, "feedback_heading_tau_s: must be"),
    ({"command": "velocity", "position_gain_per_s": 1.0},
     "position_gain_per_s: needs a vehicle that moves sideways"),
    ({"profile": "px4", "command": "track", "position_gain_per_s": 1.0},
     "follows the robot's position already: remove it"),
    ({"profile": "px4", "position_gain_per_s": 21.0}, "position_gain_per_s: must be"),
])
def test_bridge_table_errors_name_the_field_and_the_fix(fields, needle) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_scenario(_with_bridge(**fields), "b.toml")
    assert str(exc.value).startswith("b.toml: ") and needle in str(exc.value)


def test_the_heading_time_constant_of_pose_feedback() -> None:
    """``pose``: 60 s unless given (the position's 3 s); no heading taken otherwise."""
    def one(**fields):
        sc = parse_scenario(_with_bridge(**fields), "b.toml")
        return parse_bridges(sc.raw["bridge"], "b.toml", sc.n)[0]

    px4 = one(profile="px4", feedback=True)
    assert px4.feedback_kind == "pose" and px4.feedback_heading_tau == FEEDBACK_HEADING_TAU_S
    assert px4.feedback_tau == 3.0 and px4.to_json()["feedback_heading_tau_s"] == 60.0
    assert one(profile="px4", feedback=True,
               feedback_heading_tau_s=0.0).feedback_heading_tau == 0.0
    rover = one(feedback=True)
    assert rover.feedback_kind == "position" and rover.feedback_heading_tau is None
    assert rover.to_json()["feedback_heading_tau_s"] is None


def test_the_hold_gains_default_to_the_profiles() -> None:
    """px4 under ``velocity``: heading and position held at 2 per s unless given; ``track``
    and the Rover hold nothing by default (a Rover cannot hold a position sideways); the
    summary's table holds the gains in force."""
    def one(**fields):
        sc = parse_scenario(_with_bridge(**fields), "b.toml")
        return parse_bridges(sc.raw["bridge"], "b.toml", sc.n)[0]

    px4 = one(profile="px4")
    assert (px4.heading_gain, px4.position_gain) == (HOLD_GAIN_PER_S["px4"],) * 2 == (2.0, 2.0)
    assert px4.to_json()["heading_gain_per_s"] == px4.to_json()["position_gain_per_s"] == 2.0
    mine = one(profile="px4", heading_gain_per_s=0.5, position_gain_per_s=0.0)
    assert (mine.heading_gain, mine.position_gain) == (0.5, 0.0)
    track = one(profile="px4", command="track")
    assert (track.heading_gain, track.position_gain) == (0.0, 0.0)
    rover = one(command="velocity")
    assert (rover.heading_gain, rover.position_gain) == (0.0, 0.0)
    assert one(command="velocity", heading_gain_per_s=1.0).heading_gain == 1.0


def test_a_plain_bridge_table_and_a_robot_twice_are_refused() -> None:
    data = load_toml("paper-case1-eq22")
    data["bridge"] = {"robot": 1, "mavlink": "tcp:127.0.0.1:5760"}
    with pytest.raises(ConfigError, match=r"write \[\[bridge\]\]"):
        parse_scenario(data, "b.toml")
    data["bridge"] = [{"robot": 1, "mavlink": "tcp:127.0.0.1:5760"},
                      {"robot": 1, "mavlink": "tcp:127.0.0.1:5770"}]
    with pytest.raises(ConfigError, match="two \\[\\[bridge\\]\\] tables"):
        parse_scenario(data, "b.toml")


def test_body_velocity_of_a_recorded_case1_state_is_finite() -> None:
    sc = parse_scenario(load_toml("paper-case1-eq22"), "c1")
    for q in sc.q0:
        v = body_velocity(q, (1.0, 0.0, 0.0), sc.transform.l_r)
        assert np.isfinite([v.forward, v.left, v.yaw_rate]).all()
