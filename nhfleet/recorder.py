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

Crash safety. As it goes, the recorder appends every sample it files to an SQLite
database, ``DIR/recording.sqlite`` (:class:`Journal`: WAL mode, one transaction per
:data:`FLUSH_INTERVAL_S` of wall time, rows batched with ``executemany``), with the agents'
latest statuses, the emulator's latest (or final) statistics, the ``go``'s ``t0_wall``,
the resolved scenario, the runtime configuration and the recording's counters. A recorder
or launcher that dies (``kill -9``) loses at most the last interval:
``nhfleet recover DIR`` (:meth:`Recording.from_sqlite`, then :meth:`Recording.write`,
the same code as a normal end) rebuilds ``trajectory.npz`` and ``summary.json`` from it.

Tables of ``recording.sqlite`` (text values are JSON; the vectors are blobs of float64 in
the byte order of ``meta`` ``float_format``, e.g. ``<f8``, bit for bit: an SQLite REAL
would turn ``-0.0`` into ``0.0``):

* ``samples(robot, seq, t, z, q, u, nu, tw, saturated)``: one row per filed sample (``tw``
  NULL if the sample had none);
* ``agent_status(robot, ord, status)``: each robot's latest status (``ord``: arrival order);
* ``netstats(id, final, stats)``: the emulator's latest statistics (final once it sent them);
* ``counters(name, value)``: ``messages``, ``duplicates``, ``out_of_range``,
  ``malformed``, ``inits``;
* ``meta(key, value)``: ``schema``, ``source``, ``scenario_toml`` (the scenario file's
  text), ``config`` (the resolved scenario), ``runtime``, ``n``, ``K``, ``float_format``,
  ``t0_wall``, ``emulator_status``, ``malformed_examples``, ``flushed_wall`` (the last
  commit) and ``end`` (what the recorder concluded, once it wrote its files).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import itertools
import json
import sqlite3
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from nhfleet.bridge.record import BridgeRecord
from nhfleet.net.checks import MalformedLog, is_real
from nhfleet.net.config.runtime import (
    RuntimeConfig,
    add_run_arguments,
    load_runtime,
    resolve_run,
    with_duration,
)
from nhfleet.net.config.scenario import Scenario, parse_scenario
from nhfleet.net.lifecycle import StopFlag, process_main
from nhfleet.net.scheduling import catch_up_cpu, yield_cpu_recoverably
from nhfleet.net.session import Mailbox, open_session, put_options
from nhfleet.net.wire import (
    Init,
    Keys,
    Status,
    WireError,
    decode,
    parse,
    parse_robot_key,
    parse_state,
)
from nhfleet.runfiles import (
    RECORDING_DB,
    SCHEMA_VERSION,
    last_complete_row,
    to_json,
    write_run,
    write_summary,
)

__all__ = ["Recording", "Journal", "DB_NAME", "FLUSH_INTERVAL_S", "gap_ranges", "count_of",
           "publish_lag", "add_arguments", "run", "main"]

#: Wall seconds between the recorder's progress reports on ``<prefix>/recorder/status``.
PROGRESS_INTERVAL_S = 0.5
#: How long the recorder waits for the emulator's final statistics after the last sample.
STATS_TIMEOUT_S = 10.0
#: The crash-safe recording in a run directory (see the module's docstring).
DB_NAME = RECORDING_DB
#: Wall seconds between two commits of :data:`DB_NAME` (at most: the loss on a crash).
FLUSH_INTERVAL_S = 0.5
#: Version of the layout of :data:`DB_NAME`.
DB_SCHEMA = 1


def count_of(value: Any) -> int:
    """``value`` as a count if it is a finite non-negative number, else 0 (treated as missing).

    Status and statistics maps come from other processes: a list, a string or a NaN where
    a count belongs must not stop the recorder.
    """
    return max(int(value), 0) if is_real(value) else 0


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
    """Samples of a run filed by robot and sequence number.

    Parameters
    ----------
    scenario : Scenario
        The run's resolved scenario.
    rc : RuntimeConfig
        Its runtime configuration (period, clock, prefix).

    Attributes
    ----------
    journal : Journal or None
        Where each filed sample is also appended (:meth:`open_journal`); None: memory only.
    recovered_from : Path or None
        The database this recording was rebuilt from (:meth:`from_sqlite`).
    ended : dict or None
        For a recovered recording, what the recorder concluded when it wrote its files
        (``complete``, ``reason``); None if it never did (it crashed).
    flushed_wall : float or None
        For a recovered recording, the wall time (Unix s) of the recorder's last commit.
    journal_error : str or None
        Why the journal stopped, if writing it failed (the recording goes on in memory).
    """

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
        self.journal: Journal | None = None
        self.recovered_from: Path | None = None
        self.ended: dict[str, Any] | None = None
        self.flushed_wall: float | None = None
        self.journal_error: str | None = None
        #: the MAVLink bridges' statuses and measured poses ([[bridge]] tables)
        self.bridges = BridgeRecord(rc.prefix)
        #: restarts of the recorder process, each resumed from the journal
        self.restarts: list[dict[str, Any]] = []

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
        if self.bridges.wants(key):
            self.bridges.handle(key, payload, self.t0_wall, self.rc.time_scale)
            return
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
        tw = float(sample.tw) if sample.tw is not None else None
        self.tw[k, i] = np.nan if tw is None else tw
        saturated = sample.saturated is True
        self.saturated[k, i] = saturated
        if self.journal is not None:
            # the bytes of the filed rows: a recovered run is this one, bit for bit
            self.journal.add((robot, k, float(sample.t), self.z[k, i].tobytes(),
                              self.q[k, i].tobytes(), self.u[k, i].tobytes(),
                              self.nu[k, i].tobytes(), tw, int(saturated)))

    def open_journal(self, path: str | Path, interval_s: float = FLUSH_INTERVAL_S,
                     append: bool = False) -> Journal:
        """Append every sample filed from now on to the database ``path`` (see :class:`Journal`).

        Parameters
        ----------
        path : str or Path
            The database to create (one of an earlier run there is replaced).
        interval_s : float
            Wall seconds between two commits, at most.
        append : bool
            Keep the database there and append to it (a restarted recorder, after
            :meth:`resume_from`).

        Returns
        -------
        Journal
            The open journal, also :attr:`journal`.
        """
        self.journal = Journal(path, self, interval_s, append=append)
        return self.journal

    @classmethod
    def from_sqlite(cls, path: str | Path) -> Recording:
        """The recording a recorder had committed to ``path`` (its ``recording.sqlite``).

        Every sample up to the recorder's last commit is filed again, bit for bit, with the
        counters, statuses and statistics of that commit, so that :meth:`write` gives the
        files the recorder would have written then.

        Parameters
        ----------
        path : str or Path
            A database written by :class:`Journal`.

        Returns
        -------
        Recording
            With :attr:`recovered_from` set, and :attr:`ended` (None if the recorder never
            wrote its files) and :attr:`flushed_wall` (wall time of the last commit).

        Raises
        ------
        ValueError
            If ``path`` is missing, not an SQLite database, not a recording of this layout,
            or its scenario cannot be rebuilt; the message names the file.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"{path}: no such file (no recording to recover)")
        try:
            # read-only: a crashed recorder's WAL is read as it is, nothing is created
            db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        except sqlite3.Error as exc:
            raise ValueError(f"{path}: cannot be opened ({exc})") from None
        try:
            with contextlib.closing(db):
                return cls._from_db(db, path)
        except sqlite3.Error as exc:
            raise ValueError(f"{path}: not a readable recording ({exc})") from None
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
            detail = exc.args[0] if isinstance(exc, ValueError) and exc.args else repr(exc)
            raise ValueError(f"{path}: not a usable recording ({detail})") from None

    @classmethod
    def _from_db(cls, db: sqlite3.Connection, path: Path) -> Recording:
        """:meth:`from_sqlite` on an open database (any failure propagates)."""
        meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
        if meta.get("schema") != DB_SCHEMA:
            raise ValueError(f"layout {meta.get('schema')!r}, expected {DB_SCHEMA}")
        scenario = _scenario_from(meta)
        rec = cls(scenario, _runtime_from(meta["runtime"], scenario))
        rec._load(db, meta)
        rec.recovered_from = path
        return rec

    def _load(self, db: sqlite3.Connection, meta: dict[str, Any]) -> None:
        """File again what the database ``db`` (its ``meta`` table read) had committed."""
        rec = self
        if (rec.n, rec.K) != (meta["n"], meta["K"]):
            raise ValueError(f"the rebuilt scenario has N = {rec.n}, K = {rec.K}; the "
                             f"recording N = {meta['n']}, K = {meta['K']}")
        dtype = np.dtype(meta["float_format"])
        cur = db.execute("SELECT robot, seq, z, q, u, nu, tw, saturated FROM samples")
        while rows := cur.fetchmany(65536):
            robot, seq, z, q, u, nu, tw, sat = zip(*rows, strict=True)
            i = np.asarray(robot, dtype=np.int64) - 1
            k = np.asarray(seq, dtype=np.int64)
            if ((i < 0) | (i >= rec.n) | (k < 0) | (k > rec.K)).any():
                raise ValueError(f"a sample outside robots 1..{rec.n}, seq 0..{rec.K}")
            rec.z[k, i] = _vectors(z, 5, dtype, "z")
            rec.q[k, i] = _vectors(q, 5, dtype, "q")
            rec.u[k, i] = _vectors(u, 3, dtype, "u")
            rec.nu[k, i] = _vectors(nu, 3, dtype, "nu")
            rec.tw[k, i] = np.array(tw, dtype=float)  # NULL (None): NaN
            rec.saturated[k, i] = np.asarray(sat, dtype=bool)
            rec.received[k, i] = True
        counters = dict(db.execute("SELECT name, value FROM counters"))
        rec.messages = int(counters.get("messages", int(rec.received.sum())))
        rec.duplicates = int(counters.get("duplicates", 0))
        rec.out_of_range = int(counters.get("out_of_range", 0))
        rec.inits = int(counters.get("inits", 0))
        rec.bad.count = int(counters.get("malformed", 0))
        rec.bad.examples = [str(e) for e in meta.get("malformed_examples", [])]
        for robot, status in db.execute("SELECT robot, status FROM agent_status ORDER BY ord"):
            rec.agent_status[str(robot)] = json.loads(status)
        for (stats,) in db.execute("SELECT stats FROM netstats"):
            rec.netstats = json.loads(stats)
        status = meta.get("bridge_status")
        rec.bridges.status = dict(status) if isinstance(status, dict) else {}
        rec.bridges.poses = {}
        has_poses = db.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND "
                               "name = 'bridge_poses'").fetchone()
        if has_poses:  # a database of a recorder older than the table has none
            got = db.execute("SELECT robot, pose FROM bridge_poses ORDER BY rowid").fetchall()
            if got:
                robots, blobs = zip(*got, strict=True)
                rows = _vectors(blobs, 4, _POSE_DTYPE, "bridge pose").tolist()
                for robot, row in zip(robots, rows, strict=True):
                    rec.bridges.poses.setdefault(int(robot), []).append(tuple(row))
        rec.t0_wall = meta.get("t0_wall")
        rec.emulator_status = meta.get("emulator_status")
        rec.ended = meta.get("end")
        rec.flushed_wall = meta.get("flushed_wall")
        rec.restarts = [r for r in meta.get("restarts", []) if isinstance(r, dict)]

    def resume_from(self, path: str | Path) -> None:
        """Carry on the recording a crashed recorder of this run had committed to ``path``.

        What it had filed comes back bit for bit, with its counters, statuses and
        statistics; the samples put while no recorder ran are gaps (``recording.gaps``),
        and the restart is listed in ``recording.restarts``.

        Raises
        ------
        ValueError
            If ``path`` is not a recording of this run (other N or K, another layout).
        """
        path = Path(path)
        try:
            db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
            with contextlib.closing(db):
                meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
                if meta.get("schema") != DB_SCHEMA:
                    raise ValueError(f"layout {meta.get('schema')!r}, expected {DB_SCHEMA}")
                self._load(db, meta)
        except sqlite3.Error as exc:
            raise ValueError(f"{path}: not a readable recording ({exc})") from None
        self.restarts.append({"wall": time.time(), "flushed_wall": self.flushed_wall,
                              "samples_recovered": int(self.received.sum())})
        self.flushed_wall = None

    def agents_done(self) -> bool:
        """Every robot has sent a final status (done, stopped or error)."""
        return all(self.agent_status.get(str(i), {}).get("state") in ("done", "stopped", "error")
                   for i in range(1, self.n + 1))

    def lost_robots(self) -> list[dict[str, Any]]:
        """The emulator's record of the robots it declared lost (its final statistics)."""
        lost = (self.netstats or {}).get("lost_robots")
        if not isinstance(lost, list):
            return []
        return [r for r in lost if isinstance(r, dict) and isinstance(r.get("robot"), int)
                and 1 <= r["robot"] <= self.n]

    def survivors_in(self, lost: list[dict[str, Any]]) -> bool:
        """Every robot not in ``lost`` has sent its last sample."""
        gone = {r["robot"] - 1 for r in lost}
        keep = [i for i in range(self.n) if i not in gone]
        return bool(self.received[self.K, keep].all())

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
        if self.journal_error is not None:
            recording["journal_error"] = self.journal_error
        if self.restarts:
            recording["restarts"] = self.restarts
        if self.recovered_from is not None:
            recording["recovered"] = True
            recording["recovered_from"] = str(self.recovered_from)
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
        bridges = self.bridges.summary(t, self.q[rows])
        if bridges is not None:
            extra["bridges"] = bridges
        arrays = {"received": self.received[rows], "saturated": self.saturated[rows],
                  "publish_wall_s": self.tw[rows], **self.bridges.arrays()}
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


# --- the crash-safe journal: recording.sqlite --------------------------------------------

_DB_TABLES = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE samples (robot INTEGER NOT NULL, seq INTEGER NOT NULL, t REAL NOT NULL,
                      z BLOB NOT NULL, q BLOB NOT NULL, u BLOB NOT NULL, nu BLOB NOT NULL,
                      tw REAL, saturated INTEGER NOT NULL);
CREATE TABLE agent_status (robot INTEGER PRIMARY KEY, ord INTEGER NOT NULL,
                           status TEXT NOT NULL);
CREATE TABLE netstats (id INTEGER PRIMARY KEY CHECK (id = 1), final INTEGER NOT NULL,
                       stats TEXT NOT NULL);
CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
"""
# the MAVLink bridges' measured poses (a table of its own since they stream at 20 Hz; their
# last statuses go in meta): made in a database of an older recorder too, on --resume
_DB_BRIDGE_TABLE = """
CREATE TABLE IF NOT EXISTS bridge_poses (robot INTEGER NOT NULL, pose BLOB NOT NULL);
"""
#: A measured pose's row (t, x, y, theta) in ``bridge_poses``: float64 bytes, since SQLite's
#: REAL would turn -0.0 into 0.0, and a recovery is bit for bit.
_POSE_DTYPE = np.dtype("<f8")
_INSERT_SAMPLE = "INSERT INTO samples VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
_UPSERT_STATUS = ("INSERT INTO agent_status VALUES (?, ?, ?) "
                  "ON CONFLICT(robot) DO UPDATE SET status = excluded.status")
_SET_META = "INSERT OR REPLACE INTO meta VALUES (?, ?)"


def _dumps(value: Any) -> str:
    """``value`` as strict JSON text (what other processes sent may hold anything)."""
    return json.dumps(to_json(value), allow_nan=False, separators=(",", ":"))


class Journal:
    """The crash-safe copy of a :class:`Recording`: an SQLite database appended as it goes.

    Rows are batched in memory and written with ``executemany``, one transaction per
    ``interval_s`` of wall time (checked on every :meth:`tick` and every few hundred
    samples, so a steady stream of samples cannot delay it), in WAL mode with
    ``synchronous = NORMAL``: a commit is a write to the WAL file, no ``fsync``, and what
    is committed survives the death of the process. Each commit also stores the counters,
    the statuses and statistics that changed, so that the database at any commit is a
    consistent recording (:meth:`Recording.from_sqlite`).

    Parameters
    ----------
    path : str or Path
        The database to create; one left there by an earlier run is removed first.
    rec : Recording
        The recording it copies (its scenario and configuration are stored at once).
    interval_s : float
        Wall seconds between two commits, at most.
    append : bool
        Open the database there and append to it (a restarted recorder whose ``rec``
        holds what it had committed) instead of creating it.

    Raises
    ------
    sqlite3.Error, OSError
        If the database cannot be created.
    """

    #: Samples between two looks at the clock while samples stream in.
    CHECK_EVERY = 256

    def __init__(self, path: str | Path, rec: Recording,
                 interval_s: float = FLUSH_INTERVAL_S, append: bool = False) -> None:
        self.path, self.rec, self.interval_s = Path(path), rec, float(interval_s)
        if not append:
            for suffix in ("", "-wal", "-shm", "-journal"):
                Path(f"{self.path}{suffix}").unlink(missing_ok=True)
        self.db: sqlite3.Connection | None = sqlite3.connect(self.path, isolation_level=None)
        self.db.execute("PRAGMA journal_mode = WAL")
        self.db.execute("PRAGMA synchronous = NORMAL")
        self._rows: list[tuple[Any, ...]] = []
        self._check_at = self.CHECK_EVERY
        self._statuses: dict[str, Any] = {}  # robot -> the status map last written
        self._seen: dict[str, Any] = {}  # meta key -> the object last written
        self._bridge_status: dict[str, Any] = {}  # robot -> the bridge status last written
        self._poses_written: dict[int, int] = {}  # robot -> measured poses in the table
        self.commits = 0
        self.rows_written = 0
        self._last = time.monotonic()
        self.db.executescript(_DB_BRIDGE_TABLE)
        if append:  # the rows, statuses and meta there are rec's already
            self._bridge_status = dict(rec.bridges.status)
            self._poses_written = {i: len(rows) for i, rows in rec.bridges.poses.items()}
            with self.db:
                self.db.execute("BEGIN")
                self.db.executemany(_SET_META, [("restarts", _dumps(rec.restarts)),
                                                ("end", "null")])
            return
        self.db.executescript(_DB_TABLES)
        sc, rc = rec.sc, rec.rc
        try:
            text: str | None = Path(sc.source).read_text() if sc.source else None
        except (OSError, UnicodeDecodeError):
            text = None  # rebuilt from the resolved configuration instead
        with self.db:  # raises: a recorder that cannot keep its journal says so at once
            self.db.execute("BEGIN")
            self.db.executemany(_SET_META, [
                ("schema", _dumps(DB_SCHEMA)), ("created_wall", _dumps(time.time())),
                ("source", _dumps(sc.source)), ("scenario_toml", _dumps(text)),
                ("config", _dumps(sc.raw)), ("runtime", _dumps(rc.to_json())),
                ("n", _dumps(rec.n)), ("K", _dumps(rec.K)),
                ("float_format", _dumps(rec.z.dtype.str))])
        self._last = time.monotonic()

    def add(self, row: tuple[Any, ...]) -> None:
        """Queue one sample row ``(robot, seq, t, z, q, u, nu, tw, saturated)``."""
        rows = self._rows
        rows.append(row)
        if len(rows) >= self._check_at:
            self._check_at = len(rows) + self.CHECK_EVERY
            self.tick()

    def tick(self) -> None:
        """Commit if the last commit is ``interval_s`` old."""
        if time.monotonic() - self._last >= self.interval_s:
            self.flush()

    def flush(self) -> None:
        """Commit every queued sample and whatever else changed, in one transaction.

        A failure (a full disk) is said once on stderr and stops the journal; the recording
        goes on in memory and is written at the end as usual.
        """
        if self.db is None:
            return
        rows, self._rows = self._rows, []
        self._check_at = self.CHECK_EVERY
        self._last = time.monotonic()
        rec = self.rec
        changed = [(int(r), n, _dumps(st)) for n, (r, st) in enumerate(rec.agent_status.items())
                   if self._statuses.get(r) is not st]
        meta: list[tuple[str, str]] = [("flushed_wall", _dumps(time.time()))]
        for key, value in (("t0_wall", rec.t0_wall), ("emulator_status", rec.emulator_status),
                           ("malformed_examples", rec.bad.examples[:])):
            if self._seen.get(key, ()) != value:
                meta.append((key, _dumps(value)))
        stats = []
        if rec.netstats is not None and self._seen.get("netstats") is not rec.netstats:
            stats = [(1, int(bool(rec.netstats.get("final"))), _dumps(rec.netstats))]
        counters = [("messages", rec.messages), ("duplicates", rec.duplicates),
                    ("out_of_range", rec.out_of_range), ("malformed", rec.malformed),
                    ("inits", rec.inits)]
        bridge_steps, written = self._bridge_steps(meta)
        ok = self._transaction([
            (_INSERT_SAMPLE, rows), (_UPSERT_STATUS, changed),
            ("INSERT OR REPLACE INTO netstats VALUES (?, ?, ?)", stats), (_SET_META, meta),
            ("INSERT OR REPLACE INTO counters VALUES (?, ?)", counters), *bridge_steps])
        if ok:
            self._poses_written.update(written)
            self._bridge_status = dict(rec.bridges.status)
            self.rows_written += len(rows)
            for robot, st in rec.agent_status.items():
                self._statuses[robot] = st
            self._seen.update(t0_wall=rec.t0_wall, emulator_status=rec.emulator_status,
                              malformed_examples=rec.bad.examples[:], netstats=rec.netstats)

    def _bridge_steps(self, meta: list[tuple[str, str]]
                      ) -> tuple[list[tuple[str, list[tuple[Any, ...]]]], dict[int, int]]:
        """What changed of the bridges since the last commit: their statuses (added to
        ``meta``) and the statements that append their new measured poses; with the pose
        counts those leave in the table."""
        bridges = self.rec.bridges
        if any(self._bridge_status.get(r) is not st for r, st in bridges.status.items()):
            meta.append(("bridge_status", _dumps(bridges.status)))
        steps: list[tuple[str, list[tuple[Any, ...]]]] = []
        written: dict[int, int] = {}
        for robot, poses in bridges.poses.items():
            done = self._poses_written.get(robot, 0)
            if len(poses) < done:  # thinned out (a long run): write the robot's rows again
                steps.append(("DELETE FROM bridge_poses WHERE robot = ?", [(robot,)]))
                done = 0
            if len(poses) > done:
                steps.append(("INSERT INTO bridge_poses VALUES (?, ?)",
                              [(robot, np.asarray(row, _POSE_DTYPE).tobytes())
                               for row in poses[done:]]))
            written[robot] = len(poses)
        return steps, written

    def _transaction(self, steps: list[tuple[str, list[tuple[Any, ...]]]]) -> bool:
        """Run ``executemany`` for every (statement, rows) in one transaction."""
        db = self.db
        if db is None:
            return False
        try:
            db.execute("BEGIN")
            for statement, rows in steps:
                if rows:
                    db.executemany(statement, rows)
            db.execute("COMMIT")
        except sqlite3.Error as exc:
            self._fail(f"{self.path}: {exc}")
            return False
        self.commits += 1
        return True

    def _fail(self, why: str) -> None:
        print(f"recorder: warning: the crash-safe recording stopped ({why}); the run is "
              "still recorded in memory and written at the end", file=sys.stderr, flush=True)
        self.rec.journal_error = why
        self.rec.journal = None
        self.close(flush=False)

    def finish(self, complete: bool, reason: str) -> None:
        """Commit the rest and what the recorder concluded (``complete``, ``reason``)."""
        self.flush()
        self._transaction([(_SET_META, [("end", _dumps(
            {"complete": complete, "reason": reason, "wall": time.time()}))])])

    def close(self, flush: bool = True) -> None:
        """Commit what is queued (unless ``flush`` is false) and close; idempotent."""
        if self.db is None:
            return
        if flush:
            self.flush()
        db, self.db = self.db, None
        with contextlib.suppress(sqlite3.Error):
            db.close()


def _vectors(blobs: tuple[Any, ...], width: int, dtype: np.dtype, name: str) -> np.ndarray:
    """Rows of ``width`` floats from one blob per sample (a blob of another size is refused)."""
    try:
        joined = b"".join(blobs)
    except TypeError:
        raise ValueError(f"a sample's {name} is not a blob") from None
    if len(joined) != len(blobs) * width * dtype.itemsize:
        raise ValueError(f"a sample's {name} is not {width} floats")
    return np.frombuffer(joined, dtype=dtype).astype(float).reshape(-1, width)


def _scenario_documents(meta: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """TOML documents to rebuild the recorded scenario from, the most faithful first.

    The scenario file's text as the recorder read it; then the resolved configuration, with
    its derived fields removed, its initial state given as ``z`` and then as ``q`` (one of
    the two was the given one and rebuilds both exactly).
    """
    text = meta.get("scenario_toml")
    if isinstance(text, str):
        try:
            yield tomllib.loads(text)
        except tomllib.TOMLDecodeError:
            pass
    config = meta["config"]
    doc = copy.deepcopy(config)
    law = doc.get("law")
    if isinstance(law, dict):
        law.pop("theorem", None)
        law.pop("assumption_violations", None)
    initial = doc.pop("initial", None)
    for key in ("z", "q"):
        if isinstance(initial, dict) and key in initial:
            yield {**doc, "initial": {key: initial[key]}}


def _scenario_from(meta: dict[str, Any]) -> Scenario:
    """The recorded scenario, rebuilt; its resolved configuration must be the recorded one."""
    config = meta["config"]
    source = meta.get("source") or "<recording>"
    law = config.get("law") if isinstance(config.get("law"), dict) else {}
    allow = law.get("enforce_assumptions") is False
    duration = float(config["scenario"]["duration_s"])
    why = "no scenario in the recording"
    for doc in _scenario_documents(meta):
        try:
            sc = parse_scenario(doc, source, allow_unproven=allow)
            if sc.duration != duration:
                sc = with_duration(sc, duration)
        except ValueError as exc:  # ConfigError, SingularStateError, AssumptionError
            why = str(exc)
            continue
        if json.loads(_dumps(sc.raw)) == config:
            return sc
        why = "the scenario file differs from the recorded configuration"
    raise ValueError(f"cannot rebuild the scenario: {why}")


def _runtime_from(runtime: dict[str, Any], scenario: Scenario) -> RuntimeConfig:
    """The recorded runtime configuration (its network part is the scenario's)."""
    names = ("clock", "time_scale", "hold", "period_s", "prefix", "connect", "listen",
             "zenoh_config", "rtol", "atol", "start_timeout_s")
    return load_runtime(scenario).with_overrides(**{k: runtime.get(k) for k in names})


def record(scenario: Scenario, rc: RuntimeConfig, out_dir: str | Path, session: zenoh.Session,
           stop: StopFlag, resume: bool = False) -> int:
    """Record one run into ``out_dir``.

    The samples go to ``out_dir/recording.sqlite`` as they come (:class:`Journal`), and
    ``trajectory.npz`` and ``summary.json`` are written at the end. Returns 0 if the
    recording is complete, 3 if not, 1 if the run directory cannot be written.

    ``resume``: a restarted recorder of a run in progress; it carries on from what the
    journal there holds (:meth:`Recording.resume_from`), or starts afresh if there is none.
    """
    keys = Keys(rc.prefix)
    rec = Recording(scenario, rc)
    out = Path(out_dir)
    db_path = out / DB_NAME
    append = resume and db_path.is_file()
    try:
        out.mkdir(parents=True, exist_ok=True)
        if append:
            rec.resume_from(db_path)
            print(f"recorder: restarted; resumed from {db_path} "
                  f"({int(rec.received.sum())} samples recovered)", file=sys.stderr, flush=True)
        journal = rec.open_journal(db_path, append=append)
    except ValueError as exc:
        print(f"recorder: cannot resume: {exc}", file=sys.stderr, flush=True)
        return 1
    except (OSError, sqlite3.Error) as exc:
        print(f"recorder: cannot write {db_path}: {exc}", file=sys.stderr, flush=True)
        return 1
    mail = Mailbox()
    watched = (keys.all_states, keys.all_status, keys.emulator_stats, keys.emulator_status,
               keys.control_stop, keys.clock(1),  # every go carries the same t0_wall
               keys.all_bridges)
    with contextlib.ExitStack() as declared:
        declared.callback(journal.close)  # whatever happens, commit what was filed
        for k in watched:
            # the states (N per period) are taken at each look at the mailbox, without a
            # thread woken for each; the control and status keys wake it
            declared.enter_context(mail.subscribe(session, k, pull=k == keys.all_states))
        declared.enter_context(session.liveliness().declare_token(keys.recorder_alive))
        complete, reason = _record_until_done(rec, keys, mail, session, rc, stop)
        journal.flush()  # a crash while writing the files leaves the whole run here
        summary = rec.write(out_dir, complete, reason)
        journal.finish(complete, reason)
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

    # realtime, the recorder yields the CPU; with more than a second of the fleet's
    # samples unread it takes a share again, so that an overloaded machine cannot starve
    # it (memory piling up, the journal not committing) until the run ends
    high = max(200, int(rec.n * rc.time_scale / rc.period_s))
    behind = False
    while True:
        item = mail.get(timeout=0.1)
        now = time.time()
        if rc.clock == "realtime" and (mail.backlog() > high) != behind:
            if not behind or mail.backlog() < high // 10:
                behind = not behind
                catch_up_cpu(behind)
        if item is not None:
            last_msg = now
            file(item.key, item.payload)
            # at most ``high`` at once: the journal, the status and the backlog check
            # below must come round even while samples stream in as fast as they are filed
            for more in itertools.islice(mail.drain(), high):
                file(more.key, more.payload)
        if rec.journal is not None:
            rec.journal.tick()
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
        lost = rec.lost_robots()
        if final_stats and lost and rec.survivors_in(lost):
            names = ", ".join(f"robot {r['robot']} after t = {r.get('t_last_sample_s')} s"
                              for r in lost)
            return False, (f"every other robot's last sample and the final network "
                           f"statistics; lost: {names}")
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
    parser.add_argument("--resume", action="store_true",
                        help="a restarted recorder: carry on from DIR/recording.sqlite")


def run(args: argparse.Namespace) -> int:
    """Record one run (see :func:`record`)."""
    stop = StopFlag()
    scenario, rc = resolve_run(args)
    if rc.clock == "realtime":
        # samples are filed by sequence number: the recorder is not time-critical, but it
        # must be able to catch up (catch_up_cpu in the loop)
        yield_cpu_recoverably()
    with open_session(rc.connect, rc.zenoh_config) as session:
        return record(scenario, rc, args.out, session, stop,
                      resume=bool(getattr(args, "resume", False)))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.recorder``."""
    return process_main("python -m nhfleet.recorder", "Record a networked run.",
                        add_arguments, run, argv, title="recorder")


if __name__ == "__main__":
    sys.exit(main())
