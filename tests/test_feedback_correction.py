"""How a bridged vehicle's measured pose enters its agent's state (nhfleet.agents.feedback):
compared at the measurement's own time, filtered by ``tau_s``, bounded by a leash (no
process, no network)."""

from __future__ import annotations

import math
from collections import deque

import pytest
from nhfleet.agents.feedback import PoseFeedback, corrected


def _path(v: float = 1.0, h: float = 0.02, n: int = 50) -> deque:
    """An agent that moved along x at ``v`` m/s: its pose at each period start."""
    return deque((k * h, v * k * h, 0.0, 0.1 * k * h) for k in range(n))


def test_a_measurement_of_where_the_robot_was_is_no_error() -> None:
    # measured 0.3 s ago exactly where the agent had the robot then: nothing to correct,
    # although the agent has moved 0.3 m since (the age of a measurement is not an error)
    hist = _path()
    t_now = hist[-1][0]
    then = t_now - 0.3
    d = corrected(hist, then, (then, 0.0, 0.1 * then), 1.0, with_theta=True)
    assert d == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_the_error_at_the_measurements_time_moves_the_path_since() -> None:
    hist = _path()
    t_now, x_now = hist[-1][0], hist[-1][1]
    then = t_now - 0.3
    before = [h for h in hist if h[0] <= then]
    d = corrected(hist, then, (then + 0.2, -0.1, 0.1 * then), 1.0, with_theta=False)
    assert d == pytest.approx((0.2, -0.1, 0.0))
    # the robot is now where it would be had it been where it was measured
    assert hist[-1][1] == pytest.approx(x_now + 0.2) and hist[-1][2] == pytest.approx(-0.1)
    assert [h for h in hist if h[0] <= then] == before  # the path before is kept
    # position only: the heading is the agent's
    assert hist[-1][3] == pytest.approx(0.1 * t_now)


def test_a_time_constant_draws_the_robot_to_its_vehicle_exponentially() -> None:
    fb = PoseFeedback("position", tau_s=2.0)
    hist = deque([(0.0, 0.0, 0.0, 0.0)])
    offset, dt, x = 1.0, 0.05, 0.0  # the vehicle stands 1 m off the robot's pose
    assert fb.gain(0.0) == 0.0  # the filter starts at its first measurement
    fb.last_tw = 0.0
    for k in range(1, 81):  # 4 s of measurements
        g = fb.gain(k * dt)
        fb.last_tw = k * dt
        dx, _, _ = corrected(hist, 0.0, (offset, 0.0, 0.0), g, with_theta=False)
        x += dx
        hist[0] = (0.0, x, 0.0, 0.0)
    assert offset - x == pytest.approx(offset * math.exp(-4.0 / 2.0), rel=1e-9)
    assert PoseFeedback("pose", tau_s=0.0).gain(1.0) == 1.0  # at once


def test_a_leash_bounds_how_far_the_robot_runs_from_its_vehicle() -> None:
    hist = deque([(0.0, 0.0, 0.0, 0.0)])
    d = corrected(hist, 0.0, (0.9, 1.2, 0.0), 0.0, with_theta=False, leash=0.5)
    left = math.hypot(0.9 - d[0], 1.2 - d[1])
    assert left == pytest.approx(0.5)  # beyond the leash at once, along the error
    assert d[0] / d[1] == pytest.approx(0.9 / 1.2)
    # within the leash, only the filter's share
    assert corrected(deque([(0.0, 0.0, 0.0, 0.0)]), 0.0, (0.3, 0.0, 0.0), 0.1, False,
                     leash=0.5) == pytest.approx((0.03, 0.0, 0.0))


def test_a_heading_is_corrected_the_short_way_round() -> None:
    hist = deque([(0.0, 0.0, 0.0, 3.1)])
    d = corrected(hist, 0.0, (0.0, 0.0, -3.1), 1.0, with_theta=True)
    assert d[2] == pytest.approx(2 * math.pi - 6.2)


def test_the_heading_has_a_time_constant_of_its_own() -> None:
    """``pose`` with ``heading_tau_s``: the position drawn with ``tau_s``, the heading
    with its own (slower) filter; the leash never takes a heading at once."""
    fb = PoseFeedback("pose", tau_s=3.0, leash=0.5, heading_tau_s=30.0)
    fb.last_tw = 0.0
    g, gh = fb.gain(0.1), fb.gain(0.1, fb.heading_tau_s)
    assert g == pytest.approx(1.0 - math.exp(-0.1 / 3.0))
    assert gh == pytest.approx(1.0 - math.exp(-0.1 / 30.0))
    hist = deque([(0.0, 0.0, 0.0, 0.0)])
    d = corrected(hist, 0.0, (0.2, 0.0, 0.1), g, with_theta=True, leash=0.5, heading_gain=gh)
    assert d == pytest.approx((0.2 * g, 0.0, 0.1 * gh))
    far = corrected(deque([(0.0, 0.0, 0.0, 0.0)]), 0.0, (2.0, 0.0, 0.1), g, with_theta=True,
                    leash=0.5, heading_gain=gh)
    assert far[0] == pytest.approx(1.5 + 0.5 * g) and far[2] == pytest.approx(0.1 * gh)
    # without one, the heading takes the position's share (position: none at all)
    assert corrected(deque([(0.0, 0.0, 0.0, 0.0)]), 0.0, (0.0, 0.0, 0.1), g,
                     with_theta=True)[2] == pytest.approx(0.1 * g)
