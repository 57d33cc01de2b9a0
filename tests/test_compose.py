"""`nhfleet compose`: every service is a valid `nhfleet` process that works on its own.

No Docker engine runs here, so the generated service commands are run as local processes
(the compose network's `router` host and container paths mapped to loopback and tmp
paths) and the recording they produce is checked.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from runtime_helpers import CONFIGS, REPO, free_port, processes_with, unique_prefix, wait_for_port

from nhfleet.cli import build_parser, main
from nhfleet.compose import SCENARIO_IN_CONTAINER, parse_robots
from nhfleet.runfiles import read_summary, read_trajectory

CONFIG = CONFIGS / "paper-case1-eq22.toml"


def _compose(tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / "compose.json"
    assert main(["compose", str(CONFIG), "--out", str(out), *extra]) == 0
    return json.loads(out.read_text())


def test_one_service_per_process_and_each_command_parses(tmp_path: Path) -> None:
    doc = _compose(tmp_path, "--clock", "realtime")
    services = doc["services"]
    assert set(services) == {"router", "emulator", "recorder", *(f"agent-{i}" for i in range(1, 5))}
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[0] == "nhfleet"
        args = build_parser(cmd[1:]).parse_args(cmd[1:])  # SystemExit on a bad command
        assert args.command == cmd[1]
        if name != "router":
            assert args.config == SCENARIO_IN_CONTAINER
            assert args.connect == ["tcp/router:7447"]
            assert args.clock == "realtime"
            assert any(v.endswith(f":{SCENARIO_IN_CONTAINER}:ro") for v in svc["volumes"])
    assert services["agent-3"]["command"][-2:] == ["--robot", "3"]


def test_split_across_hosts(tmp_path: Path) -> None:
    doc = _compose(tmp_path, "--services", "agents", "--robots", "2-3",
                   "--connect", "tcp/fleet-core.example:7447")
    assert set(doc["services"]) == {"agent-2", "agent-3"}
    cmd = doc["services"]["agent-2"]["command"]
    assert cmd[cmd.index("--connect") + 1] == "tcp/fleet-core.example:7447"
    assert parse_robots("1-2,4", 4) == [1, 2, 4]
    with pytest.raises(ValueError, match=r"numbered 1\.\.4"):
        parse_robots("3-5", 4)


def test_generated_commands_run_a_fleet(tmp_path: Path) -> None:
    doc = _compose(tmp_path, "--duration", "1.0")
    port = free_port()
    run_dir = tmp_path / "run"
    prefix = unique_prefix("compose")

    def local(cmd: list[str]) -> list[str]:
        mapped = []
        for a in cmd[1:]:
            a = a.replace("tcp/router:7447", f"tcp/127.0.0.1:{port}")
            a = a.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}")
            a = a.replace(SCENARIO_IN_CONTAINER, str(CONFIG)).replace("/runs/out", str(run_dir))
            mapped.append(a)
        if "--prefix" in mapped:
            mapped[mapped.index("--prefix") + 1] = prefix
        return [sys.executable, "-m", "nhfleet", *mapped]

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs: list[subprocess.Popen[bytes]] = []
    try:
        names = ["router", "emulator", "recorder", *(f"agent-{i}" for i in range(1, 5))]
        for name in names:
            procs.append(subprocess.Popen(local(doc["services"][name]["command"]), env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            if name == "router":
                wait_for_port(port)
        assert procs[2].wait(timeout=120) == 0, "the recorder did not finish cleanly"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for pid in processes_with(prefix):
            os.kill(pid, 9)
    rec = read_summary(run_dir)["recording"]
    assert rec["complete"], rec
    traj = read_trajectory(run_dir)
    assert traj["z"].shape[1:] == (4, 5)
    assert traj["t"][-1] == pytest.approx(1.0)
    assert np.isfinite(traj["z"]).all()
