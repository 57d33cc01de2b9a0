"""summary.json -> bridges.<i>.measured_vs_simulated: the vehicle's heading against the
robot's own theta (heading_*) and against the robot's course (course_*), modulo pi."""

from __future__ import annotations

import math

import numpy as np
import pytest
from nhfleet.bridge.record import COURSE_MIN_SPEED, _compare

T = np.linspace(0.0, 10.0, 501)


def _robot(theta: float, vx: float, vy: float) -> np.ndarray:
    """A robot moving at (vx, vy) with its heading fixed at ``theta`` (q: (T, 5))."""
    q = np.zeros((T.size, 5))
    q[:, 0], q[:, 1], q[:, 2] = vx * T, vy * T, theta
    return q


def _vehicle(q: np.ndarray, heading: float) -> list[tuple[float, float, float, float]]:
    """A vehicle exactly on the robot's path, every 0.05 s, heading ``heading``."""
    return [(float(t), float(x), float(y), heading)
            for t, x, y in zip(T[::2], q[::2, 0], q[::2, 1], strict=True)]


def test_a_robot_moving_sideways_and_a_vehicle_along_its_path() -> None:
    """The robot points north and moves east: a vehicle heading east is on course, off the
    robot's theta by pi/2."""
    q = _robot(math.pi / 2, 0.5, 0.0)
    cmp = _compare(_vehicle(q, 0.0), T, q)
    assert cmp["position_rms_m"] == pytest.approx(0.0, abs=1e-12)
    assert cmp["heading_rms_rad"] == pytest.approx(math.pi / 2)
    assert cmp["course_rms_rad"] == pytest.approx(0.0, abs=1e-9)
    assert cmp["course_poses"] == cmp["poses"] == len(T[::2])


def test_a_vehicle_reversing_along_the_path_is_on_course() -> None:
    q = _robot(0.0, 0.3, 0.3)  # north-east, heading east
    cmp = _compare(_vehicle(q, math.pi / 4 + math.pi), T, q)  # backing up the same line
    assert cmp["course_rms_rad"] == pytest.approx(0.0, abs=1e-9)
    assert cmp["heading_rms_rad"] == pytest.approx(3 * math.pi / 4)


def test_a_vehicle_across_the_path_is_off_course_by_its_angle() -> None:
    q = _robot(0.0, 1.0, 0.0)
    off = _compare(_vehicle(q, 0.3), T, q)
    assert off["course_rms_rad"] == pytest.approx(0.3)
    assert off["course_max_rad"] == pytest.approx(0.3)
    across = _compare(_vehicle(q, -math.pi / 2), T, q)
    assert across["course_max_rad"] == pytest.approx(math.pi / 2)


def test_a_robot_standing_still_has_no_course() -> None:
    q = _robot(0.0, 0.5 * COURSE_MIN_SPEED / 10.0, 0.0)
    cmp = _compare(_vehicle(q, 1.0), T, q)
    assert cmp["course_rms_rad"] is None and cmp["course_poses"] == 0
    assert cmp["heading_rms_rad"] == pytest.approx(1.0)


def test_the_report_shows_each_vehicles_course() -> None:
    from nhfleet.report.vehicles import vehicle_tables

    rows = vehicle_tables({"bridges": {"1": {"state": "done", "command": "track",
                                             "measured_vs_simulated": {
                                                 "position_rms_m": 0.08,
                                                 "course_rms_rad": 0.123}}}})
    table = rows[2].splitlines()
    assert "course RMS rad" in table[0].split(" | ")
    row = table[2].split(" | ")
    assert row[table[0].split(" | ").index("course RMS rad")] == "0.123"
