"""Lockstep restart that is exact: ``[faults] on_robot_lost = "wait"`` and ``--restart``.

kill -9 of one lockstep agent mid-run: the clock waits (no loss declared), the launcher
restarts the agent, it resumes from its checkpoint of its last round, and the recording
equals the undisturbed run's bit for bit (issue 18), for Case 1 and Case 2 (tau = 0.5 s).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from runtime_helpers import (
    REPO,
    agent_pid,
    fleet_command,
    free_port,
    kill_all,
    plain_client_config,
    processes_with,
    role_pid,
    run_fleet,
    unique_prefix,
    wait_for_port,
    write_config,
)

pytestmark = pytest.mark.fleet

ARRAYS = ("t", "z", "q", "u", "nu", "received")


def _config(tmp: Path, name: str, duration: float) -> Path:
    return write_config(tmp, name, scenario={"duration_s": duration},
                        runtime={"clock": "lockstep"},
                        faults={"on_robot_lost": "wait", "lost_timeout_s": 30.0})


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    """The undisturbed run of ``(name, duration)``, run once for the module's tests."""
    runs: dict[tuple[str, float], Path] = {}

    def get(name: str, duration: float) -> Path:
        if (name, duration) not in runs:
            tmp = tmp_path_factory.mktemp(f"plain-{name}")
            plain = run_fleet(_config(tmp, name, duration), tmp / "plain", "--quiet",
                              tag="restart-plain")
            assert plain.returncode == 0, plain.stdout + plain.stderr
            runs[(name, duration)] = tmp / "plain" / "trajectory.npz"
        return runs[(name, duration)]

    return get


def _assert_equal_runs(plain: Path, run: Path) -> None:
    a, b = np.load(plain), np.load(run)
    assert b["received"].all(), "every sample of every robot recorded"
    for key in ARRAYS:
        assert np.array_equal(a[key], b[key]), f"{key} differs from the undisturbed run"


def _killed_run(cfg, out, robot: int, after: tuple[int, ...], role: str = "agent"
                ) -> tuple[subprocess.CompletedProcess, str]:
    """``nhfleet run --restart`` of ``cfg``; kill -9 of ``robot``'s agent (or of the fleet's
    ``role`` process: ``router``) each time robot ``robot`` has put one of the ``after``
    counts of messages on its state key."""
    port, prefix = free_port(), unique_prefix("restart-wait")
    proc = subprocess.Popen(fleet_command(cfg, out, port, prefix, "--restart", "--quiet"),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    seen, killed = [0], threading.Event()
    try:
        wait_for_port(port)
        with zenoh.open(plain_client_config(port)) as session:
            def count(_sample: zenoh.Sample) -> None:
                seen[0] += 1
                if seen[0] in after:  # at once: the fleet is not waiting for the test
                    pid = agent_pid(prefix, robot) if role == "agent" else \
                        role_pid(prefix, role)
                    os.kill(pid, signal.SIGKILL)
                    if seen[0] == after[-1]:
                        killed.set()

            with session.declare_subscriber(f"{prefix}/robot/{robot}/state", count):
                assert killed.wait(120), f"robot {robot} never got that far"
            output, _ = proc.communicate(timeout=180)
        left = processes_with(prefix)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    assert left == [], f"processes left behind: {left}"
    return subprocess.CompletedProcess(proc.args, proc.returncode, output, ""), prefix


@pytest.mark.parametrize("name,duration,robot,after", [
    ("paper-case1-eq22", 3.0, 3, (40, 100)),  # killed twice: restarted twice
    ("paper-case2-eq31-tau0.5", 8.0, 2, (4,)),  # rounds of 0.5 s: 17 states messages
])
def test_kill_9_with_wait_equals_the_undisturbed_run(tmp_path, undisturbed, name: str,
                                                     duration: float, robot: int,
                                                     after: tuple[int, ...]) -> None:
    cfg = _config(tmp_path, name, duration)
    done, _ = _killed_run(cfg, tmp_path / "killed", robot, after)
    assert done.returncode == 0, done.stdout
    s = json.loads((tmp_path / "killed" / "summary.json").read_text())
    assert s["network"]["lost_robots"] == []
    restarts = s["network"]["restarts"]
    assert [r["robot"] for r in restarts] == [robot] * len(after)
    assert {r["from"] for r in restarts} == {"checkpoint"}
    _assert_equal_runs(undisturbed(name, duration), tmp_path / "killed" / "trajectory.npz")


@pytest.mark.parametrize("name,duration,after", [
    ("paper-case1-eq22", 3.0, (60,)),  # a bundle or a state in flight at every instant
    ("paper-case2-eq31-tau0.5", 8.0, (5,)),  # rounds of 0.5 s
])
def test_a_killed_router_is_restarted_and_the_lockstep_run_is_the_undisturbed_one(
        tmp_path, undisturbed, name: str, duration: float, after: tuple[int, ...]) -> None:
    """kill -9 of the router mid-run, ``--restart``: the launcher starts it again on the
    same endpoint, every client reconnects, the clock waits meanwhile, and what the router
    carried when it died comes again (the emulator's last grant put again, each robot's
    round put again, the recorder's lost records asked of the emulator): the recording is
    the undisturbed run, bit for bit, and states the outage."""
    cfg = _config(tmp_path, name, duration)
    done, _ = _killed_run(cfg, tmp_path / "killed", 3, after, role="router")
    assert done.returncode == 0, done.stdout
    s = json.loads((tmp_path / "killed" / "summary.json").read_text())
    rec, net = s["recording"], s["network"]
    assert rec["complete"] and rec["missing_samples"] == 0 and rec["duplicates"] == 0, rec
    (outage,) = rec["router_outages"]
    assert outage["to_wall"] > outage["from_wall"]
    assert net["lost_robots"] == [] and net["restarts"] == [] and net["malformed"] == 0
    assert net["grants_again"] >= 1  # the clock was restarted by the last grant put again
    _assert_equal_runs(undisturbed(name, duration), tmp_path / "killed" / "trajectory.npz")


def test_wait_without_restart_stops_in_order(tmp_path) -> None:
    """No --restart: the clock waits lost_timeout_s, then the run stops with the reason
    (going on without the robot could not be the undisturbed run); nothing left behind."""
    cfg = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": 3.0},
                       runtime={"clock": "lockstep"},
                       faults={"on_robot_lost": "wait", "lost_timeout_s": 1.0})
    port, prefix = free_port(), unique_prefix("wait-norestart")
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_command(cfg, out, port, prefix, "--quiet"), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen, killed = [0], threading.Event()
    try:
        wait_for_port(port)
        with zenoh.open(plain_client_config(port)) as session:
            def count(_sample: zenoh.Sample) -> None:
                seen[0] += 1
                if seen[0] == 20:
                    os.kill(agent_pid(prefix, 3), signal.SIGKILL)
                    killed.set()

            with session.declare_subscriber(f"{prefix}/robot/3/state", count):
                assert killed.wait(120)
            output, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    assert proc.returncode == 1, output
    s = json.loads((out / "summary.json").read_text())
    assert "emulator ended the run" in s["recording"]["reason"]
    assert "did not come back within [faults] lost_timeout_s" in s["network"]["note"]
    assert s["network"]["lost_robots"] == []
