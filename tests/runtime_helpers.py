"""Helpers of the runtime tests: free ports, unique prefixes, config variants, fleet runs.

Every fleet a test starts listens on its own free loopback port with its own key prefix,
so tests (and other people's runs on the default port 7447) never see each other.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from config_helpers import write_config

from nhfleet.procfs import fleet_pids

__all__ = [
    "REPO",
    "CONFIGS",
    "NHFLEET",
    "INTERRUPTED_S",
    "free_port",
    "unique_prefix",
    "write_config",
    "fleet_command",
    "run_fleet",
    "processes_with",
    "wait_for_port",
    "hit_mid_run",
    "role_pid",
]

REPO = Path(__file__).resolve().parents[1]
#: The ``nhfleet`` console command of this interpreter's environment.
NHFLEET = [sys.executable, "-c", "import sys; from nhfleet.cli import main; sys.exit(main())"]
CONFIGS = REPO / "configs"
#: Simulated seconds of a Case 1 run that a test interrupts once it is under way: long
#: enough that no hour finishes it first (in lockstep it has run at up to 36x real time
#: here, and the interrupt comes a fraction of a second into its samples).
INTERRUPTED_S = 300.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def unique_prefix(tag: str) -> str:
    """A key prefix no other run uses."""
    return f"nhtest/{tag}-{uuid.uuid4().hex[:10]}"


def fleet_command(config: Path | str, out: Path, port: int, prefix: str, *extra: str
                  ) -> list[str]:
    """``nhfleet run`` on its own port and prefix."""
    return [*NHFLEET, "run", str(config), "--out", str(out),
            "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, *extra]


def run_fleet(config: Path | str, out: Path, *extra: str, timeout: float = 240.0,
              tag: str = "run") -> subprocess.CompletedProcess[str]:
    """Run a fleet to the end; fail the test (after cleaning up) if it does not finish."""
    prefix, port = unique_prefix(tag), free_port()
    cmd = fleet_command(config, out, port, prefix, "--progress-interval", "5", *extra)
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    finally:
        kill_all(prefix, f"127.0.0.1:{port}")


def kill_all(*markers: str) -> None:
    """SIGKILL every live process whose command line contains one of ``markers``."""
    for marker in markers:
        for pid in processes_with(marker):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass


def processes_with(marker: str) -> list[int]:
    """Pids of live processes (not zombies) whose command line contains ``marker``."""
    return list(fleet_pids(marker))


def wait_for_port(port: int, timeout: float = 20.0) -> None:
    """Wait until something listens on 127.0.0.1:``port``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on port {port} after {timeout} s")


def plain_client_config(port: int) -> zenoh.Config:
    """What a foreign client that knows only docs/wire.md writes: client mode, one explicit
    loopback endpoint, multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def put_while_running(proc: subprocess.Popen[str], port: int,
                      messages: list[tuple[str, bytes]], every: float = 0.02) -> None:
    """Put ``messages`` (key, payload) again and again until ``proc`` exits."""
    with zenoh.open(plain_client_config(port)) as session:
        while proc.poll() is None:
            for key, payload in messages:
                session.put(key, payload)
            time.sleep(every)


def lockstep_in_process(name: str, hold: str, duration: float, h: float = 0.02,
                        *, require_regular: bool = False, step: str | None = None,
                        offsets: bool = False, on_period: Any = None) -> np.ndarray:
    """z (K+1, N, 5) of ``configs/<name>.toml`` under the lockstep rules, without a network
    (:func:`nhfleet.net.lockstep.simulate_lockstep`, the same core the networked fleet uses).

    ``require_regular`` fails if any period needed the saturated fallback. ``step`` selects
    the period's implementation (``"c"``, ``"python"``; default: as an agent process would
    choose). ``offsets`` applies the scenario's formation offsets (Eq. 34); without it a
    formation scenario runs as plain consensus. ``on_period(k, agents)`` is called after
    every period.
    """
    import dataclasses

    from nhfleet.net.config.runtime import load_runtime
    from nhfleet.net.config.scenario import load_scenario
    from nhfleet.net.lockstep import simulate_lockstep

    sc = load_scenario(CONFIGS / f"{name}.toml")
    if not offsets and sc.offsets is not None:
        plain = dataclasses.replace(sc.law, offsets=None)
        sc = dataclasses.replace(sc, law=plain, z0=sc.z0, q0=sc.q0)
    sc = dataclasses.replace(sc, duration=duration)
    rc = dataclasses.replace(load_runtime(sc), hold=hold, period_s=h)
    run = simulate_lockstep(sc, rc, step=step, on_period=on_period)
    assert not (require_regular and run.saturated_periods), \
        f"{run.saturated_periods} periods left the regular set"
    return run.z


def hit_mid_run(cmd: list[str], port: int, prefix: str, after_samples: int,
                hit: Any, robot: int = 3, timeout: float = 240.0
                ) -> tuple[int, str, list[int]]:
    """Start the fleet ``cmd`` (``fleet_command``), call ``hit(session)`` once robot
    ``robot`` has published ``after_samples`` states, and wait for the run to end.

    Returns (exit code, output, the pids of the fleet still alive once it ended), after
    killing whatever is left.
    """
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    seen, due = [0], threading.Event()
    left: list[int] = []
    try:
        wait_for_port(port)
        with zenoh.open(plain_client_config(port)) as session:
            def count(_sample: zenoh.Sample) -> None:
                seen[0] += 1
                if seen[0] == after_samples:
                    due.set()

            with session.declare_subscriber(f"{prefix}/robot/{robot}/state", count):
                assert due.wait(120), f"robot {robot} never got that far"
                hit(session)
        output, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
        time.sleep(0.5)
        left = processes_with(prefix) + processes_with(f"127.0.0.1:{port}")
        kill_all(prefix, f"127.0.0.1:{port}")
    return proc.returncode, output, left


def agent_pid(prefix: str, robot: int, timeout: float = 10.0) -> int:
    """Robot ``robot``'s agent process under ``prefix`` (its command line, or its title
    once forked: ``nhfleet agent <i> <prefix>``), looked for over ``timeout`` s (a forked
    child takes its title a moment after it starts)."""
    deadline = time.time() + timeout
    while True:
        for pid in processes_with(prefix):
            try:
                cmd = open(f"/proc/{pid}/cmdline").read().replace("\0", " ")
            except OSError:
                continue
            if f"--robot {robot} " in cmd + " " or f"agent {robot} " in cmd:
                return pid
        if time.time() > deadline:
            raise LookupError(f"no agent {robot} running under {prefix}")
        time.sleep(0.05)


def role_pid(prefix: str, role: str) -> int:
    """A fleet process by its title, ``nhfleet <role> ...`` (the router's names its
    ``--exit-after-fleet`` prefix)."""
    for pid in processes_with(prefix):
        try:
            cmd = open(f"/proc/{pid}/cmdline").read().replace("\0", " ")
        except OSError:
            continue
        if cmd.startswith(f"nhfleet {role} "):
            return pid
    raise LookupError(f"no {role} running under {prefix}")


def missed_while_down(traj: Any, restart: dict[str, Any]) -> int:
    """The recorded samples put after the old recorder's last commit and before the new one
    started: those it can only have asked for again (the robots' caches, the emulator's
    recent states), each filed once."""
    put = traj["publish_wall_s"]
    assert restart["flushed_wall"] is not None, restart
    return int(((put > restart["flushed_wall"]) & (put < restart["wall"])).sum())
