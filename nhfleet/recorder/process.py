"""The recorder process: ``python -m nhfleet.recorder CONFIG --out DIR [--resume]``.

It subscribes to every robot's state, the robots' and the emulator's status and the
emulator's statistics, files them into a :class:`~nhfleet.recorder.collector.Recording`
(journaled to ``DIR/recording.sqlite`` as it goes) until the run is over
(:func:`record`), and writes ``DIR/trajectory.npz`` and ``DIR/summary.json``: when every
robot's last sample and the emulator's final statistics are in, or on SIGINT/SIGTERM, a
``stop`` message or the launcher's exit. ``recording.complete`` is true only if every
sample of every robot is in (the last one and no gap before it). It reports its progress on
``<prefix>/recorder/status`` every :data:`PROGRESS_INTERVAL_S`.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import sqlite3
import sys
import time
from pathlib import Path

import zenoh

from nhfleet.net.config.runtime import RuntimeConfig, add_run_arguments, resolve_run
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.estop import EstopHolder
from nhfleet.net.lifecycle import StopFlag, process_main
from nhfleet.net.router_link import RouterLink
from nhfleet.net.scheduling import catch_up_cpu, yield_cpu_recoverably
from nhfleet.net.session import Mailbox, open_session, put_options, state_cache
from nhfleet.net.wire import Keys, Status
from nhfleet.recorder.collector import Recording
from nhfleet.recorder.journal import DB_NAME

__all__ = ["record", "EndWatch", "add_arguments", "run", "main", "PROGRESS_INTERVAL_S",
           "STATS_TIMEOUT_S"]

#: Wall seconds between the recorder's progress reports on ``<prefix>/recorder/status``.
PROGRESS_INTERVAL_S = 0.5
#: How long the recorder waits for the emulator's final statistics after the last sample.
STATS_TIMEOUT_S = 10.0
#: How long a restarted recorder waits for the emulator's replies of the states it missed.
RECOVER_TIMEOUT_S = 5.0
#: Lockstep, after a router outage: when to ask the emulator for the states its lost
#: ``record`` messages carried, wall s after the recorder's link came back (the emulator's
#: queryable comes back with its own link, a moment apart; a sample asked for twice is
#: filed once).
LOCKSTEP_ASK_AFTER_S = (0.1, 0.5, 1.5, 4.0)
#: How long the recorder waits after the last sample for the bridges' final statuses, s
#: (a bridge brakes its vehicle, then HOLD: 4.5 s at most, nhfleet.bridge.process).
BRIDGE_FINAL_WAIT_S = 6.0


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
    # lockstep: the robots' states come relayed by the emulator, many in one ``record``
    # (the router copies none of them to the recorder); realtime: from the robots, so that
    # the recording goes on while the emulator is gone
    states = keys.emulator_record if rc.clock == "lockstep" else keys.all_states
    watched = (states, keys.all_status, keys.emulator_stats, keys.emulator_status,
               keys.control_stop, keys.clock(1),  # every go carries the same t0_wall
               keys.all_bridges)
    with contextlib.ExitStack() as declared:
        declared.callback(journal.close)  # whatever happens, commit what was filed
        for k in watched:
            # the states (N per period) are taken at each look at the mailbox, without a
            # thread woken for each; the control and status keys wake it
            # realtime: what the robots' caches hold that it did not hear (this recorder
            # restarted, or the router did) comes again, each sample once
            declared.enter_context(mail.subscribe(
                session, k, pull=k == states,
                history=state_cache(rc) if k == keys.all_states else 0))
        declared.enter_context(session.liveliness().declare_token(keys.recorder_alive))
        # the recorder, always there while a fleet runs, holds the emergency stop's latch
        # too: a restarted emulator (or bridge) asks the holders, the recorder among them
        declared.enter_context(EstopHolder(session, keys))
        if resume:
            got = _recover_missed(rec, keys, session)
            if rec.restarts:
                rec.restarts[-1]["samples_from_emulator"] = got
        complete, reason = _record_until_done(rec, keys, mail, session, rc, stop)
        journal.flush()  # a crash while writing the files leaves the whole run here
        try:
            summary = rec.write(out_dir, complete, reason)
        except OSError as exc:  # a full disk: what the journal committed is recoverable
            print(f"recorder: cannot write the run's files in {out_dir}: "
                  f"{exc.strerror or exc}; the samples committed are in {db_path}: free "
                  f"some space, then `nhfleet recover {out_dir}`", file=sys.stderr, flush=True)
            return 1
        journal.finish(complete, reason)
    print(f"recorder: wrote {out_dir} ({summary['recording']['samples_received']} of "
          f"{summary['recording']['samples_expected']} samples, {reason})", flush=True)
    # a gap the router's outage explains (nhfleet run --restart brought it back) is stated,
    # not a failure: every other sample is in
    return 0 if complete or summary["recording"].get("gaps_explained") else 3


def _recover_missed(rec: Recording, keys: Keys, session: zenoh.Session,
                    timeout: float = RECOVER_TIMEOUT_S, since: float | None = None) -> int:
    """Ask the emulator for the robots' recent states and file those missed; returns how
    many.

    A restarted recorder asks for all it keeps (realtime: about 10 s of them); a lockstep
    recorder back from a router outage, for those from ``since`` on (its first missing
    sample: the ``record`` messages the router's death lost). Once its subscriptions are
    declared: what is put meanwhile is heard either way, and a sample heard twice is
    filed once."""
    before, dup = rec.messages, rec.duplicates
    n = 0
    selector = keys.emulator_states() if since is None else \
        f"{keys.emulator_states()}?since={since!r}"
    try:
        # no consolidation: every reply of a robot comes on its one key, each one counts
        for reply in session.get(selector, timeout=timeout,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                continue
            robot = str(reply.ok.key_expr).rsplit("/", 1)[-1]
            rec.handle_safely(keys, keys.state(int(robot)) if robot.isdigit() else "",
                              reply.ok.payload.to_bytes())
            n += 1
    except Exception as exc:  # no emulator, a refused query: the gap stays, and says so
        print(f"recorder: could not ask the emulator for the missed samples: {exc}",
              file=sys.stderr, flush=True)
    got = rec.messages - before
    rec.duplicates = dup  # what it had already is no duplicate of the fleet's
    print(f"recorder: {got} missed samples recovered from the emulator ({n} replies)",
          file=sys.stderr, flush=True)
    return got


def _ask_for_lost_records(rec: Recording, keys: Keys, session: zenoh.Session) -> None:
    """Lockstep: ask the emulator for the samples from the first missing one on (the
    ``record`` messages a router's death lost); those it brings count to the last outage."""
    got = _recover_missed(rec, keys, session, since=rec.first_missing_t())
    if rec.outages:
        outage = rec.outages[-1]
        outage["samples_from_emulator"] = int(outage.get("samples_from_emulator") or 0) + got


class EndWatch:
    """When the recording of a run is over, from what has come in (no I/O).

    Over once every robot's last sample (or, with robots lost, every survivor's) and the
    emulator's final statistics are in, and then every robot's closing status (a lost one
    excepted) and every bridge's final one, or at most :meth:`wait` s later: a lockstep
    robot sends its closing status (with the links it dropped) on the emulator's stop,
    which comes with the final statistics, and a bridge its own once its vehicle is held.
    """

    def __init__(self) -> None:
        #: wall time every robot's last sample was in (with robots lost, every survivor's)
        self.in_at: float | None = None

    @staticmethod
    def wait(rec: Recording) -> float:
        """How long the closing statuses are waited for, s: a bridge's comes a few seconds
        after its robot's last sample (its vehicle braked, then in HOLD); a dead bridge or
        agent never sends one."""
        return BRIDGE_FINAL_WAIT_S if rec.bridges.expected else 2.0

    def verdict(self, rec: Recording, final_stats: bool, now: float
                ) -> tuple[bool, str] | None:
        """``(complete, why)`` once the run is over, else None."""
        lost = rec.lost_robots() if final_stats and not rec.last_in else []
        if self.in_at is None and (rec.last_in or (lost and rec.survivors_in(lost))):
            self.in_at = now
        if self.in_at is None:
            return None
        if final_stats and ((rec.agents_done(skip=[r["robot"] for r in lost])
                             and rec.bridges.done()) or now - self.in_at > self.wait(rec)):
            if not lost:
                return True, "every robot's last sample and the final network statistics"
            names = ", ".join(f"robot {r['robot']} after t = {r.get('t_last_sample_s')} s"
                              for r in lost)
            return False, (f"every other robot's last sample and the final network "
                           f"statistics; lost: {names}")
        if rec.last_in and now - self.in_at > STATS_TIMEOUT_S:
            return True, ("every robot's last sample; no final network statistics from the "
                          "emulator")
        return None


def _record_until_done(rec: Recording, keys: Keys, mail: Mailbox, session: zenoh.Session,
                       rc: RuntimeConfig, stop: StopFlag) -> tuple[bool, str]:
    """File messages until the run is over; return (complete, why it ended)."""
    idle_limit = rc.start_timeout_s + 5.0
    last_msg = time.time()
    end = EndWatch()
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
    asks: list[float] = []  # lockstep: when to ask the emulator for what an outage lost
    asked_at_end = False
    link = RouterLink(session)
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
        losses = link.losses
        if rec.note_link(link.look(), now, lost=link.losses > losses) \
                and rc.clock == "lockstep":
            # back from a router outage: the emulator's records it carried are lost
            asks = [now + dt for dt in LOCKSTEP_ASK_AFTER_S]
        final_stats = rec.netstats is not None and rec.netstats.get("final")
        # what an outage lost is asked for on schedule, and at the latest with the run's
        # end (the emulator waits a moment before it exits)
        if asks and (now >= asks[0] or (final_stats and rec.last_in)):
            asks = [] if final_stats else asks[1:]
            _ask_for_lost_records(rec, keys, session)
        elif final_stats and rec.last_in and rc.clock == "lockstep" and not asked_at_end:
            # once more at the end, whatever is missing: a loss no look saw (a router back
            # between two looks), records an ask came too early for
            asked_at_end = True
            if math.isfinite(rec.first_missing_t()):
                _ask_for_lost_records(rec, keys, session)
        if now >= next_progress:
            report = rec.progress_report()
            status = Status(state=report.pop("state"), t=report.pop("t"), extra=report)
            session.put(keys.recorder_status, status.to_wire(), **put_options())
            next_progress = now + PROGRESS_INTERVAL_S
        over = end.verdict(rec, bool(final_stats), now)
        if over is not None:
            return over
        if final_stats and not rec.last_in and end.in_at is None and now - last_msg > 2.0:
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
