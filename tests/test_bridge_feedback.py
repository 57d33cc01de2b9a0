"""The loop closed through a vehicle: ``nhfleet run`` of the paper's Case 1 (law 22) in
realtime with robot 1 driven through a ``[[bridge]]`` on an emulated vehicle and its
measured pose fed back into its agent (``feedback = true``).

The fleet still converges, now on where robot 1's vehicle really is; the run summary holds
the bridge's figures and the measured-versus-simulated path.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import tomli_w
from config_helpers import load_toml
from runtime_helpers import REPO, fleet_command, free_port, kill_all, unique_prefix
from vehicles import PX4, PX4_HOLD, PX4_OFFBOARD, Vehicle

pytestmark = pytest.mark.fleet

DURATION_S = 20.0
TIME_SCALE = 2.0


def _config(tmp, vehicle_port: int) -> object:
    data = load_toml("paper-case1-eq22")
    data["scenario"]["duration_s"] = DURATION_S
    data["runtime"] = {"clock": "realtime", "time_scale": TIME_SCALE}
    data["bridge"] = [{
        "robot": 1, "mavlink": f"tcp:127.0.0.1:{vehicle_port}", "profile": "px4",
        "arm": True, "feedback": True, "scale_m_per_m": 0.5, "max_speed_m_s": 2.0,
        "max_yaw_rate_rad_s": 2.0, "rate_hz": 20.0, "ready_timeout_s": 20.0,
    }]
    path = tmp / "case1-bridged.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def test_case1_with_robot1_bridged_and_fed_back_converges(tmp_path) -> None:
    vport, port, prefix = free_port(), free_port(), unique_prefix("bridged")
    cfg = _config(tmp_path, vport)
    out = tmp_path / "run"
    with Vehicle(vport, PX4, ekf_delay_s=0.5) as v:
        try:
            proc = subprocess.run(fleet_command(cfg, out, port, prefix, "--quiet"), cwd=REPO,
                                  capture_output=True, text=True, timeout=120)
        finally:
            kill_all(prefix, f"127.0.0.1:{port}")
    logs = "\n".join(p.read_text()[-3000:] for p in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stdout + proc.stderr + logs
    assert not v.errors
    s = json.loads((out / "summary.json").read_text())
    b = s["bridges"]["1"]
    # the vehicle was driven: offboard, armed, setpoints streamed, and it moved
    assert v.first_mode_after(PX4_OFFBOARD, 0) is not None, logs
    assert len(v.accepted()) > 100
    travelled = sum(np.hypot(b2.north - a.north, b2.east - a.east)
                    for a, b2 in zip(v.track, v.track[1:], strict=False))
    assert travelled > 0.3, travelled  # ~1-2 m normally (robot 1 at scale 0.5)
    # the agent took the measured pose, and the recorded path is the vehicle's
    agent = s["agents"]["1"]
    # (at 20 Hz over ~8 s of driving ~160 poses; fewer on a loaded machine)
    assert agent["feedback"]["applied"] >= 20, agent["feedback"]
    cmp = b["measured_vs_simulated"]
    # within the 0.3 m RMS: the pose draws the robot with a time constant (3 s) on
    # a leash (0.05 m; 0.1 simulated m at scale 0.5), not at once (measured 0.06-0.11)
    assert cmp["poses"] >= 40 and cmp["position_rms_m"] < 0.3, cmp
    assert b["stream"]["setpoints"] > 100 and b["safety"]["watchdog_stops"] == 0, b
    # and the fleet converges: law (22) drives every z to zero. z1 = theta - rho (1 - cos t)
    # makes every heading track an oscillating reference; the vehicle's yaw lag (0.2 s wall,
    # 0.4 s simulated at time_scale 2) leaves robot 1 a bounded z1 residual (~0.1-0.3 over a
    # 40 s run) while z2..z5 go on to zero (2e-3 at 40 s; docs/bridge.md)
    traj = np.load(out / "trajectory.npz")
    z = traj["z"]
    start = np.abs(z[0]).max()
    assert np.abs(z[-1, :, 1:]).max() < 0.3 and np.abs(z[-1, :, 1:]).max() < 0.1 * start, \
        z[-1]
    assert np.abs(z[-1, :, 0]).max() < 0.5, z[-1]
    assert "bridge_pose_1" in traj.files and traj["bridge_pose_1"].shape[1] == 4
    assert (out / "bridge-1.tlog").stat().st_size > 10_000
    # the pose was asked for at 20 Hz (MAV_CMD_SET_MESSAGE_INTERVAL, 511)
    asked = {(c.params[0], c.params[1]) for c in v.commands if c.command == 511}
    assert {(32.0, 50000.0), (30.0, 50000.0)} <= asked, asked
    # the run's end stopped the vehicle: the robot's last sample, then HOLD
    log = (out / "logs" / "bridge-1.log").read_text()
    assert "done: the robot's last sample" in log and "vehicle in HOLD" in log, log
    assert v.mode == PX4_HOLD
