"""Helpers of the bridge tests: a fake fleet (a Zenoh router in the test's process and
robot 1's states on a realtime clock), the bridge process, and commands of a known body
velocity."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import vehicles
import zenoh
from nhfleet.net.session import zenoh_config
from nhfleet.net.wire import Estop, Keys, State
from runtime_helpers import REPO, free_port, unique_prefix
from vehicles import Vehicle

__all__ = ["CONFIG", "L_R", "MAV", "closed_form", "command_for", "FakeFleet", "start_bridge",
           "finish", "wait_for", "speed_at", "first_below", "free_port"]

CONFIG = REPO / "configs" / "paper-case1-eq22.toml"
L_R = 0.5  # [robot] l_r_m of that scenario
MAV = vehicles.mavlink


def closed_form(q: tuple[float, ...], nu: tuple[float, ...]) -> tuple[float, float, float]:
    """forward, left, theta_dot of Eq. (2) in the body frame, derived by hand (independent of
    nhfleet.bridge.frames): forward = -2 l nu1 s1 s2, left = l nu1 sin(b1 + b2),
    nu1 sin(b2 - b1)."""
    b1, b2, nu1 = q[3], q[4], nu[0]
    return (-2 * L_R * nu1 * math.sin(b1) * math.sin(b2), L_R * nu1 * math.sin(b1 + b2),
            nu1 * math.sin(b2 - b1))


def command_for(forward: float, yaw_rate: float, theta: float = 0.3
                ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A state (q, nu) whose body velocity is ``forward`` m/s and ``yaw_rate`` rad/s with no
    lateral part: beta1 = pi/2 - a, beta2 = pi/2 + a (left = l nu1 sin(pi) = 0)."""
    # forward = -2 l nu1 cos^2 a and yaw = nu1 sin(2a), so yaw / forward = -tan(a) / l
    assert yaw_rate != 0.0 and forward != 0.0
    a = math.atan(-yaw_rate * L_R / forward)
    nu1 = yaw_rate / math.sin(2 * a)
    return (0.0, 0.0, theta, math.pi / 2 - a, math.pi / 2 + a), (nu1, 0.0, 0.0)


class FakeFleet:
    """A Zenoh router in this process and robot 1's states, published as its agent would."""

    def __init__(self, tag: str) -> None:
        self.port, self.prefix = free_port(), unique_prefix(tag)
        self.keys = Keys(self.prefix)
        self.session = zenoh.open(zenoh_config("router",
                                               listen=[f"tcp/127.0.0.1:{self.port}"]))
        self.q: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 2.0)
        self.nu: tuple[float, ...] = (0.0, 0.0, 0.0)
        self.seq = 0
        #: the fleet's realtime clock: simulated t of a state is its wall time since this
        self.t0_wall = time.time()
        #: publish states this many seconds behind the clock (a stalled agent catching up)
        self.lag = 0.0
        self.publishing = threading.Event()
        self.last_put = 0.0
        self.statuses: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._sub = self.session.declare_subscriber(self.keys.bridge_status(1), self._status)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _status(self, sample: zenoh.Sample) -> None:
        self.statuses.append(msgpack.unpackb(sample.payload.to_bytes()))

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.publishing.is_set():
                tw = time.time()
                s = State(robot=1, seq=self.seq, t=tw - self.t0_wall - self.lag, z=(0.0,) * 5,
                          q=self.q, zdot=(0.0,) * 5, u=(0.0,) * 3, nu=self.nu, tw=tw)
                self.session.put(self.keys.state(1), s.to_wire())
                self.last_put = time.time()
                self.seq += 1
            time.sleep(0.02)

    def command(self, q: tuple[float, ...], nu: tuple[float, ...]) -> None:
        self.q, self.nu = q, nu
        self.publishing.set()

    def estop(self, engaged: bool) -> None:
        self.session.put(self.keys.control_estop, Estop(engaged=engaged, reason="test")
                         .to_wire())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self._sub.undeclare()
        self.session.close()


def start_bridge(fleet: FakeFleet, vehicle: Vehicle, tmp: Path | None, *extra: str,
                 clock: bool = True, command: str | None = "velocity"
                 ) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "nhfleet.bridge.process", str(CONFIG), "--robot", "1",
           "--mavlink", f"tcp:127.0.0.1:{vehicle.port}", "--connect",
           f"tcp/127.0.0.1:{fleet.port}", "--prefix", fleet.prefix,
           *(["--clock", "realtime"] if clock else []),
           *(["--command", command] if command else []),
           *(["--tlog", str(tmp / "bridge-1.tlog")] if tmp is not None else []), *extra]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def finish(proc: subprocess.Popen[str], timeout: float = 10.0) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen[str] | None = None
             ) -> None:
    deadline = time.time() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"bridge exited ({proc.returncode}) waiting for {what}:\n"
                                 f"{finish(proc)}")
        if time.time() > deadline:
            out = finish(proc) if proc is not None else ""
            raise AssertionError(f"timed out waiting for {what}\n{out}")
        time.sleep(0.02)




def speed_at(v: Vehicle, tw: float) -> float:
    """The emulated vehicle's speed at its first physics step at or after ``tw``."""
    return next(p.speed for p in v.track if p.tw >= tw)


def first_below(v: Vehicle, speed: float, after: float) -> float | None:
    """Wall time the vehicle's speed first fell below ``speed`` after ``after``."""
    return next((p.tw for p in v.track if p.tw >= after and p.speed < speed), None)
