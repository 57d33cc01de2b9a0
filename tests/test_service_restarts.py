"""kill -9 of a realtime fleet's router, recorder or emulator, and what ``--restart`` makes
of it.

* The router: the launcher starts it again on the same endpoint and every client reconnects
  (Zenoh's ``connect/retry``); the recording states the outage and misses nothing outside
  it. Without ``--restart`` the run ends in order, with the reason and a recoverable
  recording.
* The recorder: the new one carries on from its journal and asks the emulator for the
  states it missed meanwhile: the recording is complete.
* The emulator: the new one takes the emergency stop's latch from its holders (the
  recorder holds it too), so an estop outlives it even with no bridge.

Asserted on what the run wrote: exit code, ``summary.json``, ``trajectory.npz``, the logs,
and no process of the fleet left behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from nhfleet.net.wire import Estop, Keys
from runtime_helpers import (
    NHFLEET,
    REPO,
    fleet_command,
    free_port,
    hit_mid_run,
    missed_while_down,
    role_pid,
    unique_prefix,
    write_config,
)

pytestmark = pytest.mark.fleet


def _kill_mid_run(tmp_path: Path, *extra: str, target: str = "router",
                  duration: float = 10.0, after_samples: int = 150,
                  before: Callable[[zenoh.Session, str], None] | None = None
                  ) -> tuple[int, str, Path, str, str]:
    """Run realtime Case 1; kill -9 the ``target`` once robot 3 has published
    ``after_samples`` (``before(session, prefix)`` first); return (exit code, output, run
    directory, prefix, endpoint)."""
    cfg = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": duration},
                       faults={"on_robot_lost": "hold", "lost_timeout_s": 2.0})
    port, prefix = free_port(), unique_prefix("router-kill")
    out = tmp_path / "run"

    def hit(session: zenoh.Session) -> None:
        if before is not None:
            before(session, prefix)
        os.kill(role_pid(prefix, target), signal.SIGKILL)

    code, output, left = hit_mid_run(fleet_command(cfg, out, port, prefix, "--clock",
                                                   "realtime", *extra),
                                     port, prefix, after_samples, hit)
    assert not left, f"processes left behind: {left}"
    return code, output, out, prefix, f"tcp/127.0.0.1:{port}"


def test_a_killed_router_is_restarted_and_the_run_completes(tmp_path: Path) -> None:
    code, output, out, _, _ = _kill_mid_run(tmp_path, "--restart")
    assert code == 0, output
    assert "router exited with code -9; restarting it (1 of 3)" in output
    s = json.loads((out / "summary.json").read_text())
    rec = s["recording"]
    (outage,) = rec["router_outages"]  # the outage the recording states
    assert outage["to_wall"] > outage["from_wall"]  # the router came back
    # and no gap: what the robots put while the recorder had no router came from their
    # caches once it was back (Zenoh's advanced publisher and subscriber)
    assert rec["complete"] is True and rec["missing_samples"] == 0, rec
    assert outage["missing_samples"] == 0 and rec["missing_outside_outages"] == 0
    assert outage["samples_from_caches"] > 0, outage
    # the robots were not declared lost for the router's death: they ran on, and the
    # emulator carried them again once they had reconnected
    assert s["network"]["lost_robots"] == [] and s["network"]["final"] is True
    traj = np.load(out / "trajectory.npz")
    received = traj["received"]
    assert received[-1].all() and received[: 100].all()
    assert rec["gaps"] == {}, rec["gaps"]
    assert np.all(np.isfinite(traj["z"][-1]))
    # the fleet still converges after it
    assert np.ptp(traj["z"][-1], axis=0).max() < np.ptp(traj["z"][0], axis=0).max()


def test_without_restart_the_run_ends_in_order_with_the_reason(tmp_path: Path) -> None:
    code, output, out, _, _ = _kill_mid_run(tmp_path, duration=30.0)
    assert code == 1, output
    assert "router exited with code -9" in output and "--restart" in output
    s = json.loads((out / "summary.json").read_text())
    rec = s["recording"]
    assert rec["complete"] is False and rec["gaps_explained"] is False
    (outage,) = rec["router_outages"]
    assert outage["to_wall"] is None  # it never came back
    assert np.load(out / "trajectory.npz")["received"][:100].all()  # written up to then
    # and the journal rebuilds the same run directory
    again = subprocess.run([*NHFLEET, "recover", str(out), "--out", str(tmp_path / "again")],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert np.array_equal(np.load(tmp_path / "again" / "trajectory.npz")["received"],
                          np.load(out / "trajectory.npz")["received"])
    recovered = json.loads((tmp_path / "again" / "summary.json").read_text())["recording"]
    assert recovered["router_outages"][0]["from_wall"] == outage["from_wall"]  # journaled


def test_a_restarted_recorder_misses_nothing(tmp_path: Path) -> None:
    code, output, out, _, _ = _kill_mid_run(tmp_path, "--restart", target="recorder")
    assert code == 0, output
    s = json.loads((out / "summary.json").read_text())
    rec = s["recording"]
    (restart,) = rec["restarts"]
    assert restart["samples_recovered"] > 0  # from its journal
    assert rec["complete"] is True and rec["missing_samples"] == 0 and not rec["gaps"], rec
    traj = np.load(out / "trajectory.npz")
    assert traj["received"].all()
    assert missed_while_down(traj, restart) > 0


def test_a_restarted_emulator_keeps_the_estop_latched(tmp_path: Path) -> None:
    def engage(session: zenoh.Session, prefix: str) -> None:
        session.put(Keys(prefix).control_estop,
                    Estop(engaged=True, reason="test: hold everything").to_wire())
        time.sleep(0.5)  # every holder hears it before the emulator dies

    code, output, out, _, _ = _kill_mid_run(tmp_path, "--restart", target="emulator",
                                            before=engage)
    assert code == 0, output
    log = (out / "logs" / "emulator.log").read_text()
    # the first emulator heard it; the restarted one took it from the holders (no bridge
    # runs here: the recorder held it)
    assert log.count("emergency stop engaged: test: hold everything") == 2, log[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["network"]["emulator_resumed"] is True and s["network"]["lost_robots"] == []
