"""Life cycle of a networked run: Ctrl-C, malformed traffic, bad configs, the report.

* Ctrl-C on ``nhfleet run`` stops every process (no orphan) and flushes the recording,
  with the samples not taken reported as gaps;
* malformed and foreign payloads injected on the fleet's keys are counted and dropped by
  the emulator, the recorder and the agents, and the run completes with every sample;
* a bad ``[network]`` field stops the launch with a message naming it;
* ``nhfleet report DIR`` works on a networked run unchanged.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
from runtime_helpers import (
    CONFIGS,
    INTERRUPTED_S,
    NHFLEET,
    REPO,
    fleet_command,
    free_port,
    kill_all,
    processes_with,
    put_while_running,
    run_fleet,
    unique_prefix,
    wait_for_port,
    write_config,
)

from nhfleet.runfiles import read_summary, read_trajectory


@pytest.mark.fleet
def test_ctrl_c_stops_everything_and_flushes_the_recording(tmp_path):
    port, prefix = free_port(), unique_prefix("ctrlc")
    out = tmp_path / "run"
    cmd = fleet_command(CONFIGS / "paper-case1-eq22.toml", out, port, prefix,
                        "--duration", str(INTERRUPTED_S), "--progress-interval", "0.2")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        lines = []
        deadline = time.time() + 60
        for line in proc.stdout:  # wait until the fleet is well under way
            lines.append(line)
            if line.startswith("t = ") and float(line.split()[2]) > 1.0:
                break
            assert time.time() < deadline, "".join(lines)
        # launcher, router (--exit-after-fleet PREFIX), emulator, recorder, the agents'
        # fork server, 4 agents: the prefix and the port are on every command line
        assert len(processes_with(prefix)) == 9
        assert len(processes_with(f"127.0.0.1:{port}")) == 9
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
        assert proc.returncode == 130, "".join(lines) + rest
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.5)
    leftover = processes_with(prefix) + processes_with(f"127.0.0.1:{port}")
    kill_all(prefix)
    kill_all(f"127.0.0.1:{port}")
    assert leftover == [], f"orphans: {leftover}"
    s = read_summary(out)
    rec = s["recording"]
    assert not rec["complete"]
    assert 4 * 50 < rec["samples_received"] < rec["samples_expected"]
    assert rec["missing_samples"] == rec["samples_expected"] - rec["samples_received"]
    # the samples not taken are reported as gaps: one range per robot, up to the last seq
    assert set(rec["gaps"]) == {"1", "2", "3", "4"}
    for ranges in rec["gaps"].values():
        assert ranges[-1][1] == round(INTERRUPTED_S / 0.02)
    tr = read_trajectory(out)
    got = tr["received"]
    assert got[0].all() and not got[-1].any()
    assert s["network"] is not None and s["network"]["final"]


@pytest.mark.fleet
def test_malformed_payloads_are_counted_and_dropped(tmp_path):
    port, prefix = free_port(), unique_prefix("junk")
    out = tmp_path / "run"
    cmd = fleet_command(CONFIGS / "paper-case1-eq22.toml", out, port, prefix,
                        "--duration", "3", "--quiet")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    junk = [
        (f"{prefix}/robot/1/state", b"\xc1not msgpack"),
        (f"{prefix}/robot/1/state", msgpack.packb({"v": 99, "kind": "state"})),
        (f"{prefix}/robot/1/state", msgpack.packb({"v": 1, "kind": "state", "robot": 3})),
        (f"{prefix}/robot/2/inbox", msgpack.packb([1, 2, 3])),
        (f"{prefix}/robot/2/inbox", msgpack.packb({"v": 1, "kind": "delivery"})),
        (f"{prefix}/robot/3/inbox", msgpack.packb({"v": 2, "kind": "bundle", "robot": 3,
                                                  "t": "soon", "tick": True, "d": []})),
        (f"{prefix}/robot/3/clock", msgpack.packb({"v": 1, "kind": "grant", "robot": 3,
                                                  "t": 1.0, "expect": {}})),
        (f"{prefix}/emulator/stats", b"\x00\x01\x02"),
    ]
    try:
        wait_for_port(port)
        put_while_running(proc, port, junk)
        output = proc.stdout.read()
        assert proc.returncode == 0, output
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix)
    s = read_summary(out)
    rec = s["recording"]
    assert rec["complete"] and rec["missing_samples"] == 0 and rec["duplicates"] == 0
    assert rec["malformed"] > 0  # recorder: junk on robot 1's state and on the stats key
    assert s["network"]["malformed"] > 0  # emulator: junk on robot 1's state
    assert s["network"]["totals"]["dropped"] == 0
    assert s["agents"]["2"]["malformed"] > 0 and s["agents"]["3"]["malformed"] > 0
    assert "2" not in s["network"]["sequence_gaps"]


@pytest.mark.fleet
def test_a_bad_network_field_is_named_at_launch(tmp_path):
    cfg = write_config(tmp_path, "paper-case1-eq22", network={"loss_probability": 2.0})
    proc = subprocess.run([*NHFLEET, "run", str(cfg), "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2
    assert "[network] loss_probability" in proc.stderr


@pytest.mark.fleet
def test_report_works_on_a_networked_run(tmp_path):
    out = tmp_path / "run"
    proc = run_fleet(CONFIGS / "formation-square-eq22.toml", out, "--duration", "2",
                     tag="report")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rep = subprocess.run([*NHFLEET, "report", str(out)], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert (out / "report.md").exists()
    assert list(out.glob("*.png"))


@pytest.mark.fleet
def test_the_processes_run_on_their_own():
    for module in ("nhfleet.net.router", "nhfleet.net.emulator", "nhfleet.agents.process",
                   "nhfleet.recorder"):
        proc = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                              text=True, timeout=60, cwd=REPO)
        assert proc.returncode == 0 and "usage" in proc.stdout, proc.stderr
    for sub in ("run", "router", "agent", "emulator", "recorder"):
        proc = subprocess.run([*NHFLEET, sub, "--help"], capture_output=True, text=True,
                              timeout=60, cwd=REPO)
        assert proc.returncode == 0 and "usage" in proc.stdout, proc.stderr


@pytest.mark.fleet
def test_two_fleets_share_one_router_without_crosstalk(tmp_path):
    port = free_port()
    router = subprocess.Popen([*NHFLEET, "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    prefixes = [unique_prefix("shareA"), unique_prefix("shareB")]
    procs = []
    try:
        wait_for_port(port)
        for k, prefix in enumerate(prefixes):
            cmd = [*NHFLEET, "run", str(CONFIGS / "paper-case1-eq22.toml"), "--out",
                   str(tmp_path / f"f{k}"), "--no-router", "--connect",
                   f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--duration", "2", "--quiet"]
            procs.append(subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True))
        for p in procs:
            out, _ = p.communicate(timeout=120)
            assert p.returncode == 0, out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=20) == 0
        for prefix in prefixes:
            kill_all(prefix)
    a, b = (read_trajectory(tmp_path / f"f{k}") for k in range(2))
    assert np.array_equal(a["z"], b["z"])  # each fleet ran as if alone
    for k in range(2):
        s = read_summary(tmp_path / f"f{k}")
        assert s["recording"]["complete"] and s["recording"]["malformed"] == 0
        # 4 robots x (101 samples + 1 init): nothing of the other fleet
        assert s["network"]["totals"]["messages_in"] == 4 * 102
        assert s["runtime"]["prefix"] == prefixes[k]


def test_processes_import_only_what_they_need():
    def imported(modules: str) -> str:
        code = (f"import sys, {modules}; "
                "print('matplotlib' in sys.modules, 'scipy' in sys.modules)")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=60, cwd=REPO)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout.strip()

    assert imported("nhfleet.agents.process") == "False False"  # the compiled step needs no scipy
    assert imported("nhfleet.net.emulator, nhfleet.recorder, nhfleet.launcher, "
                    "nhfleet.net.router") == "False False"


def test_the_hold_names_agree():
    from nhfleet.agents.sampled import HOLDS as CORE_HOLDS
    from nhfleet.net.config.runtime import HOLDS

    assert HOLDS == CORE_HOLDS


@pytest.mark.fleet
def test_a_busy_router_port_is_refused_with_the_fix(tmp_path):
    port = free_port()
    router = subprocess.Popen([*NHFLEET, "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_for_port(port)
        proc = subprocess.run([*NHFLEET, "run", str(CONFIGS / "paper-case1-eq22.toml"),
                               "--out", str(tmp_path / "x"), "--listen",
                               f"tcp/127.0.0.1:{port}", "--duration", "1"],
                              capture_output=True, text=True, timeout=60, cwd=REPO)
    finally:
        router.send_signal(signal.SIGINT)
        router.wait(timeout=20)
    assert proc.returncode == 1
    assert "--no-router --connect" in proc.stderr
