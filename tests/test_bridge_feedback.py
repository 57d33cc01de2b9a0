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
import tomli_w
from config_helpers import load_toml
from runtime_helpers import REPO, fleet_command, free_port, kill_all, unique_prefix
from vehicles import PX4, PX4_OFFBOARD, Vehicle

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
    assert travelled > 0.5, travelled
    # the agent took the measured pose, and the recorded path is the vehicle's
    agent = s["agents"]["1"]
    assert agent["feedback"]["applied"] > 50, agent
    cmp = b["measured_vs_simulated"]
    assert cmp["poses"] > 100 and cmp["position_rms_m"] < 0.1, cmp
    assert b["stream"]["setpoints"] > 100 and b["safety"]["watchdog_stops"] == 0, b
    # and the fleet converges: law (22) drives every z to zero
    traj = np.load(out / "trajectory.npz")
    z = traj["z"]
    start, end = np.abs(z[0]).max(), np.abs(z[-1]).max()
    assert end < 0.5 and end < 0.15 * start, (start, end)
    assert "bridge_pose_1" in traj.files and traj["bridge_pose_1"].shape[1] == 4
    assert (out / "bridge-1.tlog").stat().st_size > 10_000
