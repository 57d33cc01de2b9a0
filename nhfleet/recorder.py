"""The recorder: ``python -m nhfleet.recorder CONFIG --out DIR``.

It subscribes to every robot's state (``<prefix>/robot/*/state``), the robots' and the
emulator's status and the emulator's statistics, and writes ``DIR/trajectory.npz`` and
``DIR/summary.json`` with the schema of the reference solver (:func:`nhfleet.runfiles.write_run`):
``t`` on the uniform grid of the control period (thinned to the scenario's ``output_dt_s``
when that is a whole number of periods), ``z``, ``q``, ``nu``, ``u`` per robot 1..N.

No sample is lost silently: each sample is filed by its sequence number; a missing one is
left as NaN, marked in the extra array ``received`` (T, N) and listed, per robot, as the
ranges of missing sequence numbers in ``summary.json`` (``recording.gaps``). The summary also
holds the emulator's final network statistics (``network``), the robots' last status
(``agents``) and the runtime configuration (``runtime``).

It writes when every robot's last sample and the emulator's final statistics are in, or
on SIGINT/SIGTERM, a ``stop`` message or the launcher's exit. ``recording.complete`` is
true only if every sample of every robot is in (the last one and no gap before it).

In realtime it also measures how far each publication lagged behind the wall-clock
schedule ``t0_wall + t / time_scale`` (``t0_wall`` from the emulator's ``go``, heard on
the robots' clock keys): ``recording.max_publish_lag_s`` and ``recording.late_periods``
(publications more than one period late: the fleet could not keep up with the clock).

A message the recorder cannot make sense of, whatever it holds, is counted as malformed
and dropped: a status or statistics map with fields of unexpected types is read as if
those fields were missing.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from net.checks import MalformedLog
from net.config.runtime import RuntimeConfig, add_run_arguments, resolve_run
from net.config.scenario import Scenario
from net.lifecycle import StopFlag, process_main
from net.scheduling import yield_cpu
from net.session import Mailbox, open_session, put_options
from net.wire import Init, Keys, Status, WireError, decode, parse, parse_robot_key, parse_state
from nhfleet.runfiles import SCHEMA_VERSION, last_complete_row, write_run, write_summary

__all__ = ["Recording", "gap_ranges", "count_of", "publish_lag", "add_arguments", "run",
           "main"]

#: Wall seconds between the recorder's progress reports on ``<prefix>/recorder/status``.
PROGRESS_INTERVAL_S = 0.5
#: How long the recorder waits for the emulator's final statistics after the last sample.
STATS_TIMEOUT_S = 10.0


def count_of(value: Any) -> int:
    """``value`` as a count if it is a finite non-negative number, else 0 (treated as missing).

    Status and statistics maps come from other processes: a list, a string or a NaN where
    a count belongs must not stop the recorder.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        return 0
    if isinstance(value, float) and not math.isfinite(value):
        return 0
    return max(int(value), 0)


def publish_lag(tw: np.ndarray, t: np.ndarray, t0_wall: float, time_scale: float
                ) -> np.ndarray:
    """Wall seconds each publication came after its realtime schedule ``t0_wall + t / S``.

    Parameters
    ----------
    tw : ndarray, shape (T, N)
        Wall time of each robot's put (NaN where no sample arrived).
    t : ndarray, shape (T,)
        Simulated time of each row, s.
    t0_wall, time_scale : float
        The ``go`` message's wall-clock origin and time scale.

    Returns
    -------
    ndarray, shape (T, N)
        ``tw - (t0_wall + t / time_scale)``; NaN where ``tw`` is.
    """
    return tw - (t0_wall + t[:, None] / time_scale)


def gap_ranges(received: np.ndarray) -> list[list[int]]:
    """Ranges ``[first, last]`` of missing sequence numbers in a boolean mask."""
    out: list[list[int]] = []
    missing = np.flatnonzero(~received)
    if missing.size == 0:
        return out
    start = prev = int(missing[0])
    for m in missing[1:]:
        m = int(m)
        if m != prev + 1:
            out.append([start, prev])
            start = m
        prev = m
    out.append([start, prev])
    return out


class Recording:
    """Samples of a run filed by robot and sequence number."""

    def __init__(self, scenario: Scenario, rc: RuntimeConfig) -> None:
        self.sc, self.rc = scenario, rc
        self.n = scenario.n
        self.K = rc.steps(scenario.duration)
        T, n = self.K + 1, self.n
        self.z = np.full((T, n, 5), np.nan)
        self.q = np.full((T, n, 5), np.nan)
        self.u = np.full((T, n, 3), np.nan)
        self.nu = np.full((T, n, 3), np.nan)
        self.tw = np.full((T, n), np.nan)
        self.received = np.zeros((T, n), dtype=bool)
        self.saturated = np.zeros((T, n), dtype=bool)
        self.duplicates = 0
        self.out_of_range = 0
        self.bad = MalformedLog()
        self.netstats: dict[str, Any] | None = None
        self.agent_status: dict[str, Any] = {}
        self.emulator_status: dict[str, Any] | None = None
        self.inits = 0
        self.messages = 0
        self.t0_wall: float | None = None

    @property
    def malformed(self) -> int:
        """Messages dropped as malformed."""
        return self.bad.count

    @property
    def malformed_examples(self) -> list[str]:
        """The first few of them, described."""
        return self.bad.examples

    def handle_safely(self, keys: Keys, key: str, payload: bytes) -> None:
        """:meth:`handle`, with any failure counted as a malformed message instead of raised.

        :meth:`handle` is meant not to raise; this is the backstop that keeps the recording
        alive (and written) if some payload still finds a way.
        """
        try:
            self.handle(keys, key, payload)
        except Exception as exc:  # one bad message must not lose the whole run
            self.bad(f"{key}: could not be filed: {type(exc).__name__}: {exc!s:.80}")

    def handle(self, keys: Keys, key: str, payload: bytes) -> None:
        """File one message (never raises on a bad payload)."""
        if key == keys.emulator_stats:
            msg = decode(payload, ("netstats",))
            if isinstance(msg, WireError):
                self.bad(f"{key}: {msg}")
            elif msg["final"] or self.netstats is None or not self.netstats.get("final"):
                self.netstats = msg
            return
        if key == keys.emulator_status:
            msg = decode(payload, ("status",))
            if not isinstance(msg, WireError):
                self.emulator_status = msg
            return
        parsed = parse_robot_key(self.rc.prefix, key)
        if parsed is None or parsed[2] is not None:
            return
        robot, what, _ = parsed
        if what == "clock":
            # only the emulator's go matters here: it fixes the realtime schedule
            clock = parse(payload, ("start", "go", "grant", "stop"))
            if isinstance(clock, WireError):
                self.bad(f"{key}: {clock}")
            elif clock.KIND == "go" and self.t0_wall is None:
                self.t0_wall = float(clock.t0_wall)  # type: ignore[attr-defined]
            return
        if what == "status":
            msg = decode(payload, ("status",))
            if isinstance(msg, WireError):
                self.bad(f"{key}: {msg}")
            else:
                self.agent_status[str(robot)] = msg
            return
        if what != "state":
            return
        sample = parse_state(payload, robot, self.n)
        if isinstance(sample, WireError):
            self.bad(f"{key}: {sample}")
            return
        if isinstance(sample, Init):
            self.inits += 1
            return
        k, i = int(sample.seq), robot - 1
        if not 0 <= k <= self.K:
            self.out_of_range += 1
            return
        if self.received[k, i]:
            self.duplicates += 1
            return
        self.messages += 1
        self.received[k, i] = True
        self.z[k, i] = sample.z
        self.q[k, i] = sample.q
        self.u[k, i] = sample.u
        self.nu[k, i] = sample.nu
        # parse_state checked that tw is a finite number and saturated a bool when present
        self.tw[k, i] = float(sample.tw) if sample.tw is not None else np.nan
        self.saturated[k, i] = sample.saturated is True

    def agents_done(self) -> bool:
        """Every robot has sent a final status (done, stopped or error)."""
        return all(self.agent_status.get(str(i), {}).get("state") in ("done", "stopped", "error")
                   for i in range(1, self.n + 1))

    @property
    def last_in(self) -> bool:
        """Every robot's last sample has arrived."""
        return bool(self.received[self.K].all())

    def progress(self) -> float:
        """Simulated time up to which every robot has reported, s."""
        done = self.received.all(axis=1)
        k = int(np.argmin(done)) if not done.all() else self.K + 1
        return (k - 1) * self.rc.period_s

    def gaps_so_far(self) -> int:
        """Samples missing below each robot's newest received one (gaps, not lag)."""
        missing = 0
        for i in range(self.n):
            got = np.flatnonzero(self.received[:, i])
            if got.size:
                missing += int(got[-1] + 1 - got.size)
        return missing

    def progress_report(self) -> dict[str, Any]:
        """What the recorder's ``status`` messages say: time, spread, counts."""
        t = self.progress()
        k = round(t / self.rc.period_s)
        spread = float(np.max(np.ptp(self.z[k], axis=0))) if k >= 0 else float("nan")
        tot = (self.netstats or {}).get("totals")
        if not isinstance(tot, dict):
            tot = {}
        return {"state": "recording", "t": t, "duration": self.sc.duration,
                "spread": spread if np.isfinite(spread) else -1.0,
                "samples": self.messages, "delivered": count_of(tot.get("delivered")),
                "dropped": count_of(tot.get("dropped")),
                "missing": self.gaps_so_far(),
                "malformed": self.malformed}

    @property
    def missing(self) -> int:
        """Samples of any robot not (yet) received, gaps and tail alike."""
        return int((~self.received).sum())

    def timing(self) -> dict[str, Any]:
        """Lag of the publications behind the realtime schedule (None in lockstep).

        ``max_publish_lag_s``: the largest ``tw - (t0_wall + t / time_scale)`` over every
        received sample; ``late_periods``: samples published more than one period (in
        wall seconds, ``period / time_scale``) after their schedule, the agent's own
        overrun criterion.
        """
        seen = np.isfinite(self.tw)
        none = {"max_publish_lag_s": None, "late_periods": None, "publish_lag_p50_s": None,
                "publish_lag_p99_s": None,
                # wall time of the last put: with t0_wall, how fast a lockstep run went
                "last_put_wall": float(self.tw[seen].max()) if seen.any() else None}
        if self.rc.clock != "realtime" or self.t0_wall is None:
            return none
        t = np.arange(self.K + 1) * self.rc.period_s
        lag = publish_lag(self.tw, t, self.t0_wall, self.rc.time_scale)
        known = np.isfinite(lag)
        if not known.any():
            return {**none, "late_periods": 0}
        period_wall = self.rc.period_s / self.rc.time_scale
        return {**none, "max_publish_lag_s": float(lag[known].max()),
                "late_periods": int((lag[known] > period_wall).sum()),
                "publish_lag_p50_s": float(np.percentile(lag[known], 50)),
                "publish_lag_p99_s": float(np.percentile(lag[known], 99))}

    def write(self, out_dir: str | Path, complete: bool, reason: str) -> dict[str, Any]:
        """Write the run directory; return its summary.

        ``complete`` is what the caller saw (the last samples and the statistics in); it is
        reported as false, with the count in ``reason``, if any sample is missing.
        """
        h, K = self.rc.period_s, self.K
        m = round(self.sc.output_dt / h)
        if m < 1 or abs(m * h - self.sc.output_dt) > 1e-9 or K % m:
            m = 1
        rows = np.arange(0, K + 1, m)
        t = rows * h
        gaps = {str(i + 1): gap_ranges(self.received[:, i]) for i in range(self.n)}
        missing = self.missing
        if missing:
            # the last row alone says nothing of the samples lost on the way
            complete = False
            reason = f"{reason}; {missing} of {(K + 1) * self.n} samples missing"
        try:
            t_complete: float | None = float(t[last_complete_row(self.z[rows], self.q[rows])])
        except ValueError:
            t_complete = None
        recording = {
            "complete": complete,
            "reason": reason,
            "period_s": h,
            "recorded_every_periods": m,
            "samples_expected": int((K + 1) * self.n),
            "samples_received": int(self.received.sum()),
            "missing_samples": missing,
            "t_last_complete_s": t_complete,
            "t_scheduled_end_s": float(t[-1]),
            "gaps": {k: v for k, v in gaps.items() if v},
            "duplicates": self.duplicates,
            "out_of_range": self.out_of_range,
            "malformed": self.malformed,
            "malformed_examples": self.malformed_examples,
            "init_samples": self.inits,
            "saturated_samples": int(self.saturated.sum()),
            "t0_wall": self.t0_wall,
            **self.timing(),
        }
        extra = {
            "producer": {"kind": "network", "model": "plant", "clock": self.rc.clock,
                         "hold": self.rc.hold, "period_s": h, "time_scale": self.rc.time_scale,
                         "prefix": self.rc.prefix},
            # The recorder knows where it connected, not where a router listens.
            "runtime": {k: v for k, v in self.rc.to_json().items() if k != "listen"},
            "recording": recording,
            "network": self.netstats,
            "agents": self.agent_status,
            "emulator_status": self.emulator_status,
        }
        arrays = {"received": self.received[rows], "saturated": self.saturated[rows],
                  "publish_wall_s": self.tw[rows]}
        try:
            return write_run(out_dir, self.sc, t, self.z[rows], self.q[rows], self.nu[rows],
                             self.u[rows], extra_summary=extra, extra_arrays=arrays)
        except ValueError as exc:
            # e.g. no sample at all: the figures of merit are undefined, the data is not
            return self._write_raw(Path(out_dir), t, rows, extra, arrays, str(exc))

    def _write_raw(self, out: Path, t: np.ndarray, rows: np.ndarray, extra: dict[str, Any],
                   arrays: dict[str, np.ndarray], error: str) -> dict[str, Any]:
        """Same files without the figures of merit, when they cannot be computed."""
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "trajectory.npz", t=t, z=self.z[rows], q=self.q[rows],
                            nu=self.nu[rows], u=self.u[rows],
                            robots=np.arange(1, self.n + 1), **arrays)
        summary = {"schema_version": SCHEMA_VERSION, "scenario": self.sc.name,
                   "source": self.sc.source, "config": self.sc.raw,
                   "summary_error": f"figures of merit not computed: {error}", **extra}
        write_summary(out, summary)
        return summary


def record(scenario: Scenario, rc: RuntimeConfig, out_dir: str | Path, session: zenoh.Session,
           stop: StopFlag) -> int:
    """Record one run into ``out_dir``."""
    keys = Keys(rc.prefix)
    rec = Recording(scenario, rc)
    mail = Mailbox()
    watched = (keys.all_states, keys.all_status, keys.emulator_stats, keys.emulator_status,
               keys.control_stop, keys.clock(1))  # every go carries the same t0_wall
    with contextlib.ExitStack() as declared:
        for k in watched:
            declared.enter_context(session.declare_subscriber(k, mail))
        declared.enter_context(session.liveliness().declare_token(keys.recorder_alive))
        complete, reason = _record_until_done(rec, keys, mail, session, rc, stop)
        summary = rec.write(out_dir, complete, reason)
    print(f"recorder: wrote {out_dir} ({summary['recording']['samples_received']} of "
          f"{summary['recording']['samples_expected']} samples, {reason})", flush=True)
    return 0 if complete else 3


def _record_until_done(rec: Recording, keys: Keys, mail: Mailbox, session: zenoh.Session,
                       rc: RuntimeConfig, stop: StopFlag) -> tuple[bool, str]:
    """File messages until the run is over; return (complete, why it ended)."""
    idle_limit = rc.start_timeout_s + 5.0
    last_msg = time.time()
    last_in_at: float | None = None
    next_progress = time.time()

    def file(key: str, payload: bytes) -> None:
        if key == keys.control_stop:
            stop.set("stop message")
        else:
            rec.handle_safely(keys, key, payload)

    while True:
        item = mail.get(timeout=0.1)
        now = time.time()
        if item is not None:
            last_msg = now
            file(item.key, item.payload)
            for more in mail.drain():
                file(more.key, more.payload)
        if now >= next_progress:
            report = rec.progress_report()
            status = Status(state=report.pop("state"), t=report.pop("t"), extra=report)
            session.put(keys.recorder_status, status.to_wire(), **put_options())
            next_progress = now + PROGRESS_INTERVAL_S
        if rec.last_in and last_in_at is None:
            last_in_at = now
        final_stats = rec.netstats is not None and rec.netstats.get("final")
        if rec.last_in and final_stats and (rec.agents_done() or now - last_in_at > 2.0):
            return True, "every robot's last sample and the final network statistics"
        if last_in_at is not None and now - last_in_at > STATS_TIMEOUT_S:
            return True, ("every robot's last sample; no final network statistics from the "
                          "emulator")
        if final_stats and not rec.last_in and now - last_msg > 2.0:
            return False, "the emulator ended the run before the last samples"
        if stop.is_set():
            for more in mail.drain():
                rec.handle_safely(keys, more.key, more.payload)
            return rec.last_in, f"stopped: {stop.reason}"
        if now - last_msg > idle_limit:
            return False, f"no message for {idle_limit:.0f} s"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet recorder`` / ``python -m nhfleet.recorder``."""
    add_run_arguments(parser)
    parser.add_argument("--out", required=True, help="run directory to write")


def run(args: argparse.Namespace) -> int:
    """Record one run (see :func:`record`)."""
    stop = StopFlag()
    scenario, rc = resolve_run(args)
    if rc.clock == "realtime":
        yield_cpu()  # samples are filed by sequence number: the recorder is not time-critical
    with open_session(rc.connect, rc.zenoh_config) as session:
        return record(scenario, rc, args.out, session, stop)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.recorder``."""
    return process_main("python -m nhfleet.recorder", "Record a networked run.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
