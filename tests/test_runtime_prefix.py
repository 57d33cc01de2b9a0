"""Two fleets on one router: a second fleet on a prefix in use is refused, not mixed in."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
from runtime_helpers import (
    NHFLEET,
    REPO,
    free_port,
    processes_with,
    unique_prefix,
    wait_for_port,
    write_config,
)

pytestmark = pytest.mark.fleet


def test_a_second_fleet_on_a_prefix_in_use_is_refused(tmp_path: Path) -> None:
    config = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": 30.0})
    port, prefix = free_port(), unique_prefix("prefix")
    endpoint = f"tcp/127.0.0.1:{port}"
    # realtime: the first fleet must outlive the two runs below (a 30 s lockstep Case 1 now
    # ends within a few seconds); it is terminated at the end
    first = subprocess.Popen([*NHFLEET, "run", str(config), "--out", str(tmp_path / "a"),
                              "--listen", endpoint, "--prefix", prefix, "--quiet",
                              "--clock", "realtime"],
                             cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(port)
        deadline = time.time() + 30
        while not (tmp_path / "a" / "logs" / "agent-4.log").exists() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)  # the agents declare their liveliness tokens
        second = subprocess.run(
            [*NHFLEET, "run", str(config), "--out", str(tmp_path / "b"), "--no-router",
             "--connect", endpoint, "--prefix", prefix, "--quiet"],
            cwd=REPO, capture_output=True, text=True, timeout=60)
        assert second.returncode != 0
        assert "is in use by a running fleet" in second.stderr
        assert first.poll() is None, "the running fleet must not be disturbed"
        other = subprocess.run(
            [*NHFLEET, "run", str(config), "--out", str(tmp_path / "c"), "--no-router",
             "--connect", endpoint, "--prefix", prefix + "-other", "--quiet",
             "--duration", "0.2"],
            cwd=REPO, capture_output=True, text=True, timeout=60)
        assert other.returncode == 0, other.stderr
    finally:
        first.terminate()
        try:
            first.wait(timeout=20)
        except subprocess.TimeoutExpired:
            first.kill()
        for pid in processes_with(prefix) + processes_with(f"127.0.0.1:{port}"):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
