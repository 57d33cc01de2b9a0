"""Defects 2-8 of issue 17, each as the real ArduRover SITL showed it, against the emulated
Rover of tests/vehicles.py (written to the same facts) or the command line.

2. a STATUSTEXT burst read in one poll was relayed as its first line only;
3. the driving status kept saying "disarmed: arming (--arm)" while the vehicle was armed;
4. ``summary.json`` -> ``bridges`` missed the final stop and its confirmation;
5. the default ``.tlog`` landed in the current folder;
6. after a stall the bridge drove late (catch-up) states;
7. ``nhfleet bridge`` defaulted to lockstep and then refused it;
8. serial links could not work (pyserial missing), a dead bridge left the run "complete"
   with ``bridges: null``, and a bad link string passed ``nhfleet check``;

and what the real SITL showed later: a fresh SITL's accelerometers are uncalibrated, its
pre-arm check fails for good ("PreArm: 3D Accel calibration needed" every 30 s) and it never
arms; the bridge waited, as it must, but said only "waiting for the pre-arm checks to pass",
and when the run ended its final status said ``done`` (0 setpoints, not failed).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w
from bridge_helpers import CONFIG, FakeFleet, command_for, finish, start_bridge, wait_for
from config_helpers import load_toml
from nhfleet.net.wire import Stop
from runtime_helpers import NHFLEET, REPO, fleet_command, free_port, kill_all, unique_prefix
from vehicles import GUIDED, HOLD, ROVER, Vehicle

mavutil = __import__("vehicles").mavutil


@pytest.fixture
def fleet(request):
    f = FakeFleet(request.node.name[:20])
    yield f
    f.close()


# ------------------------------------------------------------------ 2, 3
@pytest.mark.fleet
def test_a_statustext_burst_is_relayed_whole_and_the_status_says_armed(fleet, tmp_path
                                                                       ) -> None:
    with Vehicle(free_port(), ROVER, ekf_delay_s=1.0, refuse_arming=1) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: v.armed and len(v.accepted()) > 10, 25, "armed, driving", proc)
            armed_at = time.time()
            wait_for(lambda: any(s["phase"] == "driving" for s in fleet.statuses[-3:])
                     and len(fleet.statuses) > 3 and time.time() > armed_at + 2.5, 10,
                     "statuses after arming", proc)
            status = fleet.statuses[-1]
        finally:
            out = finish(proc)
    # 2: every line of each burst (three within 0.01 s on SITL; two PreArm lines)
    for line in ("EKF3 IMU0 is using GPS", "EKF3 IMU1 is using GPS", "AHRS: EKF3 active",
                 "PreArm: Accels/Gyros inconsistent", "PreArm: Compass not healthy"):
        assert f"vehicle says: {line}" in out, (line, out)
    # 3: what happened last: armed, not "arming"
    assert status["vehicle"]["armed"] is True
    assert status["detail"] == "GUIDED, armed", status["detail"]


# ------------------------------------------------------------------ 6
@pytest.mark.fleet
def test_late_states_after_a_stall_are_never_driven(fleet, tmp_path) -> None:
    with Vehicle(free_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            wait_for(lambda: len(v.accepted()) > 10, 20, "driving", proc)
            fleet.publishing.clear()  # the agent stalls (SIGSTOP) ...
            time.sleep(2.0)
            fleet.lag = 1.5  # ... and resumes: its catch-up states, 1.5 s behind the clock
            t_late = time.time()
            fleet.publishing.set()
            time.sleep(1.5)
            fleet.lag = 0.0  # caught up: on time again
            t_on_time = time.time()
            wait_for(lambda: any(s.tw > t_on_time and s.vx > 0 for s in v.accepted()), 10,
                     "driving again once on time", proc)
            wait_for(lambda: fleet.statuses[-1]["fleet"]["late_states"] > 20, 5,
                     "late states counted", proc)
        finally:
            out = finish(proc)
    driven_late = [s for s in v.setpoints if t_late + 0.05 < s.tw < t_on_time and s.vx != 0]
    assert not driven_late, (len(driven_late), out)
    assert "stale" in out


# ------------------------------------------------------------------ 7
@pytest.mark.fleet
def test_a_bridge_on_a_paper_config_runs_realtime_and_says_so(fleet, tmp_path) -> None:
    """docs/bridge.md's usage, as written, on a paper scenario (which says lockstep)."""
    with Vehicle(free_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm", clock=False)
        try:
            wait_for(lambda: len(v.accepted()) > 5 and v.mode == GUIDED, 20, "driving", proc)
        finally:
            out = finish(proc)
    assert "clock realtime (the scenario says" in out, out
    refused = subprocess.run([sys.executable, "-m", "nhfleet.bridge.process", str(CONFIG),
                              "--robot", "1", "--mavlink", "tcp:127.0.0.1:1", "--clock",
                              "lockstep"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--clock lockstep" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr


# ------------------------------------------------------------------ 5
def test_the_default_tlog_goes_beside_the_run_or_under_runs(tmp_path, monkeypatch) -> None:
    from nhfleet.bridge.options import default_tlog

    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(tlog=None, out=None)
    path = default_tlog(args, 3)
    assert path.is_absolute() and path.parent == tmp_path / "runs", path
    assert path.name.startswith("bridge-3-") and path.suffix == ".tlog"
    args = argparse.Namespace(tlog=None, out=str(tmp_path / "run"))
    assert default_tlog(args, 3) == tmp_path / "run" / "bridge-3.tlog"
    args = argparse.Namespace(tlog="x.tlog", out=str(tmp_path / "run"))
    assert default_tlog(args, 3) == tmp_path / "x.tlog"


# ------------------------------------------------------------------ 8
@pytest.mark.parametrize("link, needle", [
    ("bogus", "must be a pymavlink connection string"),
    ("tcp:127.0.0.1", "needs HOST:PORT"),
    ("udpin:0.0.0.0:99999", "needs HOST:PORT"),
    ("/dev/ttyUSB0,fast", "baud rate"),
    ("a:1", "must be a pymavlink connection string"),
])
def test_nhfleet_check_refuses_a_bad_link(tmp_path, link, needle) -> None:
    data = load_toml("paper-case1-eq22")
    data["bridge"] = [{"robot": 1, "mavlink": link}]
    path = tmp_path / "bad-link.toml"
    path.write_text(tomli_w.dumps(data))
    proc = subprocess.run([*NHFLEET, "check", str(path)], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode != 0, proc.stdout
    assert "[[bridge]] #1 mavlink" in proc.stderr and needle in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_good_links_pass_and_serial_links_can_be_opened() -> None:
    from nhfleet.net.config.bridge import link_error

    for link in ("tcp:127.0.0.1:5760", "udpin:0.0.0.0:14550", "udpout:10.0.0.2:14550",
                 "/dev/ttyUSB0,57600", "/dev/serial/by-id/usb-radio", "COM3,115200"):
        assert link_error(link) is None, link
    import serial  # pyserial: pymavlink opens serial ports with it

    assert serial.Serial is not None


def _case1(tmp_path: Path, links: list[tuple[int, str]], duration: float) -> Path:
    data = load_toml("paper-case1-eq22")
    data["scenario"]["duration_s"] = duration
    data["runtime"] = {"clock": "realtime"}
    data["bridge"] = [{"robot": r, "mavlink": m, "arm": True, "command": "velocity",
                       "ready_timeout_s": 20.0} for r, m in links]
    path = tmp_path / "case1-bridges.toml"
    path.write_text(tomli_w.dumps(data))
    return path


@pytest.mark.fleet
def test_the_summary_holds_the_final_stop_and_a_dead_bridge_is_failed(tmp_path) -> None:
    """4 and 8: robot 1's bridge drives an emulated Rover to the end of the run: the summary
    has its final stop, HOLD confirmed, and as many setpoints as its .tlog; robot 2's bridge
    names a serial device that is not there: it dies, and the summary says it failed."""
    vport, port, prefix = free_port(), free_port(), unique_prefix("defects")
    cfg = _case1(tmp_path, [(1, f"tcp:127.0.0.1:{vport}"), (2, "/dev/ttyNHTEST0,57600")], 8.0)
    out = tmp_path / "run"
    with Vehicle(vport, ROVER, ekf_delay_s=0.3) as v:
        try:
            proc = subprocess.run(fleet_command(cfg, out, port, prefix, "--quiet"), cwd=REPO,
                                  capture_output=True, text=True, timeout=180)
        finally:
            kill_all(prefix, f"127.0.0.1:{port}")
    logs = "\n".join(p.read_text()[-2000:] for p in sorted((out / "logs").glob("bridge-*.log")))
    assert proc.returncode == 0, proc.stdout + proc.stderr + logs
    s = json.loads((out / "summary.json").read_text())
    b1, b2 = s["bridges"]["1"], s["bridges"]["2"]
    assert b1["state"] == "done" and b1["final"] is True and b1["failed"] is False, b1
    assert b1["stop"]["cause"] == "end" and b1["stop"]["phase"] == "held", b1["stop"]
    assert b1["safety"]["hold_confirmed"] is True and b1["phase"] == "done"
    assert v.first_mode_after(HOLD, 0) is not None
    # every setpoint the vehicle got is in the summary's count (the stop's zeros included)
    sent = len(v.setpoints)
    assert b1["stream"]["setpoints"] + b1["stream"]["zero_setpoints"] == sent, (b1["stream"],
                                                                                sent)
    tlog = mavutil.mavlink_connection(str(out / "bridge-1.tlog"))
    in_tlog = 0
    while tlog.recv_match(type="SET_POSITION_TARGET_LOCAL_NED") is not None:
        in_tlog += 1
    assert in_tlog == sent
    # the serial bridge: a one-line error naming the link, and failed in the summary
    log2 = (out / "logs" / "bridge-2.log").read_text()
    assert "ttyNHTEST0" in log2 and "No module named" not in log2 and "Traceback" not in log2
    assert b2["state"] == "failed" and b2["failed"] is True, b2


# ------------------------------------------------------------------ the real SITL: pre-arm
CHECK = "3D Accel calibration needed"


@pytest.mark.fleet
def test_a_vehicle_that_never_passes_pre_arm_is_named_and_fails_the_bridge(fleet, tmp_path
                                                                          ) -> None:
    with Vehicle(free_port(), ROVER, ekf_delay_s=0.5, prearm_failure=CHECK,
                 prearm_every_s=1.0) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            # the waiting status names the failing check in the vehicle's words
            wait_for(lambda: any(CHECK in (s.get("detail") or "") for s in fleet.statuses),
                     20, "a waiting status naming the failing check", proc)
            waiting = next(s for s in fleet.statuses if CHECK in (s.get("detail") or ""))
            assert waiting["state"] == "waiting", waiting
            assert any(CHECK in w for w in waiting["waiting_for"]), waiting
            fleet.session.put(fleet.keys.control_stop, Stop(reason="end of run").to_wire())
            proc.wait(20)
        finally:
            out = finish(proc)
    assert not v.armed and not v.accepted() and not [c for c in v.commands if c.command == 400], out
    final = fleet.statuses[-1]
    assert final["state"] == "error", (final, out)
    assert "never ready" in final["detail"] and CHECK in final["detail"], final["detail"]
    assert any("never ready" in e for e in final["errors"]), final
    assert proc.returncode == 1, out
    assert f'the vehicle says "PreArm: {CHECK}"' in out and "Traceback" not in out, out
