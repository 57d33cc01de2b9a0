"""The MAVLink bridge process against the emulated vehicles of tests/vehicles.py.

Each test runs one real bridge process (``python -m nhfleet.bridge.process``), a Zenoh router (this
process's session in router mode) on which the test publishes robot 1's states as its agent
would, and one emulated vehicle in a thread; it asserts on what the vehicle received and
did: mask, frame, rate, signs, clamping, scaling, the watchdog stop, the latched emergency
stop, the geofence, signing, PX4's offboard rules, and the .tlog.
"""

from __future__ import annotations

import itertools
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import vehicles
from bridge_helpers import (
    CONFIG,
    MAV,
    FakeFleet,
    closed_form,
    command_for,
    finish,
    speed_at,
    start_bridge,
    wait_for,
)
from nhfleet.net.wire import Estop, State
from runtime_helpers import REPO, free_port
from vehicles import GUIDED, HOLD, PX4, PX4_HOLD, PX4_OFFBOARD, ROVER, Vehicle

pytestmark = pytest.mark.fleet  # every test runs a bridge process


def _port() -> int:
    return free_port()


@pytest.fixture
def fleet(request):
    f = FakeFleet(request.node.name[:20])
    yield f
    f.close()


# ------------------------------------------------------------------ ArduPilot Rover
def test_rover_waits_for_ekf_then_guided_mask_frame_signs_rate_and_watchdog(fleet, tmp_path
                                                                           ) -> None:
    q, nu = command_for(0.8, 0.3)
    fwd, left, yaw = closed_form(q, nu)
    assert abs(fwd - 0.8) < 1e-9 and abs(left) < 1e-9 and abs(yaw - 0.3) < 1e-9
    with Vehicle(_port(), ROVER, ekf_delay_s=1.5) as v:
        fleet.command(q, nu)
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: len(v.accepted()) >= 35, 25, "35 accepted setpoints", proc)
            wait_for(lambda: len(v.gcs_heartbeats) >= 4, 5, "GCS heartbeats", proc)
            # the agent dies: the states stop
            fleet.publishing.clear()
            time.sleep(0.05)
            last_state = fleet.last_put
            wait_for(lambda: v.first_mode_after(HOLD, last_state) is not None, 6, "HOLD", proc)
            time.sleep(0.5)
        finally:
            out = finish(proc)
    ready_at = v.t0 + v.ekf_delay_s
    arms = [c for c in v.commands if c.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM]
    # never asked to arm before the EKF and pre-arm were good, and never refused
    assert arms and all(c.tw >= ready_at for c in arms), out
    assert all(c.result == MAV.MAV_RESULT_ACCEPTED for c in arms)
    modes = [c for c in v.commands if c.command == MAV.MAV_CMD_DO_SET_MODE]
    assert modes[0].params[:2] == (1.0, float(GUIDED))
    driving = [s for s in v.accepted() if s.tw < last_state and abs(s.vx) > 0]
    assert len(driving) >= 25
    for s in driving:
        assert s.frame == MAV.MAV_FRAME_BODY_NED and s.type_mask == 1511
        assert s.vy == 0.0 and s.vz == 0.0
        assert s.vx == pytest.approx(0.8, abs=1e-6)  # forward
        assert s.yaw_rate == pytest.approx(-0.3, abs=1e-6)  # CCW theta_dot -> NED yaw rate
    gaps = [b.tw - a.tw for a, b in itertools.pairwise(driving)]
    assert statistics.median(gaps) == pytest.approx(0.1, abs=0.02)  # 10 Hz
    hb = v.gcs_heartbeats
    assert statistics.median(b - a for a, b in itertools.pairwise(hb)) == \
        pytest.approx(1.0, abs=0.1)
    # what the vehicle did: speed towards 0.8 m/s, turning clockwise seen from above (NED
    # yaw decreasing) at ~95 % of the rate
    moving = [p for p in v.track if p.tw < last_state and p.armed and p.mode == GUIDED]
    assert max(p.speed for p in moving) > 0.7
    assert moving[-1].yaw_rate == pytest.approx(-0.95 * 0.3, abs=0.02)
    # watchdog: zero velocity within 0.5 s of the last state, streamed until the vehicle
    # stands still, then HOLD; never a stale command
    stale_at = last_state + 0.2
    hold_at = v.first_mode_after(HOLD, last_state)
    zero = [s for s in v.setpoints if s.tw > last_state and s.vx == 0.0]
    assert zero and zero[0].tw - last_state < 0.5, zero[:1]
    after = [s for s in v.setpoints if s.tw > stale_at + 0.02]
    assert all(s.vx == 0.0 and s.yaw_rate == 0.0 for s in after), after[:3]
    assert hold_at is not None and speed_at(v, hold_at) < 0.06, speed_at(v, hold_at)
    braking = [s for s in zero if s.tw < hold_at]
    assert len(braking) >= 8, len(braking)  # at the stream rate while it brakes
    # the .tlog holds both directions and mavlogdump reads it
    tlog = tmp_path / "bridge-1.tlog"
    dump = subprocess.run([sys.executable, str(Path(sys.executable).parent / "mavlogdump.py"),
                           "--types", "HEARTBEAT,SET_POSITION_TARGET_LOCAL_NED", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    assert "SET_POSITION_TARGET_LOCAL_NED" in dump.stdout and "HEARTBEAT" in dump.stdout
    assert "waiting for" in out and "EKF" in out, out


def test_rover_not_ready_is_never_armed_or_driven_and_says_what_it_waits_for(fleet, tmp_path
                                                                            ) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=1e9) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm", "--ready-timeout", "3")
        try:
            code = proc.wait(15)
        finally:
            out = finish(proc)
    assert code == 1, out
    assert not [c for c in v.commands if c.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM]
    assert not v.setpoints
    assert "EKF_STATUS_REPORT flag 0x10" in out and "pre-arm" in out, out
    assert fleet.statuses and "0x10" in fleet.statuses[-1]["detail"]


def test_rover_clamps_keep_curvature_scale_applies_lateral_is_reported(fleet, tmp_path
                                                                      ) -> None:
    # a command far beyond the limits (nu1 ~ hundreds of rad/s, as near the singular sets)
    q, nu = command_for(40.0, 30.0)
    q = (*q[:3], q[3] + 0.3, q[4])  # and with a lateral part
    fwd, left, yaw = closed_form(q, nu)
    assert abs(left) > 1.0
    with Vehicle(_port(), ROVER, ekf_delay_s=0.5) as v:
        fleet.command(q, nu)
        proc = start_bridge(fleet, v, tmp_path, "--arm", "--scale", "0.5", "--max-speed",
                            "0.7", "--max-yaw-rate", "0.4")
        try:
            wait_for(lambda: len(v.accepted()) >= 15, 20, "setpoints", proc)
            wait_for(lambda: fleet.statuses and fleet.statuses[-1].get("stream", {}).get(
                "setpoints", 0) >= 10, 5, "a status with figures", proc)
            s = v.accepted()[-1]
        finally:
            out = finish(proc)
    # curvature kept: sent yaw / sent speed = commanded yaw / commanded (scaled) forward
    # (a Rover drops the lateral part first: its speed is the forward one alone)
    k = min(0.7 / abs(0.5 * fwd), 0.4 / abs(yaw))
    assert k < 0.05
    assert s.vx == pytest.approx(0.5 * fwd * k, rel=1e-6), out
    assert s.yaw_rate == pytest.approx(-yaw * k, rel=1e-6)
    assert s.vy == 0.0
    assert abs(s.vx) <= 0.7 + 1e-6 and abs(s.yaw_rate) <= 0.4 + 1e-6  # float32
    st = fleet.statuses[-1]["stream"]
    assert st["clamped_fraction"] == pytest.approx(1.0)
    assert st["lateral_unfollowed_max_m_s"] == pytest.approx(0.5 * abs(left), rel=1e-6)
    assert st["diff_speed_max_m_s"] > 1.0 and st["diff_yaw_rate_max_rad_s"] > 10.0


def test_estop_is_latched_until_cleared(fleet, tmp_path) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.5) as v:
        fleet.command(*command_for(0.6, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: len(v.accepted()) >= 10, 20, "driving", proc)
            t_stop = time.time()
            fleet.estop(True)
            wait_for(lambda: v.first_mode_after(HOLD, t_stop) is not None, 5, "HOLD", proc)
            hold_at = v.first_mode_after(HOLD, t_stop)
            time.sleep(1.0)  # states keep coming: the latch holds
            t_clear = time.time()
            assert v.mode == HOLD
            fleet.estop(False)
            wait_for(lambda: any(s.tw > t_clear and s.vx > 0 for s in v.accepted()), 6,
                     "driving again after the clear", proc)
        finally:
            out = finish(proc)
    assert speed_at(v, hold_at) < 0.06, out  # HOLD only once it stood still
    during = [s for s in v.setpoints if t_stop + 0.05 < s.tw < t_clear]
    assert all(s.vx == 0.0 and s.yaw_rate == 0.0 for s in during)
    # zero setpoints at the stream rate (10 Hz) while latched, HOLD or not
    assert len([s for s in during if s.tw > hold_at + 0.1]) >= 7, len(during)
    assert all(p.mode == HOLD for p in v.track if hold_at + 0.05 < p.tw < t_clear)


@pytest.mark.parametrize("fence", [("--geofence-circle", "0", "0", "3.0"),
                                   ("--geofence-polygon", "-3,-3 3,-3 3,3 -3,3")])
def test_geofence_stops_the_vehicle_before_it_leaves(fleet, tmp_path, fence) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.5) as v:
        fleet.command(*command_for(1.0, 0.01))
        proc = start_bridge(fleet, v, tmp_path, "--arm", "--max-speed", "1.5", *fence)
        try:
            wait_for(lambda: v.mode == HOLD, 25, "HOLD at the geofence", proc)
            time.sleep(1.5)  # let it coast to a stop
        finally:
            out = finish(proc)
    far = max(math.hypot(p.north, p.east) for p in v.track)
    assert 0.8 < far < 3.0, (far, out)
    assert "geofence" in out


# ------------------------------------------------------------------ signing
def _key(tmp: Path, byte: int) -> tuple[Path, bytes]:
    key = bytes(range(byte, byte + 32))
    path = tmp / f"key{byte}.hex"
    path.write_text(key.hex() + "\n")
    return path, key


def test_signing_outgoing_signed_incoming_unsigned_and_wrong_rejected(fleet, tmp_path
                                                                     ) -> None:
    path, key = _key(tmp_path, 1)
    with Vehicle(_port(), ROVER, ekf_delay_s=0.5, signing_key=key, rogue_every_s=0.5) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm", "--signing-key", str(path))
        try:
            wait_for(lambda: len(v.accepted()) >= 10 and v.rogue_sent >= 6, 20,
                     "signed driving", proc)
            wait_for(lambda: fleet.statuses and fleet.statuses[-1]["signing"][
                "rejected_incoming"] >= 4, 5, "rejections counted", proc)
        finally:
            out = finish(proc)
    assert v.rejected == 0  # every message of the bridge was signed with the key
    assert "ROGUE" not in out  # never relayed: rejected before it reached the bridge
    assert fleet.statuses[-1]["signing"]["enabled"] is True


def test_signing_with_the_wrong_key_drives_nothing(fleet, tmp_path) -> None:
    path, _ = _key(tmp_path, 1)
    _, other = _key(tmp_path, 100)
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3, signing_key=other) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm", "--signing-key", str(path),
                            "--ready-timeout", "3")
        try:
            proc.wait(15)
        finally:
            out = finish(proc)
    assert v.rejected > 0 and not v.setpoints and not v.commands
    assert "a HEARTBEAT from the vehicle" in out
    assert fleet.statuses[-1]["signing"]["rejected_incoming"] > 0


# ------------------------------------------------------------------ PX4
def test_px4_streams_before_offboard_local_ned_lateral_honoured(fleet, tmp_path) -> None:
    q, nu = command_for(0.6, 0.25)
    q = (*q[:3], q[3] + 0.4, q[4])  # a lateral part, which a holonomic base follows
    fwd, left, yaw = closed_form(q, nu)
    with Vehicle(_port(), PX4, ekf_delay_s=0.5, yaw0=0.7) as v:
        fleet.command(q, nu)
        # the robot's own velocity and yaw rate as they are: the px4 profile's heading and
        # position holds off (the fleet here is one fixed state the vehicle drives away from)
        proc = start_bridge(fleet, v, tmp_path, "--profile", "px4", "--arm", "--rate", "5",
                            "--max-speed", "2", "--max-yaw-rate", "1", "--heading-gain", "0",
                            "--position-gain", "0")
        try:
            wait_for(lambda: v.mode == PX4_OFFBOARD and v.armed, 20, "offboard, armed", proc)
            time.sleep(2.0)
            fleet.publishing.clear()
            t_last = fleet.last_put
            wait_for(lambda: v.mode == PX4_HOLD, 6, "HOLD", proc)
        finally:
            out = finish(proc)
    first = v.setpoints[0].tw
    offboard = [c for c in v.commands if c.command == MAV.MAV_CMD_DO_SET_MODE
                and c.params[1] == 6.0]
    assert offboard and offboard[0].tw - first > 1.0, out  # streamed for > 1 s first
    hold_at = v.first_mode_after(PX4_HOLD, t_last)
    zeros = [s for s in v.setpoints if s.tw > t_last and s.vx == 0.0 and s.vy == 0.0]
    assert zeros and zeros[0].tw - t_last < 0.5 and speed_at(v, hold_at) < 0.06
    sent = [s for s in v.setpoints if s.tw < t_last and (s.vx or s.vy)]
    gaps = [b.tw - a.tw for a, b in itertools.pairwise(sent)]
    assert max(gaps) < 0.5 and statistics.median(gaps) == pytest.approx(0.2, abs=0.03)
    for s in sent[-5:]:
        assert s.frame == MAV.MAV_FRAME_LOCAL_NED and s.type_mask == 1479
        # the body velocity rotated by the vehicle's yaw: FRD (fwd, -left) -> NED
        yaw_v = next(p.yaw for p in reversed(v.track) if p.tw <= s.tw)
        back_fwd = math.cos(yaw_v) * s.vx + math.sin(yaw_v) * s.vy
        back_right = -math.sin(yaw_v) * s.vx + math.cos(yaw_v) * s.vy
        assert back_fwd == pytest.approx(fwd, abs=0.03)
        assert back_right == pytest.approx(-left, abs=0.03)
        assert s.yaw_rate == pytest.approx(-yaw, abs=1e-6)
    # the vehicle moved sideways as commanded: its velocity has a body-right component
    p = [p for p in v.track if p.tw < t_last][-1]
    right = -math.sin(p.yaw) * p.v_north + math.cos(p.yaw) * p.v_east
    assert right == pytest.approx(-left, abs=0.1)


# ------------------------------------------------------------------ more of the life cycle
def test_a_refused_arm_is_reported_and_retried_never_forced(fleet, tmp_path) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3, refuse_arming=1) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: v.armed and len(v.accepted()) > 5, 20, "armed", proc)
            wait_for(lambda: fleet.statuses[-1]["arming"]["refusals"], 4, "refusals", proc)
        finally:
            out = finish(proc)
    arms = [c for c in v.commands if c.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM]
    assert [c.result for c in arms] == [4, 0], arms
    assert all(c.params[0] == 1.0 for c in arms)  # a normal arm: checks never overridden
    assert all(c.params[1] == 0.0 for c in arms)  # (21196 in param2 would force it)
    assert "Accels/Gyros inconsistent" in out
    assert "Accels/Gyros inconsistent" in fleet.statuses[-1]["arming"]["refusals"][0]


def test_without_arm_the_bridge_waits_for_the_operator_and_never_arms(fleet, tmp_path
                                                                    ) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path)
        try:
            wait_for(lambda: v.mode == GUIDED and len(v.accepted()) > 10, 20, "streaming",
                     proc)
            assert not v.armed and all(p.speed == 0.0 for p in v.track)
            v.armed = True  # the operator arms it (a switch, a ground station)
            wait_for(lambda: v.track[-1].speed > 0.2, 5, "moving once armed", proc)
        finally:
            out = finish(proc)
    assert not [c for c in v.commands if c.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM]
    assert "waiting for the vehicle to be armed by its operator" in out


@pytest.mark.parametrize("takeover", ["mode", "disarm", "disarm-at-once"])
def test_a_pilot_taking_over_is_left_alone(fleet, tmp_path, takeover) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            if takeover == "disarm-at-once":
                # disarmed within a few ms of the arm's ACK, before any HEARTBEAT shows it
                # armed: the bridge must know from the ACK and not arm it again
                deadline = time.time() + 20
                while not v.armed and time.time() < deadline:
                    time.sleep(0.001)
            else:
                wait_for(lambda: v.armed and len(v.accepted()) > 10, 20, "driving", proc)
            t_manual = time.time()
            if takeover == "mode":
                v._set_mode(vehicles.MANUAL, t_manual)  # the pilot flips to MANUAL
            else:
                v.armed = False  # the pilot disarms it (a switch on the RC)
            wait_for(lambda: fleet.statuses[-1]["phase"] == "released", 4, "released", proc)
            time.sleep(1.5)
        finally:
            out = finish(proc)
    later = [c for c in v.commands if c.tw > t_manual and c.command in (
        MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_COMPONENT_ARM_DISARM)]
    assert not later, (later, out)  # never took GUIDED back, never re-armed
    # and stopped streaming once a HEARTBEAT could tell it (they come once a second)
    # (the first HEARTBEAT that shows the takeover: one sent at the very moment of the
    # switch may still carry the mode or arm state of before)
    told = next(t for t, mode, armed in v.heartbeats_sent if t > t_manual and (
        mode == vehicles.MANUAL if takeover == "mode" else not armed))
    assert not [s for s in v.setpoints if s.tw > told + 0.3], told - t_manual
    assert "without the bridge asking" in out
    assert not v.armed or takeover == "mode"


def test_estop_before_driving_keeps_the_vehicle_still(fleet, tmp_path) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: fleet.statuses and fleet.statuses[-1]["phase"] == "waiting-fleet",
                     20, "ready", proc)
            # the operator's command line (a process of its own, as in the field)
            subprocess.run([sys.executable, "-m", "nhfleet.bridge.estop", str(CONFIG), "--connect",
                            f"tcp/127.0.0.1:{fleet.port}", "--prefix", fleet.prefix,
                            "--reason", "hands off"], cwd=REPO, check=True, timeout=30)
            fleet.command(*command_for(0.5, 0.2))
            time.sleep(2.5)
        finally:
            out = finish(proc)
    assert not [s for s in v.setpoints if s.vx != 0.0], out
    assert not v.armed and fleet.statuses[-1]["safety"]["estop_engaged"] is True
    assert "EMERGENCY STOP: hands off" in out


def test_a_bridge_started_after_the_estop_obeys_it(fleet, tmp_path) -> None:
    """The latch outlives the put that engaged it: a bridge started (or restarted) later
    asks the running ones and keeps its vehicle still until the estop is cleared."""
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as first, \
            Vehicle(_port(), ROVER, ekf_delay_s=0.3) as late:
        a = start_bridge(fleet, first, tmp_path, "--arm")
        b = None
        try:
            wait_for(lambda: fleet.statuses and fleet.statuses[-1]["phase"] == "waiting-fleet",
                     20, "ready", a)
            fleet.session.put(fleet.keys.control_estop,
                              Estop(engaged=True, reason="hands off").to_wire())
            wait_for(lambda: fleet.statuses[-1]["safety"]["estop_engaged"] is True, 10,
                     "the estop", a)
            fleet.command(*command_for(0.5, 0.2))
            (tmp_path / "late").mkdir()
            b = start_bridge(fleet, late, tmp_path / "late", "--arm")
            time.sleep(6.0)  # ready after the EKF delay; without the latch it drives in ~1 s
            assert not [s for s in late.setpoints if s.vx != 0.0]
            assert not late.armed
            # cleared: the late one drives
            fleet.session.put(fleet.keys.control_estop,
                              Estop(engaged=False, reason="clear").to_wire())
            wait_for(lambda: any(s.vx != 0.0 for s in late.setpoints), 20, "driving", b)
        finally:
            out = finish(a) + (finish(b) if b is not None else "")
    assert "EMERGENCY STOP: hands off" in out


def _estop_tool(fleet: FakeFleet, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "nhfleet.bridge.estop", str(CONFIG), "--connect",
                           f"tcp/127.0.0.1:{fleet.port}", "--prefix", fleet.prefix, *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=60)


def test_the_emulator_holds_the_estop_for_bridges_not_yet_started(fleet, tmp_path) -> None:
    """No bridge runs when the operator engages the estop: the fleet's emulator holds the
    latch, a bridge started later obeys it, and the tool says who holds it."""
    from nhfleet.net.estop import ask_estop

    lone = _estop_tool(fleet, "--reason", "nobody home")
    assert lone.returncode == 1 and "no emulator or bridge holds it" in lone.stderr
    emulator = subprocess.Popen(
        [sys.executable, "-m", "nhfleet.net.emulator", str(CONFIG), "--connect",
         f"tcp/127.0.0.1:{fleet.port}", "--prefix", fleet.prefix, "--clock", "realtime"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    proc = None
    try:  # the emulator waits for its robots, holding the latch meanwhile
        engaged = None
        deadline = time.time() + 30
        while time.time() < deadline:
            engaged = _estop_tool(fleet, "--reason", "hands off")
            if engaged.returncode == 0:
                break
            time.sleep(0.5)  # the emulator is still starting
        assert engaged is not None and engaged.returncode == 0, engaged.stderr
        assert "latched by 1 fleet process" in engaged.stdout
        held = ask_estop(fleet.session, fleet.keys)
        assert [m.reason for m in held] == ["hands off"]
        with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
            fleet.command(*command_for(0.5, 0.2))
            proc = start_bridge(fleet, v, tmp_path, "--arm")
            wait_for(lambda: fleet.statuses and fleet.statuses[-1]["phase"] == "estop", 20,
                     "the bridge to take the latched estop", proc)
            again = _estop_tool(fleet, "--reason", "hands off")  # every holder answers
            assert again.returncode == 0 and "latched by 2 fleet processes" in again.stdout, \
                again.stdout + again.stderr
            time.sleep(2.0)  # ready after the EKF delay: without the latch it drives
            assert not [s for s in v.setpoints if s.vx != 0.0]
            cleared = _estop_tool(fleet, "--clear")
            assert cleared.returncode == 0, cleared.stderr
            assert ask_estop(fleet.session, fleet.keys) == []
            wait_for(lambda: any(s.vx != 0.0 for s in v.setpoints), 20, "driving", proc)
    finally:
        out = finish(proc) if proc is not None else ""
        emulator.terminate()
        emu_out, _ = emulator.communicate(timeout=20)
    assert "EMERGENCY STOP: hands off" in out
    assert "emergency stop engaged: hands off" in emu_out and "emergency stop cleared" \
        in emu_out, emu_out


def test_the_robots_last_sample_ends_the_bridge_with_the_vehicle_in_hold(fleet, tmp_path
                                                                       ) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: len(v.accepted()) > 10, 20, "driving", proc)
            fleet.publishing.clear()
            time.sleep(0.05)
            s = State(robot=1, seq=fleet.seq + 1, t=99.0, z=(0.0,) * 5, q=fleet.q,
                      zdot=(0.0,) * 5, u=(0.0,) * 3, nu=fleet.nu, last=True, tw=time.time())
            t_last = time.time()
            fleet.session.put(fleet.keys.state(1), s.to_wire())
            code = proc.wait(10)
        finally:
            out = finish(proc)
    assert code == 0, out
    hold_at = v.first_mode_after(HOLD, t_last)
    assert hold_at is not None and speed_at(v, hold_at) < 0.06, out
    final = fleet.statuses[-1]
    assert final["state"] == "done" and final["stop"]["cause"] == "end", final
    assert final["stop"]["phase"] == "held" and final["safety"]["hold_confirmed"] is True


def test_a_fleet_at_another_time_scale_is_refused(fleet, tmp_path) -> None:
    from nhfleet.net.wire import Go

    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: len(v.accepted()) > 5, 20, "driving", proc)
            t_go = time.time()
            fleet.session.put(fleet.keys.clock(1), Go(robot=1, clock="realtime",
                                                      t0_wall=t_go, time_scale=3.0).to_wire())
            code = proc.wait(10)
        finally:
            out = finish(proc)
    assert code == 1 and "time_scale 3" in out, out
    zeros = [s for s in v.setpoints if s.tw > t_go and s.vx == 0.0]
    assert zeros and zeros[0].tw - t_go < 0.5
    assert v.first_mode_after(HOLD, t_go) is not None


def test_a_lost_link_leaves_the_vehicle_to_its_own_3s_stop_then_reengages(fleet, tmp_path
                                                                        ) -> None:
    with Vehicle(_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.8, 0.1))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: v.armed and v.track[-1].speed > 0.6, 20, "driving", proc)
            t_down = time.time()
            last_sp = v.accepted()[-1].tw
            v.link_down.set()
            wait_for(lambda: fleet.statuses[-1]["phase"] == "link-lost", 6, "link-lost", proc)
            time.sleep(max(0.0, last_sp + 4.7 - time.time()))
            slow = next(p.speed for p in v.track if p.tw >= last_sp + 4.5)
            v.link_down.clear()
            t_up = time.time()
            wait_for(lambda: any(s.tw > t_up and s.vx > 0 for s in v.accepted()), 10,
                     "driving again", proc)
        finally:
            out = finish(proc)
    # the vehicle itself: drives on ~3 s, says so, stops (below 0.05 m/s at +4.5 s)
    said = [t for t, text in v.texts_sent if "target not received last 3secs" in text]
    assert said and 2.8 < said[0] - last_sp < 3.3, said
    assert slow < 0.05, slow
    assert "link-lost" in out and t_down < t_up
    at_up = next(p for p in v.track if p.tw >= t_up)
    assert at_up.mode == GUIDED and at_up.armed  # still armed and in GUIDED, as on SITL
