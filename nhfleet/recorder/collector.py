"""The collector: a run's samples filed by robot and sequence number (:class:`Recording`).

No sample is lost silently: each sample is filed by its sequence number; a missing one is
left as NaN, marked in the extra array ``received`` (T, N) and listed, per robot, as the
ranges of missing sequence numbers in ``summary.json`` (``recording.gaps``). In realtime it
also measures how far each publication lagged behind the wall-clock schedule
``t0_wall + (t - period) / time_scale`` (:func:`publish_lag`, :meth:`Recording.timing`):
sample ``k`` is put once period ``k - 1`` is integrated, on the bundle that opens it
(schema v2). A lockstep round comes as one ``states`` batch, filed sample by sample.

A message it cannot make sense of, whatever it holds, is counted as malformed and dropped
(:meth:`Recording.handle` never raises on a bad payload). Its journal and the recovery from
it are :mod:`nhfleet.recorder.journal`'s (the :class:`~nhfleet.recorder.journal.Journaled`
methods); the process around it is :mod:`nhfleet.recorder.process`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from nhfleet.bridge.record import BridgeRecord, bridged_robots
from nhfleet.net.checks import MalformedLog, is_real
from nhfleet.net.config.runtime import RuntimeConfig
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.wire import (
    STATE_COLUMNS,
    STATE_ROW,
    Init,
    Keys,
    State,
    WireError,
    decode,
    parse,
    parse_record,
    parse_robot_key,
    parse_samples,
    state_rows,
)
from nhfleet.recorder.journal import Journal, Journaled
from nhfleet.runfiles import SCHEMA_VERSION, last_complete_row, write_run, write_summary

__all__ = ["Recording", "count_of", "publish_lag", "gap_ranges", "merged_netstats",
           "OUTAGE_MARGIN_S"]

#: Wall seconds before and after an outage of the recorder's router link within which a
#: missing sample counts as lost to it (the other processes' links go down with the router at
#: once, and come back up to a retry period, 0.5 s, after the recorder's).
OUTAGE_MARGIN_S = (0.5, 1.5)


def count_of(value: Any) -> int:
    """``value`` as a count if it is a finite non-negative number, else 0 (treated as missing).

    Status and statistics maps come from other processes: a list, a string or a NaN where
    a count belongs must not stop the recorder.
    """
    return max(int(value), 0) if is_real(value) else 0


def publish_lag(tw: np.ndarray, t: np.ndarray, t0_wall: float, time_scale: float,
                period: float = 0.0) -> np.ndarray:
    """Wall seconds each publication came after its realtime schedule.

    Sample ``k`` ends period ``k - 1``: the agent puts it as soon as that period's bundle,
    due at ``t0_wall + (t - period) / S``, has been integrated. That is its schedule.

    Parameters
    ----------
    tw : ndarray, shape (T, N)
        Wall time of each robot's put (NaN where no sample arrived).
    t : ndarray, shape (T,)
        Simulated time of each row, s.
    t0_wall, time_scale : float
        The ``go`` message's wall-clock origin and time scale.
    period : float
        The control period ``h``, s.

    Returns
    -------
    ndarray, shape (T, N)
        ``tw - (t0_wall + (t - period) / time_scale)``; NaN where ``tw`` is.
    """
    return tw - (t0_wall + (t[:, None] - period) / time_scale)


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


class Recording(Journaled):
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
        #: lockstep, samples heard again after a router outage (not duplicates)
        self.samples_again = 0
        self.out_of_range = 0
        self.bad = MalformedLog()
        self.netstats: dict[str, Any] | None = None
        #: the last statistics of each earlier emulator process (one that died and was
        #: restarted: the new one counts from zero)
        self.netstats_before: list[dict[str, Any]] = []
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
        self.bridges = BridgeRecord(rc.prefix, expected=bridged_robots(scenario))
        #: restarts of the recorder process, each resumed from the journal
        self.restarts: list[dict[str, Any]] = []
        #: wall times the recorder had no router (it died; --restart brought it back)
        self.outages: list[dict[str, float | None]] = []
        #: the wall time of the last look at the link (:meth:`note_link`)
        self.looked_wall: float | None = None

    def note_link(self, linked: bool, now: float, lost: bool = False) -> bool:
        """Whether the recorder's session has a router at wall time ``now``: an outage
        starts when it has none, and ends when it has one again (:attr:`outages`).
        ``lost``: the router of the last look is gone though the session has one (another,
        started again between two looks): an outage since that look, over now.
        Returns True when this call ended one."""
        open_ = bool(self.outages) and self.outages[-1]["to_wall"] is None
        looked, self.looked_wall = self.looked_wall, now
        if not linked and not open_:
            self.outages.append({"from_wall": now, "to_wall": None})
        elif linked and open_:
            self.outages[-1]["to_wall"] = now
            return True
        elif linked and lost:
            self.outages.append({"from_wall": now if looked is None else looked,
                                 "to_wall": now})
            return True
        return False

    def first_missing_t(self) -> float:
        """The time of the earliest sample not recorded (of any robot), s: where a lockstep
        recorder's ``record`` messages lost with a router start (the next one due if none
        is missing)."""
        rows = np.flatnonzero(~self.received.all(axis=1))
        return float(rows[0]) * self.rc.period_s if rows.size else math.inf

    def explained(self) -> tuple[list[dict[str, Any]], int]:
        """The router outages with the samples each explains, and the missing samples none
        does.

        A sample is explained by an outage if its realtime schedule ``t0_wall + t / S`` falls
        inside it, widened by :data:`OUTAGE_MARGIN_S` (the processes lose and regain their
        own links a little apart from the recorder). ``samples_from_caches``: the samples
        recorded that were put (their ``tw``) while the recorder had no router, so that
        only the robots' caches can have brought them (:mod:`nhfleet.net.session`,
        ``declare_state_publisher``).
        """
        missing = ~self.received
        if not self.outages or self.t0_wall is None:
            return [], int(missing.sum())
        if self.rc.clock != "realtime":
            # lockstep: the clock waits out an outage, so no sample is due during one and
            # none is explained by it; what its ``record`` messages lost came again from the
            # emulator (``samples_from_emulator``)
            return [{**o, "missing_samples": 0} for o in self.outages], int(missing.sum())
        sched = self.t0_wall + np.arange(self.K + 1) * self.rc.period_s / self.rc.time_scale
        covered = np.zeros(self.K + 1, dtype=bool)
        out = []
        for o in self.outages:
            lo = float(o["from_wall"]) - OUTAGE_MARGIN_S[0]  # type: ignore[arg-type]
            hi = (float(o["to_wall"]) if o["to_wall"] is not None else math.inf) \
                + OUTAGE_MARGIN_S[1]
            inside = (sched >= lo) & (sched <= hi)
            covered |= inside
            cut_off = self.received & (self.tw >= float(o["from_wall"]))  # type: ignore[arg-type]
            if o["to_wall"] is not None:
                cut_off &= self.tw <= float(o["to_wall"])  # type: ignore[arg-type]
            out.append({**o, "missing_samples": int(missing[inside].sum()),
                        "samples_from_caches": int(cut_off.sum())})
        return out, int(missing[~covered].sum())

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
                if _new_emulator(self.netstats, msg):
                    assert self.netstats is not None
                    self.netstats_before.append(self.netstats)
                self.netstats = msg
            return
        if key == keys.emulator_record:
            relayed = parse_record(payload, self.n)
            if isinstance(relayed, WireError):
                self.bad(f"{key}: {relayed}")
                return
            for robot, heard in relayed:  # as if heard on the robot's own key
                self._file_payload(keys, robot, heard)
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
            clock = parse(payload, ("start", "go", "lost", "resume", "stop"))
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
        if what == "state":
            self._file_payload(keys, robot, payload)

    def _file_payload(self, keys: Keys, robot: int, payload: bytes) -> None:
        """File what robot ``robot`` put on its state key (or the emulator relayed of it)."""
        # a lockstep round in the agent's own layout: its floats in one pass, filed a
        # column at a time (no object per sample or value)
        if 1 <= robot <= self.n and (rows := state_rows(payload, robot)) is not None \
                and self._file_rows(robot, rows):
            return
        # a lockstep round's samples as the checked structures (parse_samples): their
        # optional fields absent are UNSET, not None, hence the isinstance tests below
        samples = parse_samples(payload, robot, self.n, structs=True)
        if isinstance(samples, WireError):
            self.bad(f"{keys.state(robot)}: {samples}")
            return
        if len(samples) > 1 and self._file_round(robot, samples):  # type: ignore[arg-type]
            return
        for sample in samples:
            self._file(robot, sample)

    def _file_rows(self, robot: int, rows: bytes) -> bool:
        """:meth:`_file_round` of a round read as rows of floats (:func:`state_rows`): the
        same arrays and journal row; False (nothing filed) where it would be."""
        a = np.frombuffer(rows).reshape(-1, STATE_ROW)
        if len(a) < 2 or not self._round_fits(robot, int(a[0, 0]), len(a)):
            return False
        c = STATE_COLUMNS
        self._file_block(robot, int(a[0, 0]), a[:, c["t"]].ravel(), a[:, c["z"]],
                         a[:, c["q"]], a[:, c["u"]], a[:, c["nu"]], a[:, c["tw"]].ravel(),
                         a[:, c["saturated"]].ravel() != 0.0)
        return True

    def _file_round(self, robot: int, samples: list[State]) -> bool:
        """File a lockstep round (one ``states``: consecutive samples) with one array
        assignment per field, as :meth:`_file` files each; False (nothing filed) if any of
        them is out of range or filed already (then each is filed on its own)."""
        # parse_samples checked that the seqs are consecutive
        if not self._round_fits(robot, int(samples[0].seq), len(samples)):
            return False
        self._file_block(
            robot, int(samples[0].seq), [s.t for s in samples], [s.z for s in samples],
            [s.q for s in samples], [s.u for s in samples], [s.nu for s in samples],
            [s.tw if isinstance(s.tw, float) else np.nan for s in samples],
            [s.saturated is True for s in samples])
        return True

    def _round_fits(self, robot: int, k0: int, n: int) -> bool:
        """Samples ``k0 .. k0 + n - 1`` of ``robot`` are in range and none filed yet."""
        return k0 >= 0 and k0 + n - 1 <= self.K and \
            not self.received[k0:k0 + n, robot - 1].any()

    def _file_block(self, robot: int, k0: int, t: Any, z: Any, q: Any, u: Any, nu: Any,
                    tw: Any, saturated: Any) -> None:
        """File the consecutive samples from ``k0`` on (:meth:`_round_fits`), one array
        assignment per field, and journal them as one row: their bytes as filed, so that
        a recovered run is this one, bit for bit."""
        at, i = slice(k0, k0 + len(t)), robot - 1
        self.messages += len(t)
        self.received[at, i] = True
        self.z[at, i] = z
        self.q[at, i] = q
        self.u[at, i] = u
        self.nu[at, i] = nu
        self.tw[at, i] = tw
        flags = np.asarray(saturated, dtype=bool)
        self.saturated[at, i] = flags
        if self.journal is not None:
            self.journal.add_round((
                robot, k0, len(t), np.asarray(t, dtype=float).tobytes(),
                self.z[at, i].tobytes(), self.q[at, i].tobytes(), self.u[at, i].tobytes(),
                self.nu[at, i].tobytes(), self.tw[at, i].tobytes(), bytes(flags.tolist())))

    def _file(self, robot: int, sample: Init | State) -> None:
        """File one sample of ``robot``."""
        if isinstance(sample, Init):
            self.inits += 1
            return
        k, i = int(sample.seq), robot - 1
        if not 0 <= k <= self.K:
            self.out_of_range += 1
            return
        if self.received[k, i]:
            if self.outages and self.rc.clock == "lockstep":
                # after a router outage a lockstep sample can come twice: a round put again
                # (the emulator asked for it) and the states asked for again
                self.samples_again += 1
            else:
                self.duplicates += 1
            return
        self.messages += 1
        self.received[k, i] = True
        self.z[k, i] = sample.z
        self.q[k, i] = sample.q
        self.u[k, i] = sample.u
        self.nu[k, i] = sample.nu
        # parse_samples checked that tw is a finite number and saturated a bool when present
        tw = sample.tw if isinstance(sample.tw, float) else None
        self.tw[k, i] = np.nan if tw is None else tw
        saturated = sample.saturated is True
        self.saturated[k, i] = saturated
        if self.journal is not None:
            # the bytes of the filed rows: a recovered run is this one, bit for bit
            self.journal.add((robot, k, float(sample.t), self.z[k, i].tobytes(),
                              self.q[k, i].tobytes(), self.u[k, i].tobytes(),
                              self.nu[k, i].tobytes(), tw, int(saturated)))

    def all_netstats(self) -> dict[str, Any] | None:
        """The emulator's statistics over the whole run (:func:`merged_netstats`)."""
        return merged_netstats(self.netstats_before, self.netstats)

    def agents_done(self, skip: Iterable[int] = ()) -> bool:
        """Every robot (but those in ``skip``) has sent a final status (done, stopped or
        error)."""
        gone = set(skip)
        return all(self.agent_status.get(str(i), {}).get("state") in ("done", "stopped", "error")
                   for i in range(1, self.n + 1) if i not in gone)

    def lost_robots(self) -> list[dict[str, Any]]:
        """The emulator's record of the robots it declared lost (its final statistics)."""
        lost = (self.all_netstats() or {}).get("lost_robots")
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
        """Simulated time of the newest period every robot has reported, s (``-period``:
        none yet).

        The newest, not the last before the first hole: a robot killed and restarted leaves
        a few samples missing for good, and the progress (and the spread shown with it) must
        go on past them (a 10-minute soak's line stayed at its first kill, t = 37.7 s).
        """
        done = np.flatnonzero(self.received.all(axis=1))
        return (int(done[-1]) if done.size else -1) * self.rc.period_s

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

        ``max_publish_lag_s``: the largest ``tw - (t0_wall + (t - period) / time_scale)``
        over every received sample (:func:`publish_lag`); ``late_periods``: samples
        published more than one period (in wall seconds, ``period / time_scale``) after
        their schedule: too late for a zero-delay neighbour's next bundle.
        """
        seen = np.isfinite(self.tw)
        none = {"max_publish_lag_s": None, "late_periods": None, "publish_lag_p50_s": None,
                "publish_lag_p99_s": None,
                # wall time of the last put: with t0_wall, how fast a lockstep run went
                "last_put_wall": float(self.tw[seen].max()) if seen.any() else None}
        if self.rc.clock != "realtime" or self.t0_wall is None:
            return none
        t = np.arange(self.K + 1) * self.rc.period_s
        lag = publish_lag(self.tw, t, self.t0_wall, self.rc.time_scale, self.rc.period_s)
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
            **({"samples_again": self.samples_again} if self.samples_again else {}),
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
        outages, unexplained = self.explained()
        if outages:
            recording["router_outages"] = outages
            recording["missing_outside_outages"] = unexplained
            recording["gaps_explained"] = bool(missing) and unexplained == 0 \
                and bool(self.received[self.K].all())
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
            "network": merged_netstats(self.netstats_before, self.netstats),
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


def _new_emulator(before: dict[str, Any] | None, msg: dict[str, Any]) -> bool:
    """Whether ``msg`` comes from another emulator process than ``before`` did: a restarted
    one counts its wall time from its own start, and says it resumed."""
    if before is None:
        return False
    w0, w1 = before.get("wall_s"), msg.get("wall_s")
    return (bool(msg.get("emulator_resumed")) and isinstance(w0, int | float)
            and isinstance(w1, int | float) and w1 < w0)


def merged_netstats(before: list[dict[str, Any]], now: dict[str, Any] | None
                    ) -> dict[str, Any] | None:
    """The emulator's statistics over the whole run: ``now`` (its last process's), with the
    counts of the earlier processes (an emulator killed and restarted starts from zero)
    added to its ``totals``, their ``restarts`` (robots' rejoins) and ``lost_robots`` put
    before its own, and each earlier process's last figures in ``emulator_processes``.
    The per-link figures (``links``) stay the last process's."""
    if now is None or not before:
        return now
    out = dict(now)
    totals = dict(now.get("totals") or {})
    for b in before:
        for k, v in (b.get("totals") or {}).items():
            if isinstance(v, int) and not isinstance(v, bool):
                totals[k] = int(totals.get(k, 0) or 0) + v
    out["totals"] = totals
    out["restarts"] = [r for b in before for r in b.get("restarts") or []] + \
        list(now.get("restarts") or [])
    seen = {r.get("robot") for r in now.get("lost_robots") or [] if isinstance(r, dict)}
    earlier = [r for b in before for r in b.get("lost_robots") or []
               if isinstance(r, dict) and r.get("robot") not in seen]
    out["lost_robots"] = earlier + list(now.get("lost_robots") or [])
    out["emulator_processes"] = [
        {"wall_s": b.get("wall_s"), "t": b.get("t"), "totals": b.get("totals"),
         "restarts": len(b.get("restarts") or [])} for b in before]
    return out
