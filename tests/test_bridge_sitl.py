"""Opt-in: the bridge against a real ArduPilot Rover SITL (``NHFLEET_ARDUROVER=BINARY``,
marker ``sitl``).

No registry ships a SITL binary, so this test is skipped unless ``NHFLEET_ARDUROVER``
names one. SITL binds its MAVLink ports on 0.0.0.0, so everything runs in a network
namespace with only loopback (``unshare -rn``): this file re-runs itself inside it
(``--inner``), starts SITL (``--model rover``, TCP 5760 for the bridge, 5762 for a second
ground station that watches), a Zenoh router and robot 1's states (1 m/s forward, 0.3 rad/s,
as the notes measured), and the real bridge process with ``--arm``; it prints what the
watcher saw as JSON, which the test asserts on: the bridge waited for the EKF and pre-arm,
armed normally, drove in GUIDED, and when the states stopped **braked** the vehicle from
full speed (below 0.1 m/s within 1.6 s of the first zero setpoint, SITL's own figure 1.43 s)
and asked HOLD only once it stood still.

The second test runs two SITL instances (``-I0``, ``-I1``: TCP 5760 and 5770) and
``nhfleet run`` of paper Case 1 with robots 1 and 2 bridged (on 5762 and 5772, a watcher
on 5760 and 5770 boots them and waits for their EKF), ``command = "track"`` and
``feedback = "position"`` (scale 6, ``time_scale`` 0.25, 20 s, as tests/test_bridge_fleet.py
drives its emulated Rovers): both vehicles driven to the end and stopped, each measured
path within 0.3 m RMS of its robot's.

Each SITL gets :data:`VEHICLE_PARAMS` as its defaults (calibrated accelerometers, the
throttle tuned to its motor): without them it never arms, or overshoots and rolls back.
Run (about 3.5 minutes for both; the figures print with ``-s``)::

    NHFLEET_ARDUROVER=/path/to/ardurover pytest -q -s -m sitl tests/test_bridge_sitl.py
"""

from __future__ import annotations

import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.sitl, pytest.mark.fleet]

REPO = Path(__file__).resolve().parents[1]
BIN = os.environ.get("NHFLEET_ARDUROVER", "")
#: What a vehicle set up for the field holds, given to SITL as its defaults (the bridge
#: itself never touches parameters):
#:
#: * calibrated accelerometers: a fresh SITL's offsets are zero, which ArduPilot takes for
#:   "never calibrated": its pre-arm check says "PreArm: 3D Accel calibration needed" every
#:   30 s and it never arms (seen on the real SITL; any non-zero offset and scale pass);
#: * its throttle tuned to its motor: the SITL rover reaches 20 m/s at full throttle, so
#:   5 m/s takes ~25-30 % (CRUISE_SPEED 5, CRUISE_THROTTLE 30, with ATC_SPEED_P 0.1 and
#:   ATC_STR_RAT_FF 0.75: the values ArduPilot's own autotest runs its SITL rover with).
#:   The firmware's defaults (2 m/s at 50 %) feed forward 5x the throttle this motor
#:   needs: measured, it overshot a 1 m/s command to 1.56 m/s and after a stop rolled back
#:   at 0.2 m/s for seconds (HOLD only at the 3 s bound).
VEHICLE_PARAMS = {
    **{f"INS_ACC{n}{kind}_{axis}": value for n in ("", "2")
       for kind, value in (("OFFS", 0.001), ("SCAL", 1.001)) for axis in "XYZ"},
    "CRUISE_SPEED": 5.0, "CRUISE_THROTTLE": 30.0, "ATC_SPEED_P": 0.1,
    "ATC_STR_RAT_FF": 0.75}


def _start_sitl(binary: str, instance: int, work: Path, east_deg: float = 149.165230
                ) -> subprocess.Popen:
    """SITL ``-I instance`` (TCP 5760 + 10 instance, 5762 + 10 instance) in ``work``, set
    up as :data:`VEHICLE_PARAMS` says, its eeprom fresh."""
    work.mkdir(parents=True, exist_ok=True)
    defaults = work / "vehicle.parm"
    defaults.write_text("".join(f"{k} {v:g}\n" for k, v in VEHICLE_PARAMS.items()))
    return subprocess.Popen([binary, "--model", "rover", "--speedup", "1", f"-I{instance}",
                             "--defaults", str(defaults), "--home",
                             f"-35.363261,{east_deg:.6f},584,353"], cwd=work,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _connect(port: int, source_system: int, timeout: float = 60.0) -> Any:
    """A pymavlink TCP connection to ``port``, retried until SITL listens there (it opens
    5762 only once its first client came on 5760)."""
    from pymavlink import mavutil

    t0 = time.time()
    while True:
        try:
            return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}",
                                              source_system=source_system)
        except OSError:
            if time.time() - t0 > timeout:
                raise
            time.sleep(0.5)


def test_bridge_drives_a_real_ardurover_sitl() -> None:
    if not BIN:
        pytest.skip("NHFLEET_ARDUROVER does not name an ardurover SITL binary (no registry "
                    "ships one): set it to run the bridge against a real ArduPilot Rover")
    if not Path(BIN).is_file():
        pytest.fail(f"NHFLEET_ARDUROVER={BIN} is not a file")
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not available: cannot isolate SITL's 0.0.0.0 ports")
    proc = subprocess.run(["unshare", "-rn", sys.executable, __file__, "--inner", BIN],
                          capture_output=True, text=True, timeout=400, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print("real SITL, the braking stop:", json.dumps(  # the figures, with -s
        {k: v for k, v in r.items() if k not in ("texts", "bridge_log_tail")}))
    assert r["guided"] and r["armed"], r
    assert r["max_speed_m_s"] > 0.8, r
    assert r["zero_after_stale_s"] is not None and r["zero_after_stale_s"] < 0.5, r
    assert r["speed_at_stop_m_s"] > 0.8, r  # a stop from full speed
    assert r["below_0_1_after_s"] is not None and r["below_0_1_after_s"] < 1.6, r
    assert r["hold_asked_after_s"] is not None and \
        r["speed_at_hold_m_s"] < 0.06, r  # HOLD only once standing
    assert r["speed_5s_after_stop_m_s"] < 0.1, r
    assert r["arm_before_ready"] == 0, r


def _inner(binary: str) -> dict:
    """Inside the namespace: SITL, router, states, bridge, watcher; what happened."""
    sys.path.insert(0, str(REPO / "tests"))
    os.environ["MAVLINK20"] = "1"
    import zenoh
    from nhfleet.net.session import zenoh_config
    from nhfleet.net.wire import Keys, State

    subprocess.run(["ip", "link", "set", "lo", "up"], check=False)
    work = Path(tempfile.mkdtemp(prefix="sitl-"))
    sitl = _start_sitl(binary, 0, work)
    prefix, zport = "nhtest/sitl", 7460
    keys = Keys(prefix)
    session = zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{zport}"]))
    publishing = threading.Event()
    publishing.set()
    quit_ = threading.Event()
    last_put = [0.0]
    # beta1 = pi/2 - a, beta2 = pi/2 + a: forward = -2 l nu1 cos^2 a, yaw = nu1 sin 2a
    a = math.atan(-0.3 * 0.5 / 1.0)
    q = (0.0, 0.0, 0.0, math.pi / 2 - a, math.pi / 2 + a)
    nu = (0.3 / math.sin(2 * a), 0.0, 0.0)

    def states() -> None:
        # the state's own time is the wall clock's (the bridge judges freshness by it: a
        # t of seq x 0.02 s falls behind a loaded machine's sleeps and goes stale)
        seq, start = 0, time.time()
        while not quit_.is_set():
            if publishing.is_set():
                session.put(keys.state(1), State(
                    robot=1, seq=seq, t=time.time() - start, z=(0.0,) * 5, q=q,
                    zdot=(0.0,) * 5,
                    u=(0.0,) * 3, nu=nu, tw=time.time()).to_wire())
                last_put[0] = time.time()
                seq += 1
            time.sleep(0.02)

    threading.Thread(target=states, daemon=True).start()
    time.sleep(2.0)  # SITL listening on 5760
    bridge = subprocess.Popen([sys.executable, "-m", "nhfleet.bridge.process",
                               str(REPO / "configs" / "paper-case1-eq22.toml"), "--robot", "1",
                               "--mavlink", "tcp:127.0.0.1:5760", "--connect",
                               f"tcp/127.0.0.1:{zport}", "--prefix", prefix, "--clock",
                               "realtime", "--command", "velocity", "--arm", "--max-speed",
                               "1.5", "--ready-timeout",
                               "180", "--tlog", str(work / "bridge.tlog")], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watch = _connect(5762, 250)
    t0 = time.time()
    out = {"guided": False, "armed": False, "max_speed_m_s": 0.0,
           "speed_5s_after_stop_m_s": None, "texts": [], "arm_before_ready": 0}
    driving_since = stop_at = None
    speed = 0.0
    while time.time() - t0 < 300:
        m = watch.recv_match(blocking=True, timeout=0.2)
        now = time.time()
        if m is not None:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.type == 10:
                armed = bool(m.base_mode & 128)
                out["armed"] |= armed
                if m.custom_mode == 15:
                    out["guided"] = True
                    if armed and driving_since is None:
                        driving_since = now
            elif kind == "VFR_HUD":
                speed = float(m.groundspeed)
                if stop_at is None:
                    out["max_speed_m_s"] = max(out["max_speed_m_s"], speed)
            elif kind == "STATUSTEXT":
                out["texts"].append(m.text)
        if driving_since is not None and stop_at is None and now - driving_since > 12.0:
            publishing.clear()
            time.sleep(0.05)
            stop_at = last_put[0]
        if stop_at is not None and now - stop_at > 5.0:
            out["speed_5s_after_stop_m_s"] = speed
            break
    quit_.set()
    bridge.terminate()
    log = bridge.communicate(timeout=20)[0]
    sitl.terminate()
    sitl.wait(10)
    session.close()
    out.update(_stop_figures(work / "bridge.tlog", stop_at))
    out["bridge_log_tail"] = log[-2000:]
    return out


def _stop_figures(path: Path, stop_at: float | None) -> dict[str, Any]:
    """The stop's figures from the bridge's .tlog (the watcher sees heartbeats at 1 Hz
    only): the final stop's first zero setpoint, the speeds the vehicle reported
    (LOCAL_POSITION_NED at 20 Hz) from then on, the HOLD request; ``stop_at`` is when the
    states stopped (wall s)."""
    from pymavlink import mavutil

    out: dict[str, Any] = {}
    tlog = mavutil.mavlink_connection(str(path))
    refused = 0
    holds: list[float] = []
    setpoints: list[tuple[float, float]] = []  # (time, vx)
    speeds: list[tuple[float, float]] = []
    while True:
        m = tlog.recv_match(type=["COMMAND_LONG", "COMMAND_ACK", "LOCAL_POSITION_NED",
                                  "SET_POSITION_TARGET_LOCAL_NED"])
        if m is None:
            break
        ts = getattr(m, "_timestamp", 0.0)
        kind = m.get_type()
        if kind == "COMMAND_ACK" and m.command == 400 and m.result != 0:
            refused += 1
        elif kind == "LOCAL_POSITION_NED":
            speeds.append((ts, math.hypot(m.vx, m.vy)))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            setpoints.append((ts, float(m.vx)))
        elif kind == "COMMAND_LONG" and m.command == 176 and m.param2 == 4.0:
            holds.append(ts)
    # the stop is the final run of zero setpoints: a loaded machine can starve this
    # script's state thread for > 0.2 s while driving, which the watchdog rightly takes for
    # stale commands (a zero, then driving again on the next fresh state): those are
    # counted, not measured
    last_drive = max((t for t, vx in setpoints if vx != 0.0), default=None)
    zero_at = next((t for t, vx in setpoints if vx == 0.0 and last_drive is not None and
                    t > last_drive), None)
    hold_at = next((t for t in holds if zero_at is not None and t >= zero_at), None)
    out["stale_stops_while_driving"] = sum(
        1 for (_t0, a), (t1, b) in itertools.pairwise(setpoints)
        if a == 0.0 and b != 0.0 and last_drive is not None and t1 <= last_drive)

    def speed_at(tw: float | None) -> float | None:
        return next((v for t, v in speeds if t >= tw), None) if tw is not None else None

    out["zero_after_stale_s"] = None if zero_at is None or stop_at is None else \
        zero_at - stop_at
    out["speed_at_stop_m_s"] = speed_at(zero_at)
    below = next((t for t, v in speeds if zero_at is not None and t >= zero_at and v < 0.1),
                 None)
    out["below_0_1_after_s"] = None if below is None else below - zero_at
    out["hold_asked_after_s"] = None if hold_at is None or zero_at is None else hold_at - zero_at
    out["speed_at_hold_m_s"] = speed_at(hold_at)
    out["arm_before_ready"] = refused
    return out


def test_two_sitl_rovers_track_case1_with_position_feedback() -> None:
    if not BIN:
        pytest.skip("NHFLEET_ARDUROVER does not name an ardurover SITL binary")
    if not Path(BIN).is_file():
        pytest.fail(f"NHFLEET_ARDUROVER={BIN} is not a file")
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not available: cannot isolate SITL's 0.0.0.0 ports")
    proc = subprocess.run(["unshare", "-rn", sys.executable, __file__, "--inner-fleet", BIN],
                          capture_output=True, text=True, timeout=900, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print("real SITL, two vehicles: ready after", r["ready_after_s"], "s; the fleet's spread "
          "over the last period of omega", r.get("final_period_spread"))  # with -s
    for i, b in sorted(r["bridges"].items()):
        print(f"  bridge {i}: {b.get('state')}, {b.get('stream', {}).get('setpoints')} "
              f"setpoints, clamped {b.get('stream', {}).get('clamped_fraction')}, stop "
              f"{b.get('stop')}, path {b.get('measured_vs_simulated')}")
    assert r["returncode"] == 0, r
    for i in ("1", "2"):
        b = r["bridges"][i]
        assert b["state"] == "done" and b["command"] == "track", b
        assert b["stream"]["setpoints"] > 100, b["stream"]
        # braked and held: standing still, or at the 3 s bound below Rover's own stop speed
        # (ATC_STOP_SPEED, 0.1 m/s: its controller then zeroes the throttle as HOLD does,
        # and a stop begun slowly coasts the last 0.05 m/s; seen once, 0.051 m/s at 3 s)
        stop = b["stop"]
        assert stop["phase"] == "held", stop
        assert not stop["bound_reached"] or stop["speed_at_hold_m_s"] < 0.1, stop
        assert b["measured_vs_simulated"]["position_rms_m"] <= 0.3, b["measured_vs_simulated"]


def _wait_using_gps(ports: list[int], timeout: float) -> tuple[list[float | None], list]:
    """Watch each SITL on its first port (it boots when its first client connects there)
    until it says "EKF3 IMU0 is using GPS"; then 5 s more (pre-arm settles). Returns the
    seconds each took (None: not within ``timeout``) and the watchers' connections, to be
    kept open while the bridges drive on the second ports."""
    t0 = time.time()
    conns = [_connect(p, 240 + k) for k, p in enumerate(ports)]
    ready: list[float | None] = [None] * len(ports)
    while None in ready and time.time() - t0 < timeout:
        for k, c in enumerate(conns):
            m = c.recv_match(type="STATUSTEXT", blocking=False)
            if m is not None and "using GPS" in str(m.text) and ready[k] is None:
                ready[k] = time.time() - t0
        time.sleep(0.02)
    time.sleep(5.0)
    return ready, conns


def _inner_fleet(binary: str) -> dict:
    """Inside the namespace: two SITL instances and ``nhfleet run`` with two bridges."""
    import tomli_w

    sys.path.insert(0, str(REPO / "tests"))
    from config_helpers import load_toml

    subprocess.run(["ip", "link", "set", "lo", "up"], check=False)
    work = Path(tempfile.mkdtemp(prefix="sitl-fleet-"))
    # SITL -I k serves 5760 + 10 k (the watcher) and 5762 + 10 k (the bridge)
    sitls = [_start_sitl(binary, k, work / f"i{k}", 149.165230 + 0.0005 * k)
             for k in range(2)]
    # the fleet starts once both vehicles say their EKF uses GPS (~42 s on SITL), so that
    # they drive the robots' whole approach, not only the converged end
    ready, watchers = _wait_using_gps([5760 + 10 * k for k in range(2)], timeout=240.0)
    # the fleet as tests/test_bridge_fleet.py drives its emulated Rovers: scaled up (6
    # vehicle metres per simulated metre) and slowed down (time_scale 0.25) into a Rover's
    # envelope (0.5 rad/s, a turn radius of about a metre), the feedback's time constant
    # and leash the profile's (6 s, 1 m: at scale 2 and time_scale 0.5 the leash let the
    # robots run 0.30-0.33 m RMS from the SITL vehicles)
    data = load_toml("paper-case1-eq22")
    data["scenario"]["duration_s"] = 20.0
    data["runtime"] = {"clock": "realtime", "time_scale": 0.25}
    data["bridge"] = [{"robot": k + 1, "mavlink": f"tcp:127.0.0.1:{5762 + 10 * k}",
                       "profile": "ardupilot-rover", "command": "track",
                       "feedback": "position", "arm": True, "scale_m_per_m": 6.0,
                       "max_speed_m_s": 2.0, "max_yaw_rate_rad_s": 0.5, "rate_hz": 20.0,
                       "ready_timeout_s": 180.0, "stale_after_s": 0.5} for k in range(2)]
    cfg = work / "case1-sitl.toml"
    cfg.write_text(tomli_w.dumps(data))
    run = subprocess.run([sys.executable, "-c", "import sys; from nhfleet.cli import main; "
                          "sys.exit(main())", "run", str(cfg), "--out", str(work / "run"),
                          "--listen", "tcp/127.0.0.1:7461", "--quiet"], cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    for c in watchers:
        c.close()
    for p in sitls:
        p.terminate()
        p.wait(10)
    out = {"returncode": run.returncode, "stderr": run.stderr[-2000:], "bridges": {},
           "ready_after_s": ready}
    summary = work / "run" / "summary.json"
    if summary.is_file():
        got = json.loads(summary.read_text())
        out["bridges"] = got.get("bridges") or {}
        out["final_period_spread"] = got.get("final_period_spread")
    return out


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--inner":
    print(json.dumps(_inner(sys.argv[2])))
if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--inner-fleet":
    print(json.dumps(_inner_fleet(sys.argv[2])))
