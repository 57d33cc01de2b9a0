"""Opt-in: the bridge against a real ArduPilot Rover SITL (``NHFLEET_ARDUROVER=BINARY``).

No registry ships a SITL binary, so this test is skipped unless ``NHFLEET_ARDUROVER``
names one. SITL binds its MAVLink ports on 0.0.0.0, so everything runs in a network
namespace with only loopback (``unshare -rn``): this file re-runs itself inside it
(``--inner``), starts SITL (``--model rover``, TCP 5760 for the bridge, 5762 for a second
ground station that watches), a Zenoh router and robot 1's states (1 m/s forward, 0.3 rad/s,
as the notes measured), and the real bridge process with ``--arm``; it prints what the
watcher saw as JSON, which the test asserts on: the bridge waited for the EKF and pre-arm,
armed normally, drove in GUIDED, and stopped the vehicle (HOLD within 0.5 s) when the states
stopped.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sitl, pytest.mark.fleet]

REPO = Path(__file__).resolve().parents[1]
BIN = os.environ.get("NHFLEET_ARDUROVER", "")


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
    assert r["guided"] and r["armed"], r
    assert r["max_speed_m_s"] > 0.8, r
    assert r["hold_after_stale_s"] is not None and r["hold_after_stale_s"] < 0.5, r
    assert r["speed_5s_after_stop_m_s"] < 0.1, r
    assert r["arm_before_ready"] == 0, r


def _inner(binary: str) -> dict:
    """Inside the namespace: SITL, router, states, bridge, watcher; what happened."""
    sys.path.insert(0, str(REPO / "tests"))
    os.environ["MAVLINK20"] = "1"
    import zenoh
    from nhfleet.net.session import zenoh_config
    from nhfleet.net.wire import Keys, State
    from pymavlink import mavutil

    subprocess.run(["ip", "link", "set", "lo", "up"], check=False)
    work = Path(tempfile.mkdtemp(prefix="sitl-"))
    sitl = subprocess.Popen([binary, "--model", "rover", "--speedup", "1", "-I0",
                             "--home", "-35.363261,149.165230,584,353"], cwd=work,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    prefix, zport = "nhtest/sitl", 7460
    keys = Keys(prefix)
    session = zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{zport}"]))
    publishing = threading.Event()
    publishing.set()
    quit_ = threading.Event()
    last_put = [0.0]
    # beta1 = pi/2 - a, beta2 = pi/2 + a: forward = -2 l nu1 cos^2 a, yaw = nu1 sin 2a
    import math
    a = math.atan(-0.3 * 0.5 / 1.0)
    q = (0.0, 0.0, 0.0, math.pi / 2 - a, math.pi / 2 + a)
    nu = (0.3 / math.sin(2 * a), 0.0, 0.0)

    def states() -> None:
        seq = 0
        while not quit_.is_set():
            if publishing.is_set():
                session.put(keys.state(1), State(
                    robot=1, seq=seq, t=seq * 0.02, z=(0.0,) * 5, q=q, zdot=(0.0,) * 5,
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
                               "realtime", "--arm", "--max-speed", "1.5", "--ready-timeout",
                               "180", "--tlog", str(work / "bridge.tlog")], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watch = mavutil.mavlink_connection("tcp:127.0.0.1:5762", source_system=250)
    t0 = time.time()
    out = {"guided": False, "armed": False, "max_speed_m_s": 0.0, "hold_after_stale_s": None,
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
    # precise figures from the bridge's .tlog (the watcher sees heartbeats at 1 Hz only):
    # the HOLD request after the states stopped and the vehicle's acceptance of it
    tlog = mavutil.mavlink_connection(str(work / "bridge.tlog"))
    out["hold_after_stale_s"] = None
    refused = 0
    while True:
        m = tlog.recv_match(type=["COMMAND_LONG", "COMMAND_ACK"])
        if m is None:
            break
        ts = getattr(m, "_timestamp", 0.0)
        if m.get_type() == "COMMAND_ACK" and m.command == 400 and m.result != 0:
            refused += 1
        if stop_at is not None and ts > stop_at and m.get_type() == "COMMAND_ACK" and \
                m.command == 176 and m.result == 0 and out["hold_after_stale_s"] is None:
            out["hold_after_stale_s"] = ts - stop_at
    out["arm_before_ready"] = refused
    out["bridge_log_tail"] = log[-2000:]
    return out


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--inner":
    print(json.dumps(_inner(sys.argv[2])))
