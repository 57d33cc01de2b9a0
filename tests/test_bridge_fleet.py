"""A fleet of vehicles: paper Case 1 (law 22) with all four robots bridged, each to its own
emulated vehicle (tests/vehicles.py), through ``nhfleet run`` and one ``[[bridge]]`` table
per robot (issue 17).

* car-like Rovers (the measured speed lag and overshoot, the yaw rate saturating at 50 % of
  1 rad/s, a smallest turn radius): ``command = "track"`` + ``feedback = "position"``;
* PX4-like holonomic bases: ``command = "velocity"`` + ``feedback = "pose"``.

Each vehicle's measured path must stay within 0.3 m RMS of its robot's recorded one, every
bridge drive its vehicle to the end and stop it, and the summary and the report carry each
vehicle's path and clamping. The issue also asks that the fleet converge as the unbridged
realtime run does (final spread of every z at most twice the unbridged run's, measured side
by side here): it does not yet (see ``test_..._converges_as_unbridged``, a strict xfail:
it fails the suite the day it passes, so that its mark goes).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from config_helpers import load_toml
from runtime_helpers import NHFLEET, REPO, fleet_command, free_port, kill_all, unique_prefix
from vehicles import PX4, ROVER, Vehicle

pytestmark = pytest.mark.fleet

DURATION_S = 20.0
#: The issue's bounds.
SPREAD_RATIO_MAX = 2.0
PATH_RMS_MAX_M = 0.3

#: Per vehicle kind: the [[bridge]] fields and the clock. The Rover's measured yaw rate
#: saturates at 0.5 rad/s (50 % of 1 rad/s): the limit a user sets for it, so that turns
#: are driven slower, not wider; its smallest turn radius (1 m) needs room, so the fleet is
#: scaled up (2 vehicle metres per simulated metre) and slowed down (time_scale 0.5).
KINDS = {
    ROVER: ({"profile": "ardupilot-rover", "command": "track", "feedback": "position",
             "scale_m_per_m": 2.0, "max_yaw_rate_rad_s": 0.5}, 0.5),
    # the PX4-like base follows its velocity with a 0.3 s lag (yaw rate 0.2 s): led by 0.25 s
    PX4: ({"profile": "px4", "command": "velocity", "feedback": "pose", "lead_s": 0.25,
           "scale_m_per_m": 0.5, "max_yaw_rate_rad_s": 1.0}, 1.0),
}


def _config(tmp: Path, ports: list[int] | None, kind: str, name: str) -> Path:
    fields, time_scale = KINDS[kind]
    data = load_toml("paper-case1-eq22")
    data["scenario"]["duration_s"] = DURATION_S
    data["runtime"] = {"clock": "realtime", "time_scale": time_scale}
    if ports is not None:
        data["bridge"] = [{
            "robot": i + 1, "mavlink": f"tcp:127.0.0.1:{port}", "arm": True,
            "max_speed_m_s": 2.0, "rate_hz": 20.0, "ready_timeout_s": 30.0,
            "stale_after_s": 0.5, **fields,
        } for i, port in enumerate(ports)]
    path = tmp / f"{name}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _run(cfg: Path, out: Path, tag: str) -> dict:
    port, prefix = free_port(), unique_prefix(tag)
    try:
        proc = subprocess.run(fleet_command(cfg, out, port, prefix, "--quiet"), cwd=REPO,
                              capture_output=True, text=True, timeout=300)
    finally:
        kill_all(prefix, f"127.0.0.1:{port}")
    logs = "\n".join(p.read_text()[-1500:] for p in sorted((out / "logs").glob("*.log"))) \
        if (out / "logs").is_dir() else ""
    assert proc.returncode == 0, proc.stdout + proc.stderr + logs
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module", params=[ROVER, PX4])
def runs(request, tmp_path_factory):
    """One unbridged run and one with every robot on its own vehicle, side by side."""
    kind = request.param
    tmp = tmp_path_factory.mktemp(f"fleet-{kind}")
    alone = _run(_config(tmp, None, kind, "alone"), tmp / "alone", "alone")
    ports = [free_port() for _ in range(4)]
    vehicles = [Vehicle(p, kind, ekf_delay_s=0.5) for p in ports]
    for v in vehicles:
        v.start()
    try:
        bridged = _run(_config(tmp, ports, kind, "fleet"), tmp / "fleet", "vehicles")
    finally:
        for v in vehicles:
            v.stop()
    names = [f"z{c}" for c in range(1, 6)]
    spread_alone = np.asarray([alone["final_spread"][k] for k in names], dtype=float)
    spread = np.asarray([bridged["final_spread"][k] for k in names], dtype=float)
    rms = {i: bridged["bridges"][str(i)]["measured_vs_simulated"]["position_rms_m"]
           for i in range(1, 5)}
    clamped = {i: round(bridged["bridges"][str(i)]["stream"]["clamped_fraction"], 3)
               for i in range(1, 5)}
    print(f"\n{kind}: final spread {spread.round(4).tolist()} (unbridged "
          f"{spread_alone.round(4).tolist()}); path RMS "
          f"{ {i: round(r, 4) for i, r in rms.items()} } m; clamped {clamped}")
    return kind, tmp / "fleet", bridged, vehicles, spread, spread_alone, rms


def test_case1_with_every_robot_on_a_vehicle_follows_the_robots(runs) -> None:
    kind, out, s, vehicles, _spread, _alone, rms = runs
    assert not any(v.errors for v in vehicles)
    fields, _ = KINDS[kind]
    for i in range(1, 5):
        b = s["bridges"][str(i)]
        assert b["state"] == "done" and b["command"] == fields["command"], b
        assert b["feedback"]["kind"] == fields["feedback"], b["feedback"]
        assert b["stream"]["setpoints"] > 100, b["stream"]
        assert b["stop"]["phase"] == "held", b["stop"]
        agent = s["agents"][str(i)]["feedback"]
        assert agent["kind"] == fields["feedback"] and agent["applied"] > 50, agent
        assert rms[i] <= PATH_RMS_MAX_M, rms
        assert s["bridges"][str(i)]["measured_vs_simulated"]["poses"] > 100
    # every vehicle moved (the robots of Case 1 travel metres)
    for v in vehicles:
        assert sum(np.hypot(b.north - a.north, b.east - a.east)
                   for a, b in zip(v.track, v.track[1:], strict=False)) > 0.5
    # the report shows each vehicle's measured path against its robot's, and its clamping
    rep = subprocess.run([*NHFLEET, "report", str(out)], cwd=REPO, capture_output=True,
                         text=True, timeout=240)
    assert rep.returncode == 0, rep.stderr
    md = (out / "report.md").read_text()
    assert "## Vehicles" in md and all(f"\n| {i} | done | {fields['command']}" in md
                                       for i in range(1, 5)), md[-3000:]
    assert (out / "vehicles.png").is_file() and "vehicles.png" in md


@pytest.mark.xfail(strict=True, reason="issue 17: the bridged fleet does not yet converge as "
                   "the unbridged one (final spread within 2x): the vehicles' lag and, for a "
                   "Rover, its turn radius keep z2..z5 at ~1-3 (Rover) and z1 at the yaw lag "
                   "residual (PX4); see docs/bridge.md")
def test_case1_with_every_robot_on_a_vehicle_converges_as_unbridged(runs) -> None:
    _kind, _out, _s, _v, spread, spread_alone, _rms = runs
    assert np.all(spread <= SPREAD_RATIO_MAX * spread_alone + 1e-9), (spread, spread_alone)
