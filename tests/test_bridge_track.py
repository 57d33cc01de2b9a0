"""``--command track`` (nhfleet.bridge.track): pure pursuit of the robot's look-ahead point,
checked on a unicycle (no process, no network)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from nhfleet.bridge.frames import clamp
from nhfleet.bridge.track import TrackLaw, predict_position, pursue

L_R = 0.5


def test_pursuit_of_a_point_ahead_left_behind() -> None:
    v = pursue(1.0, 0.0, lookahead_s=1.0)
    assert (v.forward, v.left, v.yaw_rate) == (1.0, 0.0, 0.0)  # straight at L / T
    left = pursue(1.0, 1.0, lookahead_s=1.0)
    assert left.forward > 0 and left.yaw_rate > 0 and left.left == 0.0  # turns left (CCW)
    # the arc through the point: curvature 2 sin(b) / L
    assert left.yaw_rate / left.forward == pytest.approx(2 * math.sin(math.pi / 4) / math.sqrt(2))
    behind = pursue(-1.0, 0.1, lookahead_s=1.0)
    assert behind.forward > 0 and behind.yaw_rate > 0  # forward only: turns round
    assert pursue(0.0, 0.0).forward == 0.0


def test_prediction_is_the_robots_velocity_under_eq2() -> None:
    # beta1 = pi/2 - a, beta2 = pi/2 + a: forward only, theta = 0 faces +x
    a = 0.2
    q = (1.0, 2.0, 0.0, math.pi / 2 - a, math.pi / 2 + a)
    nu1 = -1.0 / (2 * L_R * math.cos(a) ** 2)  # forward 1 m/s
    px, py = predict_position(q, (nu1, 0.0, 0.0), L_R, 0.5)
    assert px == pytest.approx(1.5) and py == pytest.approx(2.0)
    assert predict_position(q, (nu1, 0.0, 0.0), L_R, 0.0) == (1.0, 2.0)
    assert predict_position(q, (math.nan, 0.0, 0.0), L_R, 1.0) == (1.0, 2.0)


@pytest.mark.parametrize("lateral", [0.0, 0.3])
def test_a_unicycle_follows_a_robot_that_moves_sideways_too(lateral: float) -> None:
    """The robot drives a circle of 2 m radius at 0.5 m/s with a sideways part (a type (1,2)
    robot's lateral motion); a unicycle with the vehicle's limits, started 1 m off, ends
    within a few centimetres of the robot's path."""
    law = TrackLaw(L_R, scale=1.0, time_scale=1.0, lookahead_s=1.0)
    dt, rr, w = 0.02, 2.0, 0.25
    x, y, th = 1.0, -1.0, 0.5  # the vehicle
    errors = []
    for k in range(int(40 / dt)):
        t = k * dt
        # the robot's position and velocity, as a state whose plant velocity is that
        rx, ry = rr * math.cos(w * t), rr * math.sin(w * t)
        vx, vy = -rr * w * math.sin(w * t), rr * w * math.cos(w * t)
        heading = math.atan2(vy, vx) + lateral  # its body is turned: part of it sideways
        q, nu = _state(rx, ry, heading, vx, vy)
        cmd, _ = law.command(q, nu, 0.0, (x, y, th))
        sent = clamp(cmd, 2.0, 1.0, False).sent
        x += sent.forward * math.cos(th) * dt
        y += sent.forward * math.sin(th) * dt
        th += sent.yaw_rate * dt
        if t > 20:
            errors.append(math.hypot(x - rx, y - ry))
    assert np.sqrt(np.mean(np.square(errors))) < 0.1, max(errors)


def _state(x: float, y: float, theta: float, vx: float, vy: float
           ) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """A plant state at (x, y, theta) whose velocity under Eq. (2) is (vx, vy), in closed
    form: with nu1 = n and beta2 = pi/2 the body velocity (forward f, left g) is
    f = -2 l n sin(beta1), g = l n cos(beta1), so beta1 = atan2(-f / 2l, g / l) and
    n = hypot(f / 2l, g / l). (Only the velocity matters to the tracker: it predicts along
    it. A least-squares fit that also asked for no yaw rate had no root where the robot
    moves sideways and spent its whole evaluation budget at every call: ~0.2 s each.)"""
    c, s = math.cos(theta), math.sin(theta)
    f, g = c * vx + s * vy, -s * vx + c * vy
    a, b = -f / (2.0 * L_R), g / L_R
    q, nu = (x, y, theta, math.atan2(a, b), math.pi / 2), (math.hypot(a, b), 0.0, 0.0)
    # the model's own velocity, not the algebra above: the helper checks itself
    from nhfleet.agents.plant import plant_rhs

    dq = plant_rhs(np.array(q), np.array(nu), L_R)
    assert (dq[0], dq[1]) == pytest.approx((vx, vy), abs=1e-12)
    return q, nu


def test_a_lead_cancels_a_first_order_lag() -> None:
    """nhfleet.bridge.frames.lead: a vehicle whose speed follows its setpoint with a first
    order lag tau follows a ramp command with no lag when sent v + tau dv/dt."""
    from nhfleet.bridge.frames import BodyVelocity, lead

    tau, dt, window = 0.3, 0.01, 0.1
    plain = led = 0.0
    hist: list[tuple[float, float]] = []
    for k in range(400):
        t = k * dt
        v = 0.5 * t  # a ramp, as the law's slowly turning heading asks
        hist.append((t, v))
        while len(hist) > 2 and t - hist[1][0] >= window:
            hist.pop(0)
        t0, v0 = hist[0]
        sent = lead(BodyVelocity(v, 0.0, v), BodyVelocity(v0, 0.0, v0), t - t0, tau)
        plain += (v - plain) * dt / tau
        led += (sent.forward - led) * dt / tau
        assert sent.yaw_rate == sent.forward
    v_end = 0.5 * 399 * dt
    assert v_end - plain == pytest.approx(0.5 * tau, rel=0.05)  # lags by rate x tau
    assert abs(v_end - led) < 0.05 * (v_end - plain)
    same = lead(BodyVelocity(1.0, 2.0, 3.0), BodyVelocity(0.0, 0.0, 0.0), 0.0, tau)
    assert (same.forward, same.left, same.yaw_rate) == (1.0, 2.0, 3.0)  # no slope: as is


def test_reverse_pursues_a_point_behind_backwards_on_the_same_arc() -> None:
    """``reverse``: a point behind is driven to backwards, along the arc tangent to the
    heading through it (curvature 2 dy / L^2 behind as ahead), with a hysteresis about abeam."""
    back = pursue(-1.0, 0.2, lookahead_s=1.0, reverse=True)
    assert back.forward < 0.0
    # path curvature (yaw rate over signed speed) is the arc's through (-1, 0.2)
    assert back.yaw_rate / back.forward == pytest.approx(2 * 0.2 / (1.0 + 0.04))
    # straight behind: straight back at L / T
    straight = pursue(-2.0, 0.0, lookahead_s=1.0, reverse=True)
    assert (straight.forward, straight.yaw_rate) == (-2.0, 0.0)
    # near abeam the gear held is kept: forward stays forward, reverse stays reverse
    near = (-0.1, 1.0)
    assert pursue(*near, reverse=True, gear=1).forward > 0.0
    assert pursue(*near, reverse=True, gear=-1).forward < 0.0
    # forward only (the default) never reverses
    assert pursue(-1.0, 0.2, lookahead_s=1.0).forward > 0.0


def test_a_car_that_reverses_follows_a_point_that_moves_back_and_forth() -> None:
    """A robot near its rendezvous moves back and forth; a car-like vehicle (the yaw rate
    needs speed: curvature at most 1/m) that may reverse follows it closely, one that may not
    loops round at every reversal and falls far behind."""
    errors = {}
    for reverse in (False, True):
        law = TrackLaw(L_R, scale=1.0, time_scale=1.0, lookahead_s=1.0, reverse=reverse)
        dt, x, y, th, gear = 0.02, 0.0, 0.0, 0.0, 1
        err = []
        for k in range(int(30 / dt)):
            t = k * dt
            rx, vx = 1.0 * math.sin(0.5 * t), 0.5 * math.cos(0.5 * t)  # along x, back and forth
            q, nu = _state(rx, 0.0, math.pi / 2, vx, 0.0)
            cmd, _ = law.command(q, nu, 0.0, (x, y, th), gear)
            sent = clamp(cmd, 2.0, 1.0, False).sent
            if sent.forward != 0.0:
                gear = 1 if sent.forward > 0 else -1
            rate = max(-abs(sent.forward), min(abs(sent.forward), sent.yaw_rate))  # 1/m
            x += sent.forward * math.cos(th) * dt
            y += sent.forward * math.sin(th) * dt
            th += rate * dt
            if t > 10:
                err.append(math.hypot(x - rx, y))
        errors[reverse] = float(np.sqrt(np.mean(np.square(err))))
    assert errors[True] < 0.1, errors
    assert errors[False] > 3 * errors[True], errors
