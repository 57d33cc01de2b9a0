"""What the launcher says: progress lines while a run goes on, and its report at the end.

The progress comes from the recorder's reports on ``<prefix>/recorder/status``
(:class:`Progress`, fed by the launcher's own Zenoh client); the report from the run
directory the recorder wrote (:func:`report_run`). Both tolerate any content: a summary or a
status holds what other processes sent, and a field of the wrong type is shown as missing.
"""

from __future__ import annotations

import math
import shutil
import sys
from pathlib import Path
from typing import Any

from nhfleet.net.checks import is_real, real_or
from nhfleet.net.session import Mailbox
from nhfleet.net.wire import Keys, WireError, decode
from nhfleet.runfiles import RECORDING_DB, read_summary

__all__ = ["Progress", "say_line", "quiet", "final_lines", "late_warning", "report_run",
           "number"]

number = real_or  # ``value`` if it is a finite real number (not a bool), else the default


def _count(value: Any) -> str:
    """A count for display: the integer, or ``?`` for anything else."""
    return str(int(value)) if is_real(value) else "?"


def say_line(line: str) -> None:
    """Print a progress line; a closed terminal (SIGHUP) must not stop the shutdown."""
    try:
        print(line, flush=True)
    except OSError:
        pass


def quiet(line: str) -> None:
    """``--quiet``: no progress lines."""


def _mapping(value: Any) -> dict[str, Any]:
    """``value`` if it is a dict, else an empty one (a wrong type reads as missing)."""
    return value if isinstance(value, dict) else {}


class Progress:
    """What the launcher shows: the recorder's progress reports (its own Zenoh client)."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.report: dict[str, Any] = {}
        self.mail = Mailbox()
        self.malformed = 0

    def pump(self) -> None:
        for item in self.mail.drain():
            try:
                msg = decode(item.payload, ("status",))
                if isinstance(msg, WireError):
                    self.malformed += 1
                elif msg.get("state") == "recording":
                    self.report = msg
            except Exception:  # a progress line is not worth the run
                self.malformed += 1

    def line(self, duration: float, wall: float) -> str:
        """One progress line; a field of the wrong type is shown as missing."""
        r = self.report
        spread = number(r.get("spread"), -1.0)
        shown = f"{spread:9.3e}" if spread >= 0 else "      n/a"
        t = max(number(r.get("t"), 0.0), 0.0)
        return (f"t = {t:7.2f} / {duration:.2f} s | spread {shown} | "
                f"samples {_count(r.get('samples', 0))} | delivered "
                f"{_count(r.get('delivered', 0))} | dropped {_count(r.get('dropped', 0))} | "
                f"missing {_count(r.get('missing', 0))} | wall {wall:6.1f} s")


def final_lines(summary: dict[str, Any], out: Path, wall: float) -> tuple[list[str], bool]:
    """What the launcher says about a written run, and whether the recording is complete.

    Tolerant of any content (a summary holds what other processes sent): a field of the
    wrong type is shown as missing.
    """
    rec = _mapping(summary.get("recording"))
    tot = _mapping(_mapping(summary.get("network")).get("totals"))
    lines = [f"wrote {out}/trajectory.npz and summary.json: {rec.get('samples_received')} of "
             f"{rec.get('samples_expected')} samples ({rec.get('reason')}); delivered "
             f"{tot.get('delivered')}, dropped {tot.get('dropped')}; wall {wall:.1f} s"]
    spread = _mapping(summary.get("final_spread"))
    if spread:
        t_end = number(summary.get("t_end_s"), math.nan)
        lines.append(f"final spread (t = {t_end:g} s): " + ", ".join(
            f"{k} {number(v, math.nan):.2e}" for k, v in spread.items()))
    outages = rec.get("router_outages")
    if isinstance(outages, list) and outages:
        lines.append(f"router outages: {len(outages)}; "
                     f"{rec.get('missing_outside_outages')} samples missing outside them"
                     + (" (every gap is the router's)" if rec.get("gaps_explained") is True
                        else ""))
    return lines, rec.get("complete") is True or rec.get("gaps_explained") is True


def late_warning(summary: dict[str, Any], time_scale: float) -> str | None:
    """A warning if realtime publications ran more than one period late, else None."""
    rec = _mapping(summary.get("recording"))
    late = rec.get("late_periods")
    if isinstance(late, bool) or not isinstance(late, int) or late <= 0:
        return None
    lag = number(rec.get("max_publish_lag_s"), math.nan)
    return (f"nhfleet run: warning: {late} of {rec.get('samples_received')} samples were "
            f"published more than one period late (max lag {lag:.3g} s wall): the fleet "
            f"did not keep up with the wall clock at --time-scale {time_scale:g}; the "
            "realtime figures are not those of a fleet on time")


#: Below this many free bytes a run directory's file system counts as full.
FULL_BELOW_BYTES = 256 * 1024


def _disk_full(out: Path) -> str | None:
    """``"<n> KiB free"`` if ``out``'s file system is (all but) full, else None."""
    try:
        free = shutil.disk_usage(out).free
    except OSError:
        return None
    return f"{free // 1024} KiB free" if free < FULL_BELOW_BYTES else None


def report_run(out: Path, logs: Path, say: Any, wall: float, time_scale: float,
               code: int) -> int:
    """Print what was written; return ``code``, made non-zero if the recording is not whole."""
    summary_path = out / "summary.json"
    if not summary_path.exists():
        full = _disk_full(out)
        print("nhfleet run: no recording was written; "
              + (f"the file system of {out} is full ({full}), its logs too; free some space"
                 if full else f"see {logs}"), file=sys.stderr)
        if (out / RECORDING_DB).is_file():
            print(f"nhfleet run: the samples committed before the recorder stopped are in "
                  f"{out / RECORDING_DB}; rebuild the run directory with: nhfleet recover "
                  f"{out}", file=sys.stderr)
        return code or 1
    try:
        s = read_summary(out)
    except ValueError as exc:  # not JSON: say so rather than die with a traceback
        print(f"nhfleet run: {summary_path} is unreadable: {exc}", file=sys.stderr)
        return code or 1
    s = _mapping(s)
    lines, complete = final_lines(s, out, wall)
    for line in lines:
        say(line)
    warning = late_warning(s, time_scale)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    return code if complete else (code or 1)
