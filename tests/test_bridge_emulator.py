"""The emulated Rover of tests/vehicles.py against what a real ArduRover SITL did
(../shared/notes/mavlink.md), driven by a plain pymavlink ground station (no bridge): the
emulator is only as good a counterpart as it is faithful to those figures."""

from __future__ import annotations

import math
import time

import pytest
import vehicles
from runtime_helpers import free_port
from vehicles import GUIDED, MANUAL, ROVER, Vehicle

mavutil = vehicles.mavutil
MAV = vehicles.mavlink


def _gcs(port: int):
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                      source_component=190)
    conn.wait_heartbeat(timeout=5)
    return conn


def _command(conn, cmd: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 0, cmd, 0, *p)
    ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
    assert ack is not None and ack.command == cmd
    return ack.result


def _setpoint(conn, mask: int = 1511, frame: int = 8, vx: float = 1.0, yaw_rate: float = 0.3
              ) -> None:
    conn.mav.set_position_target_local_ned_send(0, 1, 0, frame, mask, 0, 0, 0, vx, 0, 0,
                                                0, 0, 0, 0, yaw_rate)


def test_the_rover_emulator_behaves_as_the_sitl_did() -> None:
    with Vehicle(free_port(), ROVER, ekf_delay_s=2.5) as v:
        conn = _gcs(v.port)
        hb = conn.messages["HEARTBEAT"]
        assert hb.type == 10 and hb.autopilot == 3
        # arming refused before the EKF is good, with a STATUSTEXT
        assert _command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 4
        assert any("PreArm" in t for _tw, t in v.texts_sent)
        # a setpoint outside GUIDED is dropped silently
        _setpoint(conn)
        time.sleep(0.1)
        while v.mode != MANUAL:
            time.sleep(0.05)
        deadline = time.time() + 6
        while not v.ready and time.time() < deadline:
            time.sleep(0.05)
        assert _command(conn, MAV.MAV_CMD_DO_SET_MODE, 1, GUIDED) == 0
        assert _command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        # acceleration not masked: refused with "Ignoring ..."
        _setpoint(conn, mask=0b0000_1100_0111)
        time.sleep(0.1)
        assert any(t.startswith("Ignoring") and "ACC_IGNORE" in t for _tw, t in v.texts_sent)
        # the measured step: 1.0 m/s and 0.3 rad/s at 10 Hz for 6 s
        t0 = time.time()
        while time.time() - t0 < 6.0:
            _setpoint(conn)
            conn.recv_match(blocking=False)  # keep the socket drained
            time.sleep(0.1)
        deadline = max(s.tw for s in v.setpoints) + 4.7  # the stop, and 4.5 s after
        while time.time() < deadline:
            conn.recv_match(blocking=False)
            time.sleep(0.1)
        conn.close()
    first = next(s.tw for s in v.setpoints if s.accepted)
    assert [s.why for s in v.setpoints if not s.accepted][:2] == ["not in GUIDED",
                                                                 "acceleration not masked"]

    def at(dt: float):
        return next(p for p in v.track if p.tw >= first + dt)

    # SITL: 0.64 m/s after 1 s, 1.28 overshoot at 2 s, 1.00 +- 0.01 from ~4 s
    assert 0.55 < at(1.0).speed < 0.8
    peak = max(v.track, key=lambda p: p.speed if p.tw < first + 4 else 0)
    assert 1.15 < peak.speed < 1.35 and 1.6 < peak.tw - first < 2.4
    assert at(5.0).speed == pytest.approx(1.0, abs=0.05)
    # SITL: yaw rate ~0.28-0.29 rad/s (95 %), clockwise in NED for +0.3; radius ~3.5 m
    assert at(5.0).yaw_rate == pytest.approx(0.285, abs=0.01)
    assert at(5.5).speed / at(5.5).yaw_rate == pytest.approx(3.5, abs=0.25)
    # SITL: drives on 2.9 s after the last setpoint, says so, below 0.05 m/s at +4.5 s
    last = max(s.tw for s in v.setpoints)
    said = next(tw for tw, t in v.texts_sent if "target not received last 3secs" in t)
    assert 2.8 < said - last < 3.3
    assert next(p for p in v.track if p.tw >= last + 4.5).speed < 0.05
    assert math.isfinite(at(5.0).north)


@pytest.mark.parametrize("how", ["hold", "zeros"])
def test_hold_coasts_and_zero_setpoints_in_guided_brake(how: str) -> None:
    """SITL from 1.00 m/s: zero setpoint + HOLD at once -> < 0.1 m/s after 4.25 s (< 0.05
    after 5.44 s); zero setpoints streamed in GUIDED at 10 Hz -> < 0.1 after 1.43 s (< 0.05
    after 1.77 s). And a HEARTBEAT at once on the mode change."""
    with Vehicle(free_port(), ROVER, ekf_delay_s=0.3) as v:
        conn = _gcs(v.port)
        while not v.ready or v.mode != MANUAL:
            time.sleep(0.05)
        assert _command(conn, MAV.MAV_CMD_DO_SET_MODE, 1, GUIDED) == 0
        assert _command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        t0 = time.time()
        while time.time() - t0 < 6.0:  # 1 m/s, settled
            _setpoint(conn, yaw_rate=0.0)
            conn.recv_match(blocking=False)
            time.sleep(0.1)
        t_stop = time.time()
        _setpoint(conn, vx=0.0, yaw_rate=0.0)
        if how == "hold":
            conn.mav.command_long_send(1, 0, MAV.MAV_CMD_DO_SET_MODE, 0, 1, vehicles.HOLD,
                                       0, 0, 0, 0, 0)
        while time.time() - t_stop < 6.0:
            if how == "zeros":
                _setpoint(conn, vx=0.0, yaw_rate=0.0)
            conn.recv_match(blocking=False)
            time.sleep(0.1)
        conn.close()
    v1 = next(p.speed for p in v.track if p.tw >= t_stop)
    assert v1 == pytest.approx(1.0, abs=0.05)

    def below(x: float) -> float:
        return next(p.tw for p in v.track if p.tw >= t_stop and p.speed < x) - t_stop

    if how == "hold":
        assert 3.8 < below(0.1) < 4.6 and 5.0 < below(0.05) < 5.9, (below(0.1), below(0.05))
        hold_at = v.first_mode_after(vehicles.HOLD, t_stop)
        hb = next(t for t, mode, _armed in v.heartbeats_sent if t >= hold_at)
        assert hb - hold_at < 0.05  # at once, not at the next 1 Hz beat
    else:
        assert 1.25 < below(0.1) < 1.6 and 1.6 < below(0.05) < 1.95, (below(0.1), below(0.05))
