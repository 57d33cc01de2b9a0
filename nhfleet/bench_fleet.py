"""Benchmarks of the networked fleet: realtime capacity, lockstep speed, the emulator, Zenoh.

Every figure comes from a real run of real processes on this machine: ``nhfleet run`` as a
subprocess (its own loopback port and key prefix), read back from its ``summary.json``
(the agents' last status reports carry their CPU time and memory), or raw Zenoh clients
through a router, as a floor to compare with, measured in the same call.

* :func:`fleet_run`: one networked run and its figures (publish lag, missing samples, lost
  messages, CPU per robot-period, agent PSS, delivery error, start-up, speed), and where
  the machine's CPU went while the fleet ran, per process role (:class:`RoleCpu`).
* :func:`zenoh_round_trip`: ping-pong between two client processes through a router: the
  floor of a lockstep barrier per period.
* :func:`emulator_saturation`: deliveries per second the emulator sustains against raw
  publish/subscribe of the same payload through the same router.
* :func:`lockstep_floor`: wall time per grant of the lockstep pattern with bare robot
  processes (one bundle in, one reply out, through a router): the floor of a lockstep
  fleet of that size.
* :func:`messaging_floor`: CPU per period of a bare 50 Hz loop that does what an agent does
  besides its law (sleep to the period, take ``D`` messages, publish one), with and without
  a Zenoh session: the least any robot process of this stack can cost.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from nhfleet.procfs import cpu_seconds, kind
from nhfleet.procfs import role as procfs_role

__all__ = ["fleet_run", "agent_phases", "RoleCpu", "zenoh_round_trip", "emulator_saturation",
           "messaging_floor", "lockstep_floor", "PAYLOAD_BYTES"]

#: Size of a payload like a robot's ``state`` message, bytes.
PAYLOAD_BYTES = 330  # about a State sample on the wire (see _state_payload)
_NHFLEET = [sys.executable, "-m", "nhfleet"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"no router on port {port}")


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


class RoleCpu(threading.Thread):
    """The CPU time of one fleet's processes, per role, polled from ``/proc`` (Linux).

    A fleet process's command line starts with its title (``nhfleet <role> ...``, see
    :func:`nhfleet.net.lifecycle.set_process_title`) and names the fleet's key prefix (the
    router's, in its ``--exit-after-fleet``): every process whose command line holds
    ``marker`` is counted under its role (``agent``, ``emulator``, ``recorder``,
    ``router``, ``run`` for the launcher, ``forkserver``, as :mod:`nhfleet.procfs`
    reads a title; ``other`` before a process's title is set). Each poll also reads the
    machine's busy and total time (``/proc/stat``), so that :meth:`window` can say how much
    of the machine was busy meanwhile.

    Polled every ``interval`` s (the fleet's command lines and ``stat`` at each poll, any
    other process's command line once: a few ms a poll for 100 robots). A process that
    exits keeps its last polled time (at most ``interval`` of it is missed).
    """

    def __init__(self, marker: str, interval: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.marker = marker
        self.interval = interval
        #: (wall time, {role: cumulative CPU s}, machine busy s, machine total s)
        self.samples: list[tuple[float, dict[str, float], float, float]] = []
        self._roles: dict[str, str | None] = {}  # pid -> role; None: not this fleet's
        self._cpu: dict[str, tuple[str, float]] = {}
        self._tck = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self._finished = threading.Event()

    def _role(self, pid: str) -> str | None:
        """The kind of a fleet process (None: not one of this fleet's). Read at every poll
        for the fleet's own: a robot forked by the fork server bears the server's title
        until it sets its own; any other process is never looked at again."""
        if self._roles.get(pid, "") is None:
            return None
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                line = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            return None  # gone, or not ours to read
        if self.marker not in line:
            self._roles[pid] = None
            return None
        # before its title is set (a moment after its start): "other"
        role = kind(procfs_role(line)) if line.startswith("nhfleet ") else "other"
        self._roles[pid] = role
        return role

    def poll(self) -> None:
        """One sample of every fleet process's CPU and of the machine's."""
        try:
            pids = [p for p in os.listdir("/proc") if p.isdigit()]
            with open("/proc/stat") as f:
                cpu = [int(v) for v in f.readline().split()[1:]]
        except OSError:
            return
        for pid in pids:
            role = self._role(pid)
            if role is not None and (used := cpu_seconds(pid)) is not None:
                self._cpu[pid] = (role, used)
        by_role: dict[str, float] = {}
        for role, t in self._cpu.values():
            by_role[role] = by_role.get(role, 0.0) + t
        idle = cpu[3] + (cpu[4] if len(cpu) > 4 else 0)
        total = sum(cpu[:8])
        self.samples.append((time.time(), by_role, (total - idle) / self._tck,
                             total / self._tck))

    def start(self) -> None:
        """Poll once now (a window may start at once), then every ``interval`` s."""
        self.poll()
        super().start()

    def run(self) -> None:
        while not self._finished.wait(self.interval):
            self.poll()

    def stop(self) -> None:
        """Stop polling (after one last poll)."""
        self._finished.set()
        self.join(timeout=5.0)
        self.poll()

    def window(self, t0: float, t1: float) -> dict[str, Any] | None:
        """The CPU each role used from wall time ``t0`` to ``t1`` (interpolated between
        polls), s, of each role seen by a poll (a process that came and went between two
        polls is not); and the machine's busy share over that time (every process, the
        fleet's and any other), in [0, 1]. None if the polls do not span the window."""
        s = self.samples
        if len(s) < 2 or not (s[0][0] <= t0 < t1 <= s[-1][0]):
            return None

        def at(t: float, value: Any) -> float:
            j = next(k for k in range(1, len(s)) if s[k][0] >= t)
            (ta, *a), (tb, *b) = s[j - 1], s[j]
            w = (t - ta) / (tb - ta) if tb > ta else 1.0
            va, vb = value(a), value(b)
            return va + w * (vb - va)

        roles = sorted({r for _, by_role, _, _ in s for r in by_role})
        cpu = {r: max(0.0, at(t1, lambda x, r=r: x[0].get(r, 0.0))
                      - at(t0, lambda x, r=r: x[0].get(r, 0.0))) for r in roles}
        busy = at(t1, lambda x: x[1]) - at(t0, lambda x: x[1])
        total = at(t1, lambda x: x[2]) - at(t0, lambda x: x[2])
        share = min(1.0, max(0.0, busy / total)) if total > 0 else None  # rounding: [0, 1]
        return {"cpu_s": cpu, "machine_busy_share": share,
                "wall_s": t1 - t0}


def fleet_run(config: str | Path, out: str | Path, *args: str, timeout: float = 900.0
              ) -> dict[str, Any]:
    """Run ``nhfleet run CONFIG --out OUT ARGS`` on a fresh port; return its figures.

    Returns
    -------
    dict
        ``n``, ``clock``, ``command_wall_s``, ``startup_s`` (launch to ``go``), ``speedup``
        (simulated seconds per wall second from ``go`` to the last sample),
        ``publish_lag_p99_ms``, ``max_publish_lag_ms``, ``late_periods``, ``missing``,
        ``lost`` (messages neither delivered nor dropped on purpose),
        ``cpu_ms_per_robot_period`` (median over agents, compute and messaging),
        ``agent_pss_mb`` / ``agent_rss_mb`` (median), ``delivery_error_p99_ms`` (delivered
        minus configured delay at the emulator's put, absolute p99), ``returncode``; and
        from ``go`` to the last sample (:class:`RoleCpu`): ``cpu_by_role_s`` (each process
        role's CPU time, s: ``agent`` all robots together, ``emulator``, ``recorder``,
        ``router``, ``run`` the launcher), ``cpu_ms_per_robot_period_by_role`` (the same
        per robot-period of that time) and ``machine_busy_share`` (of every core, busy).
    """
    port = _free_port()
    prefix = f"nhbench/{uuid.uuid4().hex[:10]}"
    cmd = [*_NHFLEET, "run", str(config), "--out", str(out), "--listen",
           f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--quiet", *args]
    watch = RoleCpu(prefix)
    watch.start()
    started = time.time()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    finally:
        watch.stop()
    wall = time.time() - started
    try:
        summary = json.loads((Path(out) / "summary.json").read_text())
    except (OSError, ValueError):
        return {"returncode": proc.returncode, "error": proc.stderr[-2000:],
                "command_wall_s": wall}
    figures = summary_figures(summary, started)
    return {**figures, **_cpu_figures(watch, summary, figures), "returncode": proc.returncode,
            "command_wall_s": wall}


def _cpu_figures(watch: RoleCpu, summary: dict[str, Any], figures: dict[str, Any]
                 ) -> dict[str, Any]:
    """Where the CPU went from ``go`` to the last sample (see :func:`fleet_run`)."""
    rec = summary.get("recording", {})
    t0, t1 = rec.get("t0_wall"), rec.get("last_put_wall")
    win = watch.window(t0, t1) if isinstance(t0, float) and isinstance(t1, float) else None
    if win is None:
        return {"cpu_by_role_s": None, "cpu_ms_per_robot_period_by_role": None,
                "machine_busy_share": None}
    period = summary.get("runtime", {}).get("period_s")
    duration = summary.get("config", {}).get("scenario", {}).get("duration_s")
    n = figures.get("n")
    robot_periods = n * duration / period if n and duration and period else None
    return {"cpu_by_role_s": win["cpu_s"],
            "cpu_ms_per_robot_period_by_role": None if not robot_periods else
            {r: 1e3 * c / robot_periods for r, c in win["cpu_s"].items()},
            "machine_busy_share": win["machine_busy_share"]}


def agent_phases(agents: dict[str, Any]) -> dict[str, float] | None:
    """Where an agent's CPU went from ``go``, us per period, the median over the robots of
    each phase of its final status' ``cpu_phases_s`` (its main thread: ``take`` the
    bundles, ``integrate`` the periods, ``put`` the samples) and ``other``: the rest of its
    ``cpu_s`` (its Zenoh threads, its statuses, its collector). None without them (a
    robot that was not there at the end, an older agent)."""
    rows = []
    for a in agents.values():
        phases, cpu, periods = a.get("cpu_phases_s"), a.get("cpu_s"), a.get("periods")
        if not (isinstance(phases, dict) and isinstance(cpu, float) and periods):
            continue
        row = {k: 1e6 * float(v) / periods for k, v in phases.items()}
        row["other"] = 1e6 * cpu / periods - sum(row.values())
        rows.append(row)
    if not rows:
        return None
    return {k: float(statistics.median(r[k] for r in rows)) for k in rows[0]}


def summary_figures(summary: dict[str, Any], launched: float | None = None) -> dict[str, Any]:
    """The benchmark's figures of one run's ``summary.json`` (see :func:`fleet_run`)."""
    rec, net = summary.get("recording", {}), summary.get("network", {})
    runtime = summary.get("runtime", {})
    n = len(summary.get("config", {}).get("initial", {}).get("z", [])) or None
    agents = summary.get("agents", {})
    cpu = [1e3 * a["cpu_s"] / a["periods"] for a in agents.values()
           if isinstance(a.get("cpu_s"), float) and a.get("periods")]
    pss = [a["pss_mb"] for a in agents.values() if isinstance(a.get("pss_mb"), float)]
    rss = [a["rss_mb"] for a in agents.values() if isinstance(a.get("rss_mb"), float)]
    tot = net.get("totals", {}) or {}
    sent, delivered = tot.get("sent", 0), tot.get("delivered", 0)
    dropped, pending = tot.get("dropped", 0), tot.get("undelivered_at_end", 0)
    err = (net.get("delay_minus_configured_s") or {}).get("abs_p99")
    lag99, lagmax = rec.get("publish_lag_p99_s"), rec.get("max_publish_lag_s")
    t0 = rec.get("t0_wall")
    duration = summary.get("config", {}).get("scenario", {}).get("duration_s")
    last_put = rec.get("last_put_wall")
    return {
        "n": n,
        "clock": runtime.get("clock"),
        "startup_s": None if launched is None or t0 is None else t0 - launched,
        "speedup": None if not (t0 and duration and last_put) else
        duration / max(last_put - t0, 1e-9),
        "publish_lag_p99_ms": None if lag99 is None else 1e3 * lag99,
        "max_publish_lag_ms": None if lagmax is None else 1e3 * lagmax,
        "late_periods": rec.get("late_periods"),
        "missing": rec.get("missing_samples"),
        "lost": sent - delivered - dropped - pending,
        "dropped": dropped,
        "cpu_ms_per_robot_period": _median(cpu),
        "agent_cpu_us_per_period_by_phase": agent_phases(agents),
        "agent_pss_mb": _median(pss),
        "agent_rss_mb": _median(rss),
        "delivery_error_p99_ms": None if err is None else 1e3 * err,
        "complete": rec.get("complete"),
    }


# ------------------------------------------------------------------- raw Zenoh, as a floor
def _client(port: int):  # type: ignore[no-untyped-def]
    """A client session as every fleet process opens one (its Zenoh runtime included)."""
    from nhfleet.net.session import open_session

    return open_session([f"tcp/127.0.0.1:{port}"])


def _router(port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-m", "nhfleet.net.router", "--listen",
                             f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    _wait_port(port)
    return proc


def _pong(port: int, prefix: str, seconds: float) -> None:
    """Echo every ``<prefix>/ping`` payload on ``<prefix>/pong`` (a helper process)."""
    from nhfleet.net.session import state_publisher_options

    with _client(port) as session:
        pub = session.declare_publisher(f"{prefix}/pong", **state_publisher_options())
        with session.declare_subscriber(f"{prefix}/ping",
                                        lambda s: pub.put(s.payload.to_bytes())):
            time.sleep(seconds)


def zenoh_round_trip(count: int = 2000) -> dict[str, Any]:
    """Round trips of a state-sized payload between two client processes via a router.

    Returns ``rtt_p50_ms``, ``rtt_p99_ms`` and ``count``.
    """
    from nhfleet.net.session import state_publisher_options

    port, prefix = _free_port(), f"nhbench/{uuid.uuid4().hex[:8]}"
    router = _router(port)
    ponger = subprocess.Popen([sys.executable, "-m", "nhfleet.bench_fleet", "pong",
                               str(port), prefix, str(30.0)])
    rtts: list[float] = []
    try:
        got = threading.Event()
        with _client(port) as session:
            pub = session.declare_publisher(f"{prefix}/ping", **state_publisher_options())
            with session.declare_subscriber(f"{prefix}/pong", lambda s: got.set()):
                payload = b"p" * PAYLOAD_BYTES
                deadline = time.time() + 10.0
                while time.time() < deadline:  # until the ponger answers
                    got.clear()
                    pub.put(payload)
                    if got.wait(0.2):
                        break
                for _ in range(count):
                    got.clear()
                    t0 = time.perf_counter()
                    pub.put(payload)
                    if not got.wait(1.0):
                        continue
                    rtts.append(time.perf_counter() - t0)
    finally:
        ponger.kill()
        router.kill()
    rtts.sort()
    pick = (lambda q: 1e3 * rtts[min(len(rtts) - 1, int(q * len(rtts)))]) if rtts else None
    return {"count": len(rtts), "rtt_p50_ms": pick(0.5) if pick else None,
            "rtt_p99_ms": pick(0.99) if pick else None}


# ---------------------------------------------------------------------- emulator saturation
def _sink(port: int, key: str, seconds: float, out: str) -> None:
    """Count the samples on ``key``; write ``[first, last, count]`` to ``out``.

    Writes ``out + ".ready"`` once subscribed, so the parent starts the driver only then;
    counts until the stream has been idle for a second after its first sample, or for at
    most ``seconds`` (a loaded machine may start the emulator late: a fixed window cut the
    stream off before its first delivery).
    """
    import msgpack

    stamps: list[float] = []

    def count(sample: Any) -> None:
        if key.endswith("/inbox"):  # bundles: count the deliveries they carry
            now = time.time()
            stamps.extend([now] * len(msgpack.unpackb(sample.payload.to_bytes())["d"]))
        else:
            stamps.append(time.time())

    with _client(port) as session, session.declare_subscriber(key, count):
        Path(out + ".ready").write_text("")
        deadline = time.time() + seconds
        while time.time() < deadline:
            time.sleep(0.1)
            if stamps and time.time() - stamps[-1] > 1.0:
                break
    Path(out).write_text(json.dumps([stamps[0], stamps[-1], len(stamps)] if stamps else []))


def _start_sink(port: int, key: str, seconds: float, out: Path) -> subprocess.Popen:
    """Start a :func:`_sink` process and wait until it is subscribed."""
    sink = subprocess.Popen([sys.executable, "-m", "nhfleet.bench_fleet", "sink",
                             str(port), key, str(seconds), str(out)])
    ready = Path(str(out) + ".ready")
    deadline = time.time() + 30.0
    while not ready.exists() and sink.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # the router propagates the subscription's interest
    return sink


def _rate(path: str) -> float | None:
    data = json.loads(Path(path).read_text() or "[]")
    if len(data) != 3 or data[2] < 2:
        return None
    return (data[2] - 1) / max(data[1] - data[0], 1e-9)


def emulator_saturation(robots: int = 16, seconds: float = 4.0) -> dict[str, Any]:
    """Deliveries per second of the emulator at saturation, and raw pub/sub beside it.

    A driver process stands in for ``robots`` agents on a ring with chords (degree 4): it
    holds their liveliness tokens, answers ``start`` with their ``init`` samples and then
    puts state samples as fast as it can; a sink process counts the deliveries the emulator
    bundles on every inbox. The raw figure is the same driver putting the same payloads on one key
    that the sink counts, through the same router.
    """
    from nhfleet.generate import generate

    port = _free_port()
    router = _router(port)
    tmp = Path(tempfile.mkdtemp(prefix="nhbench-"))
    out: dict[str, Any] = {"robots": robots,
                           "payload_bytes": len(_state_payload(1, 0))}
    try:
        cfg = tmp / "sat.toml"
        cfg.write_text(generate(robots=robots, graph="ring-chords", degree=min(4, robots - 1),
                                law=22, duration=1000.0, seed=1))
        # raw: driver -> router -> sink, same payload size
        prefix = f"nhbench/{uuid.uuid4().hex[:8]}"
        sink = _start_sink(port, f"{prefix}/raw", seconds + 30.0, tmp / "raw.json")
        subprocess.run([sys.executable, "-m", "nhfleet.bench_fleet", "drive-raw", str(port),
                        f"{prefix}/raw", str(seconds)], check=True)
        sink.wait(timeout=60)
        out["raw_msgs_per_s"] = _rate(str(tmp / "raw.json"))
        # the emulator: driver -> router -> emulator -> router -> sink
        prefix = f"nhbench/{uuid.uuid4().hex[:8]}"
        common = [str(cfg), "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix]
        emu = subprocess.Popen([*_NHFLEET, "emulator", *common], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        sink = _start_sink(port, f"{prefix}/robot/*/inbox", seconds + 60.0,
                           tmp / "emu.json")
        subprocess.run([sys.executable, "-m", "nhfleet.bench_fleet", "drive-fleet",
                        str(port), str(cfg), prefix, str(seconds)], check=True, timeout=60)
        sink.wait(timeout=90)
        emu.kill()
        out["emulator_deliveries_per_s"] = _rate(str(tmp / "emu.json"))
        raw, emu_rate = out["raw_msgs_per_s"], out["emulator_deliveries_per_s"]
        out["ratio"] = None if not (raw and emu_rate) else emu_rate / raw
    finally:
        router.kill()
    return out


def _drive_raw(port: int, key: str, seconds: float) -> None:
    from nhfleet.net.session import state_publisher_options

    payload = _state_payload(1, 0)
    with _client(port) as session:
        pub = session.declare_publisher(key, **state_publisher_options())
        end = time.time() + seconds
        while time.time() < end:
            for _ in range(100):
                pub.put(payload)


def _state_payload(robot: int, seq: int) -> bytes:
    from nhfleet.net.wire import State

    v5 = (0.125, -0.25, 0.5, 0.75, -1.0)
    return State(robot=robot, seq=seq, t=seq * 0.02, z=v5, q=v5, zdot=v5, u=v5[:3],
                 nu=v5[:3], margins=(0.5, 0.5), margins_min=(0.5, 0.5), saturated=False,
                 chart=0, stale=[], last=False, tw=time.time()).to_wire()


def _drive_fleet(port: int, config: str, prefix: str, seconds: float) -> None:
    """Stand in for every agent and the recorder of ``config`` and flood the emulator."""
    from nhfleet.net.config.scenario import load_scenario
    from nhfleet.net.session import Mailbox, state_publisher_options
    from nhfleet.net.wire import Init, Keys

    n = load_scenario(config).n
    keys = Keys(prefix)
    mail = Mailbox()
    with _client(port) as session:
        live = session.liveliness()
        tokens = [live.declare_token(keys.alive(i)) for i in range(1, n + 1)]
        tokens.append(live.declare_token(keys.recorder_alive))
        sub = session.declare_subscriber(f"{prefix}/robot/*/clock", mail)
        pubs = {i: session.declare_publisher(keys.state(i), **state_publisher_options())
                for i in range(1, n + 1)}
        started: set[str] = set()
        deadline = time.time() + 30.0
        while len(started) < n and time.time() < deadline:
            item = mail.get(0.1)
            if item is not None:
                started.add(item.key)
        v5 = (0.125, -0.25, 0.5, 0.75, -1.0)
        for i, pub in pubs.items():
            pub.put(Init(robot=i, seq=-1, t=0.0, z=v5, q=v5, tw=time.time()).to_wire())
        end = time.time() + seconds
        seq = 0
        while time.time() < end:
            for i, pub in pubs.items():
                pub.put(_state_payload(i, seq))
            seq += 1
        time.sleep(1.0)
        sub.undeclare()
        for tok in tokens:
            tok.undeclare()


# ---------------------------------------------------------------------- messaging floor
def _feed(port: int, prefix: str, fan_in: int, period: float, seconds: float) -> None:
    """Put ``fan_in`` state-sized payloads on ``<prefix>/in/<j>`` every ``period`` s."""
    from nhfleet.net.session import state_publisher_options

    with _client(port) as session:
        pubs = [session.declare_publisher(f"{prefix}/in/{j}", **state_publisher_options())
                for j in range(fan_in)]
        t0, k = time.time(), 0
        while time.time() - t0 < seconds:
            k += 1
            for j, pub in enumerate(pubs):
                pub.put(_state_payload(j + 1, k))
            time.sleep(max(0.0, t0 + k * period - time.time()))


def _bare(port: int, prefix: str, period: float, seconds: float, out: str) -> None:
    """An agent without its law: each period sleep to the boundary, decode what came, put
    one state; write the CPU seconds per period of the whole process (every thread).
    ``port`` 0: the same loop with no Zenoh session at all."""
    import contextlib

    import msgpack

    from nhfleet.net.session import Mailbox, state_publisher_options

    mail = Mailbox()
    with contextlib.ExitStack() as stack:
        put = None
        if port:
            session = stack.enter_context(_client(port))
            # as a realtime agent takes its deliveries: pulled at each period
            stack.enter_context(mail.subscribe(session, f"{prefix}/in/*", pull=True))
            put = session.declare_publisher(f"{prefix}/out", **state_publisher_options()).put
        time.sleep(1.0)  # settle: declarations, the feeder's first period
        cpu0, t0, k, got = time.process_time(), time.time(), 0, 0
        while time.time() - t0 < seconds:
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.time()))
            for item in mail.drain():
                msgpack.unpackb(item.payload)
                got += 1
            payload = _state_payload(1, k)
            if put is not None:
                put(payload)
        cpu = time.process_time() - cpu0
    Path(out).write_text(json.dumps({"cpu_ms_per_period": 1e3 * cpu / k, "periods": k,
                                     "received": got}))


def messaging_floor(seconds: float = 10.0, fan_ins: tuple[int, ...] = (1, 4),
                    period: float = 0.02) -> dict[str, Any]:
    """CPU per period of a bare robot-like process at ``1 / period`` Hz.

    ``sleep_only``: the loop alone, no Zenoh; ``fan_in_<D>``: a Zenoh client through a
    router taking ``D`` state-sized messages per period (from a feeder process) and putting
    one. An agent adds its law and bookkeeping to this; no robot process of this stack
    (one Python process and one Zenoh session per robot) costs less.
    """
    port, prefix = _free_port(), f"nhbench/{uuid.uuid4().hex[:8]}"
    router = _router(port)
    tmp = Path(tempfile.mkdtemp(prefix="nhbench-floor-"))
    out: dict[str, Any] = {"period_s": period, "seconds": seconds}
    me = [sys.executable, "-m", "nhfleet.bench_fleet"]
    try:
        for name, d in (("sleep_only", None), *((f"fan_in_{d}", d) for d in fan_ins)):
            res = tmp / f"{name}.json"
            feeder = None
            if d:
                feeder = subprocess.Popen([*me, "feed", str(port), prefix, str(d), str(period),
                                           str(seconds + 3.0)])
            subprocess.run([*me, "bare", str(port if d is not None else 0), prefix,
                            str(period), str(seconds), str(res)], check=True,
                           timeout=seconds + 60)
            if feeder is not None:
                feeder.kill()
                feeder.wait()
            out[name] = json.loads(res.read_text())
    finally:
        router.kill()
    return out


# ---------------------------------------------------------------------- lockstep floor
def _echoes(port: int, prefix: str, robots: int, seconds: float) -> None:
    """``robots`` bare lockstep robots, forked from this process before any Zenoh session
    (as the fleet's fork server does): each answers every payload on ``<prefix>/in/<i>``
    (its bundle) with one state-sized payload on ``<prefix>/out/<i>`` (its round), taking
    them as an agent does (a subscriber callback handing them to its thread), no law."""
    children = []
    for i in range(1, robots + 1):
        pid = os.fork()
        if pid == 0:  # the child: its own session
            code = 0
            try:
                _echo(port, prefix, i, seconds)
            except BaseException:  # a helper child says why and exits
                import traceback

                traceback.print_exc()
                code = 1
            os._exit(code)
        children.append(pid)
    for pid in children:
        os.waitpid(pid, 0)


def _echo(port: int, prefix: str, i: int, seconds: float) -> None:
    from nhfleet.net.session import Mailbox, state_publisher_options

    mail = Mailbox()
    with _client(port) as session:
        pub = session.declare_publisher(f"{prefix}/out/{i}", **state_publisher_options())
        with session.declare_subscriber(f"{prefix}/in/{i}", mail):
            payload = _state_payload(i, 0)
            end = time.time() + seconds
            while time.time() < end:
                item = mail.get(timeout=0.5)
                if item is None:
                    continue
                if item.payload == b"end":
                    return
                pub.put(payload)


def lockstep_floor(robots: int, grants: int = 300, bundle_bytes: int = 4 * PAYLOAD_BYTES,
                   seconds: float = 120.0) -> dict[str, Any]:
    """Wall time per grant of the lockstep pattern without the fleet: one process puts each
    of ``robots`` bare robot processes one bundle, waits for every one's reply, and puts the
    next (through a router, every process a client as in the fleet; no law, no emulator's
    bookkeeping, no recorder).

    The floor of a lockstep fleet of that size on this machine, measured in the same run:
    a grant of ``L`` periods of ``h`` cannot go faster than ``L h / grant_wall_s`` x real
    time. Returns ``robots``, ``grants``, ``grant_wall_s`` (median over blocks of 10,
    after a warm-up) and ``grant_wall_p90_s``.
    """
    from nhfleet.net.session import Mailbox, state_publisher_options

    port, prefix = _free_port(), f"nhbench/{uuid.uuid4().hex[:8]}"
    router = _router(port)
    me = [sys.executable, "-m", "nhfleet.bench_fleet"]
    echoes = subprocess.Popen([*me, "echoes", str(port), prefix, str(robots), str(seconds)])
    mail = Mailbox()
    blocks: list[float] = []
    try:
        with _client(port) as session:
            pubs = [session.declare_publisher(f"{prefix}/in/{i}", **state_publisher_options())
                    for i in range(1, robots + 1)]
            with session.declare_subscriber(f"{prefix}/out/*", mail):
                bundle = b"b" * bundle_bytes
                deadline = time.time() + seconds

                def grant(wait: float) -> bool:
                    for pub in pubs:
                        pub.put(bundle)
                    heard: set[str] = set()
                    until = time.time() + wait
                    while len(heard) < robots and time.time() < until:
                        item = mail.get(timeout=0.1)
                        if item is not None:
                            heard.add(item.key)
                    return len(heard) == robots

                while not grant(1.0):  # until every robot answers (they start up)
                    if time.time() > deadline:
                        raise TimeoutError(f"{robots} bare robots did not all answer")
                for _ in range(min(20, grants)):  # warm-up
                    grant(10.0)
                t0, done = time.perf_counter(), 0
                while done < grants and time.time() < deadline:
                    if not grant(10.0):
                        raise TimeoutError("a bare robot stopped answering")
                    done += 1
                    if done % 10 == 0:
                        now = time.perf_counter()
                        blocks.append((now - t0) / 10)
                        t0 = now
                for pub in pubs:
                    pub.put(b"end")
                time.sleep(0.2)
    finally:
        try:
            echoes.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echoes.kill()
        router.kill()
    blocks.sort()
    return {"robots": robots, "grants": 10 * len(blocks),
            "grant_wall_s": statistics.median(blocks) if blocks else None,
            "grant_wall_p90_s": blocks[int(0.9 * (len(blocks) - 1))] if blocks else None}


def main(argv: list[str] | None = None) -> int:
    """Helper processes of the benchmarks (``python -m nhfleet.bench_fleet ROLE ...``)."""
    parser = argparse.ArgumentParser(prog="python -m nhfleet.bench_fleet")
    parser.add_argument("role", choices=("pong", "sink", "drive-raw", "drive-fleet", "feed",
                                         "bare", "echoes"))
    parser.add_argument("rest", nargs="*")
    args = parser.parse_args(argv)
    r = args.rest
    os.environ.pop("NHFLEET_PARENT_PID", None)
    if args.role == "pong":
        _pong(int(r[0]), r[1], float(r[2]))
    elif args.role == "sink":
        _sink(int(r[0]), r[1], float(r[2]), r[3])
    elif args.role == "drive-raw":
        _drive_raw(int(r[0]), r[1], float(r[2]))
    elif args.role == "feed":
        _feed(int(r[0]), r[1], int(r[2]), float(r[3]), float(r[4]))
    elif args.role == "bare":
        _bare(int(r[0]), r[1], float(r[2]), float(r[3]), r[4])
    elif args.role == "echoes":
        _echoes(int(r[0]), r[1], int(r[2]), float(r[3]))
    else:
        _drive_fleet(int(r[0]), r[1], r[2], float(r[3]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
