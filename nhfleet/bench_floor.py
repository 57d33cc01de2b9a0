"""The realtime floor of the bundled wire (schema v2): bare processes in the fleet's pattern.

What a realtime fleet of N robots does per period, without a law, an emulator's link model
or a recorder: one **sender** process puts each of N **client** processes one bundle-sized
payload (four state-sized deliveries) :data:`~nhfleet.net.wire.BUNDLE_MARGIN_S` before each
period boundary and takes the N states they answer with; each client wakes on its bundle
(as an agent does: a subscriber feeding a :class:`~nhfleet.net.session.Mailbox`, no timer of
its own), decodes it and puts one state-sized payload. Everything goes through one router,
as in a fleet. ``nhfleet bench`` runs this beside the fleet of the same N, in the same run:
the largest N this floor carries within the capacity goal is the yardstick of the fleet's.

Figures per run (:func:`bundle_floor`): clients' lag of each put after its period's
boundary (p99, max, samples more than a period late), bundles a client never got and
states the sender never got (missing), CPU per client-period (median over clients).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

__all__ = ["bundle_floor", "floor_passes"]

_ME = [sys.executable, "-m", "nhfleet.bench_floor"]
#: Deliveries in a floor bundle (the ring-with-chords fleet's in-degree).
FAN_IN = 4


def _bundle_payload(robot: int, k: int, period: float, t0: float) -> bytes:
    """A bundle of :data:`FAN_IN` deliveries like the emulator's (msgpack, same fields),
    with the sender's ``t0`` (an extra field: the client's lag is measured from it)."""
    from nhfleet.net.wire import Bundle, Delivery

    v5 = (0.125, -0.25, 0.5, 0.75, -1.0)
    d = [Delivery(sender=j, seq=k, t=k * period, td=k * period, z=v5, zdot=v5, hist=False,
                  q=v5, tw=time.time()).fields_map() for j in range(1, FAN_IN + 1)]
    return Bundle(robot=robot, t=k * period, tick=True, d=d, extra={"t0": t0}).to_wire()


def _sender(port: int, prefix: str, n: int, period: float, steps: int, out: str) -> None:
    """Put every client its bundle of each period ``k`` at ``t0 + k h - margin`` (``t0``
    half a second after its session is up); take the states in between (a mailbox called
    back per sample, as the emulator's)."""
    import msgpack

    from nhfleet.bench_fleet import _client
    from nhfleet.net.scheduling import claim_cpu
    from nhfleet.net.session import Mailbox, state_publisher_options
    from nhfleet.net.wire import BUNDLE_MARGIN_S

    sys.setswitchinterval(2e-4)  # as the realtime emulator: the same scheduling
    claim_cpu()
    mail = Mailbox()
    got = 0
    late: list[float] = []
    with _client(port) as session, session.declare_subscriber(f"{prefix}/c/*/state", mail):
        pubs = [session.declare_publisher(f"{prefix}/c/{i}/inbox", **state_publisher_options())
                for i in range(1, n + 1)]
        t0 = time.time() + 0.5  # the router learns of every client's subscription
        cpu0 = time.process_time()
        for k in range(steps):
            due = t0 + k * period - BUNDLE_MARGIN_S
            while (left := due - time.time()) > 0:
                item = mail.get(timeout=min(left, 0.05)) if left > 0.001 else None
                if item is None:
                    time.sleep(max(0.0, due - time.time()))
                    continue
                msgpack.unpackb(item.payload)
                got += 1
            late.append(time.time() - due)
            for i, pub in enumerate(pubs, start=1):
                pub.put(_bundle_payload(i, k, period, t0))
        end = time.time() + 2 * period + 1.0
        while got < n * steps and time.time() < end:
            item = mail.get(timeout=0.05)
            if item is not None:
                msgpack.unpackb(item.payload)
                got += 1
        cpu = time.process_time() - cpu0
    late.sort()
    Path(out).write_text(json.dumps({
        "states_received": got, "states_expected": n * steps,
        "sender_cpu_ms_per_period": 1e3 * cpu / steps,
        "bundle_late_p99_ms": 1e3 * late[int(0.99 * (len(late) - 1))] if late else None}))


def _client_loop(port: int, prefix: str, robot: int, period: float, steps: int,
                 out: str) -> None:
    """Wake on each bundle, decode it, put one state; record each put's lag (from the
    sender's ``t0``, carried by the bundle). Writes ``out + ".ready"`` once subscribed."""
    import msgpack

    from nhfleet.bench_fleet import _client, _state_payload
    from nhfleet.net.scheduling import yield_cpu
    from nhfleet.net.session import Mailbox, state_publisher_options

    yield_cpu()  # as a realtime agent does
    mail = Mailbox()
    lags: list[float] = []
    with _client(port) as session, mail.subscribe(session, f"{prefix}/c/{robot}/inbox"):
        put = session.declare_publisher(f"{prefix}/c/{robot}/state",
                                        **state_publisher_options()).put
        msgpack.unpackb(_bundle_payload(robot, 0, period, 0.0))  # warm: imports, first calls
        _state_payload(robot, 0)
        Path(out + ".ready").write_text("")
        cpu0 = None
        deadline = time.time() + 30.0 + steps * period
        while len(lags) < steps and time.time() < deadline:
            item = mail.get(timeout=0.2)
            if item is None:
                continue
            if cpu0 is None:
                cpu0 = time.process_time()
            bundle = msgpack.unpackb(item.payload)
            k = round(bundle["t"] / period)
            put(_state_payload(robot, k + 1))
            lags.append(time.time() - (bundle["t0"] + k * period))
        cpu = 0.0 if cpu0 is None else time.process_time() - cpu0
    Path(out).write_text(json.dumps({"lags": lags, "cpu_s": cpu}))


def bundle_floor(n: int, seconds: float, period: float = 0.02,
                 tmp: Path | None = None) -> dict[str, Any]:
    """Run the floor with ``n`` clients for ``seconds``; return its figures.

    Returns
    -------
    dict
        ``n``, ``period_s``, ``publish_lag_p99_ms`` / ``max_publish_lag_ms`` (a client's
        put after its period's boundary, over every put), ``late_periods`` (puts more than a
        period late), ``missing`` (bundles a client never got plus states the sender never
        got), ``cpu_ms_per_robot_period`` (median over clients), ``sender_cpu_ms_per_period``,
        ``bundle_late_p99_ms`` (the sender's puts against their schedule).
    """
    from nhfleet.bench_fleet import _free_port, _router

    tmp = Path(tempfile.mkdtemp(prefix="nhbench-bfloor-")) if tmp is None else tmp
    port, prefix = _free_port(), f"nhbench/{uuid.uuid4().hex[:8]}"
    steps = max(1, round(seconds / period))
    router = _router(port)
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for i in range(1, n + 1):
            procs.append(subprocess.Popen([*_ME, "client", str(port), prefix, str(i),
                                           str(period), str(steps), str(tmp / f"c{i}.json")]))
        # the sender starts once every client is subscribed (each imports and connects)
        deadline = time.time() + 60.0 + n
        while time.time() < deadline and not all(
                (tmp / f"c{i}.json.ready").exists() for i in range(1, n + 1)):
            time.sleep(0.1)
        sender = subprocess.run([*_ME, "sender", str(port), prefix, str(n), str(period),
                                 str(steps), str(tmp / "sender.json")],
                                timeout=120 + seconds + n)
        for p in procs:
            p.wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        router.kill()
    lags: list[float] = []
    cpus: list[float] = []
    got = 0
    for i in range(1, n + 1):
        try:
            r = json.loads((tmp / f"c{i}.json").read_text())
        except (OSError, ValueError):
            continue
        lags += r["lags"]
        got += len(r["lags"])
        if r["lags"]:
            cpus.append(1e3 * r["cpu_s"] / len(r["lags"]))
    try:
        s = json.loads((tmp / "sender.json").read_text())
    except (OSError, ValueError):
        s = {"states_received": 0, "states_expected": n * steps}
    lags.sort()
    return {
        "n": n, "period_s": period, "duration_s": steps * period,
        "returncode": sender.returncode,
        "publish_lag_p99_ms": 1e3 * lags[int(0.99 * (len(lags) - 1))] if lags else None,
        "max_publish_lag_ms": 1e3 * lags[-1] if lags else None,
        "late_periods": sum(x > period for x in lags),
        "missing": (n * steps - got) + (s["states_expected"] - s["states_received"]),
        "cpu_ms_per_robot_period": statistics.median(cpus) if cpus else None,
        "sender_cpu_ms_per_period": s.get("sender_cpu_ms_per_period"),
        "bundle_late_p99_ms": s.get("bundle_late_p99_ms"),
    }


def floor_passes(row: dict[str, Any], period: float) -> bool:
    """Issue 16's capacity criterion: no sample more than a period late, lag p99 at most
    half a period, none missing (and, for a fleet row, nothing lost)."""
    lag = row.get("publish_lag_p99_ms")
    return (row.get("late_periods") == 0 and row.get("missing") == 0
            and row.get("lost", 0) == 0 and isinstance(lag, int | float)
            and lag <= 0.5 * period * 1e3)


def main(argv: list[str] | None = None) -> int:
    """The floor's processes: ``python -m nhfleet.bench_floor sender|client ...``."""
    import os

    args = sys.argv[1:] if argv is None else argv
    os.environ.pop("NHFLEET_PARENT_PID", None)
    role, rest = args[0], args[1:]
    if role == "sender":
        _sender(int(rest[0]), rest[1], int(rest[2]), float(rest[3]), int(rest[4]), rest[5])
    elif role == "client":
        _client_loop(int(rest[0]), rest[1], int(rest[2]), float(rest[3]), int(rest[4]),
                     rest[5])
    else:
        raise SystemExit(f"python -m nhfleet.bench_floor: unknown role {role!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
