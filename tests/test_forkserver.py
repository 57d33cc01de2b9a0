"""Agents forked from one preloaded parent (nhfleet.agents.forkserver), each its own process.

A forked fleet's agents are separate processes, children of the fork server, each with its
own process title, its own Zenoh session (its own connection to the router) and its own
liveliness token; they compute what agents started as fresh interpreters compute, bit for
bit, and the launcher sees a killed one's exit code. Besides: every fleet process retries
its session and says in one line why it gave up, and the router's transport settings for
a thousand sessions.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from nhfleet.agents.errors import ConnectError
from nhfleet.agents.forkserver import ForkServer
from nhfleet.net.session import ROUTER_SETTINGS, open_session, router_limits, zenoh_config
from runtime_helpers import (
    REPO,
    fleet_command,
    free_port,
    kill_all,
    plain_client_config,
    processes_with,
    run_fleet,
    unique_prefix,
    wait_for_port,
)

from nhfleet.generate import generate

N = 8


def _scenario(tmp_path: Path, duration: float) -> Path:
    path = tmp_path / "ring-chords-8.toml"
    path.write_text(generate(robots=N, graph="ring-chords", degree=4, law=31, delay=0.5,
                             duration=duration, seed=3))
    return path


def _cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _sockets(pid: int) -> set[str]:
    """The socket inodes ``pid`` holds open."""
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


def _connections_to(port: int) -> dict[str, str]:
    """Established TCP connections to 127.0.0.1:``port``: socket inode -> local address."""
    out = {}
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        remote, state, inode = f[2], f[3], f[9]
        if state == "01" and int(remote.split(":")[1], 16) == port:
            out[inode] = f[1]
    return out


@pytest.mark.fleet
def test_a_forked_fleet_is_one_process_per_robot_each_with_its_own_session(tmp_path) -> None:
    cfg = _scenario(tmp_path, 6.0)
    port, prefix = free_port(), unique_prefix("forked")
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_command(cfg, out, port, prefix, "--clock", "realtime"),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(port)
        with zenoh.open(plain_client_config(port)) as session:
            deadline = time.time() + 60
            tokens: list[str] = []
            while time.time() < deadline:
                tokens = sorted(str(r.ok.key_expr) for r in
                                session.liveliness().get(f"{prefix}/robot/*/alive",
                                                         timeout=2.0) if r.ok is not None)
                if len(tokens) == N:
                    break
                time.sleep(0.2)
            # each robot's own liveliness token
            assert tokens == sorted(f"{prefix}/robot/{i}/alive" for i in range(1, N + 1))
        pids = {pid: _cmdline(pid) for pid in processes_with(prefix)}
        server = [p for p, c in pids.items() if c.startswith("nhfleet forkserver ")]
        assert len(server) == 1, pids
        agents = {}
        for pid, cmd in pids.items():
            if cmd.startswith("nhfleet agent "):
                # its own process title: role, robot, prefix, endpoint, then its options
                robot = int(cmd.split()[2])
                assert cmd.startswith(f"nhfleet agent {robot} {prefix} tcp/127.0.0.1:{port}")
                assert f"--robot {robot}" in cmd
                agents[robot] = pid
        assert sorted(agents) == list(range(1, N + 1))
        # forked by the one preloaded parent, each a process of its own
        assert {_ppid(pid) for pid in agents.values()} == set(server)
        assert len(set(agents.values())) == N
        # each with its own session: its own connection to the router
        conns = _connections_to(port)
        own = {robot: _sockets(pid) & set(conns) for robot, pid in agents.items()}
        assert all(len(s) == 1 for s in own.values()), own
        assert len(set().union(*own.values())) == N
        # the launcher sees a robot killed as it sees any process killed
        os.kill(agents[5], signal.SIGKILL)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    # the launcher saw the kill as it sees any process's exit, and let the fleet go on
    # (the emulator's lease may not expire before this 6 s fleet ends on a loaded machine,
    # so its lost_robots list is not what this asserts)
    assert "agent-5 exited with code -9; the fleet goes on without it" in output, output
    summary = json.loads((out / "summary.json").read_text())
    lost = [r["robot"] for r in summary["network"]["lost_robots"]]
    assert set(lost) <= set(range(1, N + 1)), summary["network"]
    log = (out / "logs" / "agent-5.log").read_text()
    assert "Traceback" not in log


@pytest.mark.fleet
def test_forked_and_spawned_agents_compute_the_same_bit_for_bit(tmp_path) -> None:
    cfg = _scenario(tmp_path, 3.0)
    runs = {}
    for how, extra in (("forked", ()), ("spawned", ("--spawn-agents",))):
        out = tmp_path / how
        proc = run_fleet(cfg, out, *extra, tag=how)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        logs = sorted(p.name for p in (out / "logs").iterdir())
        assert ("forkserver.log" in logs) == (how == "forked")
        runs[how] = np.load(out / "trajectory.npz")
    a, b = runs["forked"], runs["spawned"]
    for key in ("t", "z", "q"):
        assert np.array_equal(a[key], b[key], equal_nan=True), key


@pytest.mark.fleet
def test_the_fork_server_reports_each_childs_exit_code(tmp_path) -> None:
    """No router (a port that listens and never answers: the agent keeps trying): a child
    whose options are wrong exits 2 (argparse), a killed one -9."""
    cfg = _scenario(tmp_path, 3.0)
    prefix = unique_prefix("fs")
    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(16)
    with mute, open(tmp_path / "fs.log", "wb") as log:
        server = ForkServer([str(cfg), "--prefix", prefix, "--connect",
                             f"tcp/127.0.0.1:{mute.getsockname()[1]}"], log,
                            dict(os.environ, NHFLEET_PARENT_PID=str(os.getpid())))
        try:
            assert server.wait_ready(60)
            bad = server.spawn(["--robot", "two"], str(tmp_path / "bad.log"))
            assert bad.wait(30) == 2
            assert "--robot" in (tmp_path / "bad.log").read_text()
            waiting = server.spawn(["--robot", "1"], str(tmp_path / "one.log"))
            assert waiting.poll() is None and waiting.pid > 0
            assert _ppid(waiting.pid) == server.proc.pid
            waiting.kill()
            assert waiting.wait(30) == -signal.SIGKILL
        finally:
            assert server.close() == 0
        kill_all(prefix)


def test_a_session_nothing_listens_for_fails_at_once_as_zenoh_says(capsys) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        open_session([endpoint], retry_s=30.0)
    assert time.monotonic() - t0 < 10.0  # NO_LISTENER_RETRY_S, not the 30 s
    assert capsys.readouterr().err == ""


def test_a_router_that_refuses_is_retried_then_one_line_naming_the_endpoint(capsys) -> None:
    """Something listens but closes every link (as a router flooded with handshakes does):
    retried for ``retry_s``, said once, then one line."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(64)
    endpoint = f"tcp/127.0.0.1:{server.getsockname()[1]}"
    done = threading.Event()

    def refuse() -> None:
        server.settimeout(0.1)
        while not done.is_set():
            try:
                server.accept()[0].close()
            except OSError:
                pass

    thread = threading.Thread(target=refuse, daemon=True)
    thread.start()
    try:
        with pytest.raises(ConnectError) as info:
            open_session([endpoint], retry_s=1.5)
    finally:
        done.set()
        thread.join()
        server.close()
    text = str(info.value)
    assert endpoint in text and "attempt(s)" in text and "check --connect" in text
    assert "\n" not in text and ".rs:" not in text
    said = capsys.readouterr().err
    assert said.count("retrying for up to 1.5 s") == 1


def test_the_router_takes_a_thousand_sessions_unless_its_file_says_otherwise(tmp_path
                                                                             ) -> None:
    conf = zenoh_config("router", listen=["tcp/127.0.0.1:7447"])
    assert router_limits(conf) == ROUTER_SETTINGS
    assert json.loads(conf.get_json("transport/unicast/max_sessions")) >= 1003
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    own = tmp_path / "router.json5"
    own.write_text('{ transport: { unicast: { max_sessions: 50 } } }')
    conf = zenoh_config("router", listen=["tcp/127.0.0.1:7447"], config_file=str(own))
    assert router_limits(conf)["transport/unicast/max_sessions"] == 50


def test_a_large_fleet_gets_a_lease_its_processes_keep_on_two_cores(monkeypatch) -> None:
    from nhfleet.net.session import LARGE_FLEET_N, LEASE_ENV, LEASE_MS, fleet_lease_ms

    monkeypatch.delenv(LEASE_ENV, raising=False)
    assert fleet_lease_ms(4) == fleet_lease_ms(LARGE_FLEET_N) == LEASE_MS
    assert fleet_lease_ms(LARGE_FLEET_N + 1) == 12_060
    assert fleet_lease_ms(1000) == 60_000 == fleet_lease_ms(5000)
    conf = zenoh_config("client", ["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("transport/link/tx/lease")) == LEASE_MS
    monkeypatch.setenv(LEASE_ENV, "7000")  # what the launcher hands its children
    assert fleet_lease_ms(4) == 7000
    conf = zenoh_config("client", ["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 7000
    # a full queue closes the link only after 6 leases (never before Zenoh's 5 s); with
    # the small fleets' lease, Zenoh's default
    key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    assert json.loads(conf.get_json(key)) == 42_000_000
    monkeypatch.setenv(LEASE_ENV, str(LEASE_MS))
    conf = zenoh_config("client", ["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json(key)) == 5_000_000


def test_the_emulators_transmit_queue_unless_its_configuration_file_sets_one(tmp_path) -> None:
    """The emulator's bursts of bundles get Zenoh's largest queue at the states' priority;
    a user's configuration file that sets the queue keeps its own."""
    key = "transport/link/tx/queue/size/data"
    assert zenoh_config("client").get_json(key) == "2"  # Zenoh's default, everyone else
    assert zenoh_config("client", data_queue=16).get_json(key) == "16"
    own = tmp_path / "zenoh.json5"
    own.write_text('{ transport: { link: { tx: { queue: { size: { data: 4 } } } } } }')
    assert zenoh_config("client", config_file=str(own), data_queue=16).get_json(key) == "4"
