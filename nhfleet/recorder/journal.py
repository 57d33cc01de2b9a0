"""The recorder's crash-safe journal, ``DIR/recording.sqlite``, and the recovery from it.

As it goes, the recorder appends every sample it files to an SQLite database
(:class:`Journal`: WAL mode, one transaction per :data:`FLUSH_INTERVAL_S` of wall time, rows
batched with ``executemany``), with the agents' latest statuses, the emulator's latest (or
final) statistics, the ``go``'s ``t0_wall``, the resolved scenario, the runtime
configuration and the recording's counters. A recorder or launcher that dies (``kill -9``)
loses at most the last interval: ``nhfleet recover DIR`` (:meth:`Journaled.from_sqlite`,
then :meth:`~nhfleet.recorder.collector.Recording.write`, the same code as a normal end)
rebuilds ``trajectory.npz`` and ``summary.json`` from it; a restarted recorder carries on
from it (:meth:`Journaled.resume_from`).

Tables of ``recording.sqlite`` (text values are JSON; the vectors are blobs of float64 in
the byte order of ``meta`` ``float_format``, e.g. ``<f8``, bit for bit: an SQLite REAL
would turn ``-0.0`` into ``0.0``):

* ``samples(robot, seq, t, z, q, u, nu, tw, saturated)``: one row per filed sample (``tw``
  NULL if the sample had none);
* ``rounds(robot, seq, count, t, z, q, u, nu, tw, saturated)``: one row per lockstep round
  filed whole, its ``count`` consecutive samples from ``seq`` in each blob (``t`` and ``tw``
  float64 too, NaN where a sample had no ``tw``; ``saturated`` one byte per sample): an
  SQLite row costs ~13 us to insert here, a round's 26 samples one row;
* ``agent_status(robot, ord, status)``: each robot's latest status (``ord``: arrival order);
* ``netstats(id, final, stats)``: the emulator's latest statistics (final once it sent them);
* ``counters(name, value)``: ``messages``, ``duplicates``, ``out_of_range``,
  ``malformed``, ``inits``;
* ``bridge_poses(robot, pose)``: the MAVLink bridges' measured poses (t, x, y, theta);
* ``meta(key, value)``: ``schema``, ``source``, ``scenario_toml`` (the scenario file's
  text), ``config`` (the resolved scenario), ``runtime``, ``n``, ``K``, ``float_format``,
  ``t0_wall``, ``emulator_status``, ``malformed_examples``, ``bridge_status``,
  ``router_outages`` (the wall times the recorder had no router),
  ``restarts``, ``flushed_wall`` (the last commit) and ``end`` (what the recorder
  concluded, once it wrote its files).

The journal reads the recording it copies and recovery files rows back into one; neither
imports the collector (:class:`Journaled` is the collector's base: the dependency runs
collector -> journal, one way).
"""

from __future__ import annotations

import contextlib
import copy
import json
import sqlite3
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

import numpy as np

from nhfleet.net.checks import is_real
from nhfleet.net.config.runtime import RuntimeConfig, load_runtime, with_duration
from nhfleet.net.config.scenario import Scenario, parse_scenario
from nhfleet.runfiles import RECORDING_DB, to_json

__all__ = ["Journal", "Journaled", "DB_NAME", "DB_SCHEMA", "FLUSH_INTERVAL_S"]

#: The crash-safe recording in a run directory (see the module's docstring).
DB_NAME = RECORDING_DB
#: Wall seconds between two commits of :data:`DB_NAME` (at most: the loss on a crash).
FLUSH_INTERVAL_S = 0.5
#: Version of the layout of :data:`DB_NAME` (2: the ``rounds`` table).
DB_SCHEMA = 2
#: Layouts this version reads (1 has no ``rounds``).
READABLE_SCHEMAS = (1, 2)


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
CREATE TABLE IF NOT EXISTS rounds (robot INTEGER NOT NULL, seq INTEGER NOT NULL,
                                   count INTEGER NOT NULL, t BLOB NOT NULL, z BLOB NOT NULL,
                                   q BLOB NOT NULL, u BLOB NOT NULL, nu BLOB NOT NULL,
                                   tw BLOB NOT NULL, saturated BLOB NOT NULL);
"""
#: A measured pose's row (t, x, y, theta) in ``bridge_poses``: float64 bytes, since SQLite's
#: REAL would turn -0.0 into 0.0, and a recovery is bit for bit.
_POSE_DTYPE = np.dtype("<f8")
_INSERT_SAMPLE = "INSERT INTO samples VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
_INSERT_ROUND = "INSERT INTO rounds VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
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

    def __init__(self, path: str | Path, rec: Journaled,
                 interval_s: float = FLUSH_INTERVAL_S, append: bool = False) -> None:
        self.path, self.rec, self.interval_s = Path(path), rec, float(interval_s)
        if not append:
            for suffix in ("", "-wal", "-shm", "-journal"):
                Path(f"{self.path}{suffix}").unlink(missing_ok=True)
        self.db: sqlite3.Connection | None = sqlite3.connect(self.path, isolation_level=None)
        self.db.execute("PRAGMA journal_mode = WAL")
        self.db.execute("PRAGMA synchronous = NORMAL")
        self._rows: list[tuple[Any, ...]] = []
        self._round_rows: list[tuple[Any, ...]] = []
        self._queued = 0  # samples in both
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
        self._rows.append(row)
        self._queued_samples(1)

    def add_round(self, row: tuple[Any, ...]) -> None:
        """Queue one round row ``(robot, seq, count, t, z, q, u, nu, tw, saturated)``."""
        self._round_rows.append(row)
        self._queued_samples(row[2])

    def _queued_samples(self, count: int) -> None:
        """``count`` more samples queued: look at the clock every :data:`CHECK_EVERY`."""
        self._queued += count
        if self._queued >= self._check_at:
            self._check_at = self._queued + self.CHECK_EVERY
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
        rounds, self._round_rows = self._round_rows, []
        queued, self._queued = self._queued, 0
        self._check_at = self.CHECK_EVERY
        self._last = time.monotonic()
        rec = self.rec
        changed = [(int(r), n, _dumps(st)) for n, (r, st) in enumerate(rec.agent_status.items())
                   if self._statuses.get(r) is not st]
        meta: list[tuple[str, str]] = [("flushed_wall", _dumps(time.time()))]
        outages = [dict(o) for o in rec.outages]
        for key, value in (("t0_wall", rec.t0_wall), ("emulator_status", rec.emulator_status),
                           ("malformed_examples", rec.bad.examples[:]),
                           ("router_outages", outages)):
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
            (_INSERT_SAMPLE, rows), (_INSERT_ROUND, rounds), (_UPSERT_STATUS, changed),
            ("INSERT OR REPLACE INTO netstats VALUES (?, ?, ?)", stats), (_SET_META, meta),
            ("INSERT OR REPLACE INTO counters VALUES (?, ?)", counters), *bridge_steps])
        if ok:
            self._poses_written.update(written)
            self._bridge_status = dict(rec.bridges.status)
            self.rows_written += queued
            for robot, st in rec.agent_status.items():
                self._statuses[robot] = st
            self._seen.update(t0_wall=rec.t0_wall, emulator_status=rec.emulator_status,
                              malformed_examples=rec.bad.examples[:], netstats=rec.netstats,
                              router_outages=outages)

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




class Journaled:
    """What a recording does with its journal: open one, be rebuilt or resumed from one.

    The base of :class:`nhfleet.recorder.collector.Recording` (whose attributes these
    methods read and fill); kept here, beside the tables they read, so that the journal's
    layout is in one module.
    """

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
    def from_sqlite(cls, path: str | Path) -> Self:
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
        # read-only: a crashed recorder's WAL is read as it is; the -wal and -shm files
        # SQLite makes to read a WAL database are removed again (a crashed recorder's own
        # WAL, which holds its last commits, is left as it was)
        made = [p for p in (Path(f"{path}-wal"), Path(f"{path}-shm")) if not p.exists()]
        try:
            try:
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
        finally:
            for p in made:
                p.unlink(missing_ok=True)

    @classmethod
    def _from_db(cls, db: sqlite3.Connection, path: Path) -> Self:
        """:meth:`from_sqlite` on an open database (any failure propagates)."""
        meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
        _check_layout(meta)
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
        has_rounds = db.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND "
                                "name = 'rounds'").fetchone()
        cur = db.execute("SELECT robot, seq, count, z, q, u, nu, tw, saturated FROM rounds"
                         ) if has_rounds else None  # layout 1 has none
        while cur is not None and (rows := cur.fetchmany(4096)):
            robot, seq, count, z, q, u, nu, tw, sat = zip(*rows, strict=True)
            n = np.asarray(count, dtype=np.int64)
            if (n < 1).any():
                raise ValueError("a round of no samples")
            i = np.repeat(np.asarray(robot, dtype=np.int64) - 1, n)
            # each round's seq, seq + 1, ..., seq + count - 1
            k = np.repeat(np.asarray(seq, dtype=np.int64) - np.cumsum(n) + n, n) \
                + np.arange(int(n.sum()))
            if ((i < 0) | (i >= rec.n) | (k < 0) | (k > rec.K)).any():
                raise ValueError(f"a round outside robots 1..{rec.n}, seq 0..{rec.K}")
            rec.z[k, i] = _vectors(z, 5, dtype, "z", count)
            rec.q[k, i] = _vectors(q, 5, dtype, "q", count)
            rec.u[k, i] = _vectors(u, 3, dtype, "u", count)
            rec.nu[k, i] = _vectors(nu, 3, dtype, "nu", count)
            rec.tw[k, i] = _vectors(tw, 1, dtype, "tw", count)[:, 0]
            flags = _vectors(sat, 1, np.dtype(np.uint8), "saturated", count)[:, 0]
            rec.saturated[k, i] = flags != 0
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
        rec.outages = [{"from_wall": float(o["from_wall"]), "to_wall": o.get("to_wall")}
                       for o in meta.get("router_outages") or []
                       if isinstance(o, dict) and is_real(o.get("from_wall"))
                       and (o.get("to_wall") is None or is_real(o.get("to_wall")))]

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
                _check_layout(meta)
                self._load(db, meta)
        except sqlite3.Error as exc:
            raise ValueError(f"{path}: not a readable recording ({exc})") from None
        self.restarts.append({"wall": time.time(), "flushed_wall": self.flushed_wall,
                              "samples_recovered": int(self.received.sum())})
        self.flushed_wall = None



def _check_layout(meta: dict[str, Any]) -> None:
    """Refuse a database of a layout this version does not read (its ``meta`` table)."""
    if meta.get("schema") not in READABLE_SCHEMAS:
        raise ValueError(f"layout {meta.get('schema')!r}, expected one of {READABLE_SCHEMAS}")


def _vectors(blobs: tuple[Any, ...], width: int, dtype: np.dtype, name: str,
             counts: tuple[int, ...] | None = None) -> np.ndarray:
    """Rows of ``width`` floats from the blobs: one row per blob, or ``counts[m]`` rows in
    blob ``m`` (a round's); a blob of another size is refused."""
    size = width * dtype.itemsize
    try:
        if counts is not None and any(len(b) != c * size for b, c in zip(blobs, counts,
                                                                          strict=True)):
            raise ValueError(f"a round's {name} is not {width} values per sample")
        joined = b"".join(blobs)
    except TypeError:
        raise ValueError(f"a sample's {name} is not a blob") from None
    if counts is None and len(joined) != len(blobs) * size:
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
