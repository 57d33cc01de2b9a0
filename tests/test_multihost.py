"""A fleet split over several hosts, made of network namespaces joined by veth pairs.

Each "host" is a network namespace with its own address on one bridge (in a namespace of
its own, so the host's firewall never sees the traffic); its processes reach the others by
TCP only. Every part is started with ``nhfleet run --only`` / ``--robots``:

* router on host 1, emulator and recorder on host 2, agents 1-2 on host 3 and 3-4 on host
  4: paper Case 1 in lockstep is bit-identical to ``nhfleet run`` on one host;
* a second router on host 4, meshed with the first (each connects to the other), its
  agents connected to it: paper Case 2 realtime converges with a complete recording.

Needs root and iproute2 (``ip netns``); skipped with the reason otherwise. The same parts
on loopback (no root needed) must match a whole run too.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from docker_setup import host_reference_run
from runtime_helpers import CONFIGS, REPO, kill_all

from nhfleet.runfiles import read_summary, read_trajectory

pytestmark = pytest.mark.fleet

CASE1 = CONFIGS / "paper-case1-eq22.toml"
CASE2 = CONFIGS / "paper-case2-eq31-tau0.5.toml"
SUBNET = "10.213.0"
WALL_ARRAYS = {"publish_wall_s"}


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


class Hosts:
    """Namespaces ``host1..hostN`` on one bridge, ``SUBNET.k`` each."""

    def __init__(self, n: int) -> None:
        self.tag = uuid.uuid4().hex[:6]
        self.switch = f"nhsw-{self.tag}"
        self.names = [f"nh{self.tag}-h{k}" for k in range(1, n + 1)]
        self.made: list[str] = []
        try:
            self._make()
        except BaseException:
            self.close()
            raise

    def _check(self, *args: str) -> None:
        res = _ip(*args)
        if res.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")

    def _make(self) -> None:
        self._check("netns", "add", self.switch)
        self.made.append(self.switch)
        self._check("-n", self.switch, "link", "add", "br0", "type", "bridge")
        self._check("-n", self.switch, "link", "set", "br0", "up")
        for k, ns in enumerate(self.names, 1):
            self._check("netns", "add", ns)
            self.made.append(ns)
            a, b = f"nh{self.tag}s{k}", f"nh{self.tag}h{k}"  # <= 15 characters
            self._check("link", "add", a, "type", "veth", "peer", "name", b)
            self._check("link", "set", a, "netns", self.switch)
            self._check("-n", self.switch, "link", "set", a, "master", "br0", "up")
            self._check("link", "set", b, "netns", ns)
            self._check("-n", ns, "addr", "add", f"{self.address(k)}/24", "dev", b)
            self._check("-n", ns, "link", "set", b, "up")
            self._check("-n", ns, "link", "set", "lo", "up")

    @staticmethod
    def address(k: int) -> str:
        return f"{SUBNET}.{k}"

    def run(self, k: int, *nhfleet_args: str, log: Path) -> subprocess.Popen[bytes]:
        """``nhfleet ARGS`` inside host ``k`` (1-based)."""
        with open(log, "wb") as f:  # the child keeps its own copy of the descriptor
            return subprocess.Popen(["ip", "netns", "exec", self.names[k - 1],
                                     sys.executable, "-m", "nhfleet", *nhfleet_args],
                                    stdout=f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, cwd=REPO)

    def close(self) -> None:
        for ns in reversed(self.made):  # the veth pairs go with their namespaces
            _ip("netns", "del", ns)
        self.made.clear()


def _netns_reason() -> str | None:
    if sys.platform != "linux":
        return f"network namespaces are Linux-only, not {sys.platform}"
    if os.geteuid() != 0:
        return "network namespaces and veth pairs need root"
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    probe = f"nhprobe-{uuid.uuid4().hex[:6]}"
    res = _ip("netns", "add", probe)
    if res.returncode != 0:
        return f"cannot create a network namespace: {res.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    reason = _netns_reason()
    if reason:
        pytest.skip(reason)
    h = Hosts(4)
    try:
        yield h
    finally:
        h.close()


def _finish(procs: dict[str, subprocess.Popen[bytes]], logs: Path, prefix: str,
            timeout: float) -> None:
    """Wait for every part to end by itself; fail naming the first that did not."""
    deadline = time.monotonic() + timeout
    try:
        for name, p in procs.items():
            try:
                p.wait(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} did not end by itself:\n"
                            + (logs / f"{name}.log").read_text(errors="replace")[-3000:])
            assert p.returncode == 0, f"{name} exited with {p.returncode}:\n" + \
                (logs / f"{name}.log").read_text(errors="replace")[-3000:]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        kill_all(prefix)


def test_lockstep_over_four_hosts_is_bit_identical_to_one_host(
        hosts: Hosts, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    reference = host_reference_run(tmp_path_factory.getbasetemp(), CASE1)
    prefix = f"nhtest/netns-{uuid.uuid4().hex[:8]}"
    router = f"tcp/{hosts.address(1)}:7447"
    common = ["--prefix", prefix, "--progress-interval", "10"]
    t0 = time.monotonic()
    procs = {
        "router": hosts.run(1, "run", str(CASE1), "--out", str(tmp_path / "h1"), "--only",
                            "router", "--listen", router, *common, log=tmp_path / "router.log"),
        "core": hosts.run(2, "run", str(CASE1), "--out", str(tmp_path / "h2"), "--only",
                          "emulator,recorder", "--connect", router, *common,
                          log=tmp_path / "core.log"),
        "agents-1-2": hosts.run(3, "run", str(CASE1), "--out", str(tmp_path / "h3"),
                                "--robots", "1-2", "--connect", router, *common,
                                log=tmp_path / "agents-1-2.log"),
        "agents-3-4": hosts.run(4, "run", str(CASE1), "--out", str(tmp_path / "h4"),
                                "--robots", "3-4", "--connect", router, *common,
                                log=tmp_path / "agents-3-4.log"),
    }
    _finish(procs, tmp_path, prefix, timeout=240)
    wall = time.monotonic() - t0
    run = tmp_path / "h2"
    assert read_summary(run)["recording"]["complete"]
    a, b = read_trajectory(run), read_trajectory(reference)
    for key in sorted(set(b) - WALL_ARRAYS):
        assert a[key].tobytes() == b[key].tobytes(), f"{key} differs from the one-host run"
    print(f"\nCase 1 lockstep over 4 namespaces: {wall:.1f} s wall")


def test_two_meshed_routers_realtime_converges(hosts: Hosts, tmp_path: Path) -> None:
    prefix = f"nhtest/mesh-{uuid.uuid4().hex[:8]}"
    r1, r2 = f"tcp/{hosts.address(1)}:7447", f"tcp/{hosts.address(4)}:7447"
    common = ["--clock", "realtime", "--prefix", prefix, "--progress-interval", "10"]
    t0 = time.monotonic()
    procs = {
        # each router connects to the other: whichever starts first retries until the
        # other listens
        "router-1": hosts.run(1, "run", str(CASE2), "--out", str(tmp_path / "h1"), "--only",
                              "router", "--listen", r1, "--mesh", r2, *common,
                              log=tmp_path / "router-1.log"),
        "core": hosts.run(2, "run", str(CASE2), "--out", str(tmp_path / "h2"), "--only",
                          "emulator,recorder", "--connect", r1, *common,
                          log=tmp_path / "core.log"),
        "agents-1-2": hosts.run(3, "run", str(CASE2), "--out", str(tmp_path / "h3"),
                                "--robots", "1-2", "--connect", r1, *common,
                                log=tmp_path / "agents-1-2.log"),
        # the second site: its own router, meshed with the first, and its agents on it
        "router-2+agents-3-4": hosts.run(4, "run", str(CASE2), "--out", str(tmp_path / "h4"),
                                         "--only", "router,agents", "--robots", "3-4",
                                         "--listen", r2, "--mesh", r1, *common,
                                         log=tmp_path / "router-2+agents-3-4.log"),
    }
    _finish(procs, tmp_path, prefix, timeout=240)
    wall = time.monotonic() - t0
    # the agents on host 4 talked to their own router only
    agent_log = (tmp_path / "h4" / "logs" / "agent-3.log").read_text(errors="replace")
    assert "Unable to connect" not in agent_log
    s = read_summary(tmp_path / "h2")
    assert s["recording"]["complete"], s["recording"]
    z = read_trajectory(tmp_path / "h2")["z"]
    start, end = np.abs(z[0]).max(), np.abs(z[-1]).max()
    assert end < 0.05 * start, (start, end)
    print(f"\nCase 2 realtime, two meshed routers over 4 namespaces: {wall:.1f} s wall; "
          f"|z| {start:.2f} -> {end:.2e}")


def test_parts_on_loopback_match_the_whole_run(tmp_path: Path) -> None:
    """The split flags without namespaces (no root needed): four parts of one fleet, each a
    `nhfleet run`, on loopback; lockstep bit-identical to the whole fleet in one run; bad
    --only/--robots refused with the fix."""
    from nhfleet.agents.errors import ConfigError
    from runtime_helpers import NHFLEET, free_port, run_fleet

    from nhfleet.launcher import parse_only

    assert parse_only(None, "1-2") == {"agents"}
    assert parse_only("router,agents", "3-4") == {"router", "agents"}
    with pytest.raises(ConfigError, match="subset of router,emulator,recorder,agents"):
        parse_only("router,bogus", None)
    with pytest.raises(ConfigError, match="add agents to --only"):
        parse_only("router", "1-2")

    whole = tmp_path / "whole"
    res = run_fleet(CASE1, whole, "--duration", "2", "--quiet", tag="whole")
    assert res.returncode == 0, res.stderr
    port, prefix = free_port(), f"nhtest/parts-{uuid.uuid4().hex[:8]}"
    router = f"tcp/127.0.0.1:{port}"
    common = ["--duration", "2", "--prefix", prefix, "--quiet"]
    parts = {
        "router": ["--only", "router", "--listen", router],
        "core": ["--only", "emulator,recorder", "--connect", router],
        "agents-1-2": ["--robots", "1-2", "--connect", router],
        "agents-3-4": ["--robots", "3-4", "--connect", router],
    }
    procs = {}
    for name, flags in parts.items():
        with open(tmp_path / f"{name}.log", "wb") as log:
            procs[name] = subprocess.Popen(
                [*NHFLEET, "run", str(CASE1), "--out", str(tmp_path / name), *flags, *common],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO)
    _finish(procs, tmp_path, prefix, timeout=120)
    a, b = read_trajectory(tmp_path / "core"), read_trajectory(whole)
    for key in sorted(set(b) - WALL_ARRAYS):
        assert a[key].tobytes() == b[key].tobytes(), key
    assert "has ended; exiting" in (tmp_path / "router" / "logs" / "router.log").read_text()
