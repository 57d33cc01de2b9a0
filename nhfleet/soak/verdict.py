"""A soak's verdict: the gaps each kill left in the recording, the memory of each long-lived
process, the errors in the logs; and the failures among them.

How each is judged:

* **Gaps.** A sample of robot ``i`` at period ``k`` is scheduled at wall time
  ``t0_wall + k * period / time_scale``. A missing one is explained by the kill of robot
  ``i`` if its schedule falls between that kill and the robot's rejoin (widened by
  :data:`GAP_MARGIN_S`), or by a router outage the recording states (``router_outages``,
  with the recorder's own margins). Every other missing sample is unexplained, the ones in
  the window of the emulator's or the recorder's kill included: neither death may lose a
  sample (the recorder recovers what it missed from the emulator's cache).
* **Memory.** Over the second half of each process's life in the soak (at least
  :data:`MIN_LIFE_S` of it), the least-squares slope of its RSS times that half's length is
  its growth; it must stay within :data:`MEM_TOL_MB` or :data:`MEM_TOL_FRACTION` of its
  size, whichever is larger. The recorder may grow by what it files meanwhile on top: its
  arrays hold the whole run, ``bytes_per_sample`` each (most are written in full when it
  starts, so it grows by less), a bound on its growth, not a leak.
* **Errors.** A traceback, or a line that says ``error`` or ``failed``, in the launcher's
  output or in any process's log; a malformed message counted by the emulator or the
  recorder.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from nhfleet.procfs import Series, kind
from nhfleet.recorder.collector import OUTAGE_MARGIN_S
from nhfleet.soak.kills import Kill

__all__ = ["GAP_MARGIN_S", "MIN_LIFE_S", "MEM_TOL_MB", "MEM_TOL_FRACTION", "gaps",
           "memory", "errors"]

#: A robot's kill explains its samples scheduled from this long before the kill (its last
#: periods not yet published) to this long after its rejoin.
GAP_MARGIN_S = (1.0, 1.5)
#: A process must have lived this long in the soak for its memory to be judged.
MIN_LIFE_S = 20.0
#: Growth over the second half of a process's life that counts as flat: MB, or a fraction.
MEM_TOL_MB = 3.0
MEM_TOL_FRACTION = 0.05

_ERROR = re.compile(r"traceback|\berror\b|\bfailed\b", re.IGNORECASE)


def _missing(rec: dict[str, Any], n: int) -> list[np.ndarray]:
    """Per robot (0-based), the periods whose sample is missing (``recording.gaps``)."""
    out = [np.zeros(0, dtype=np.int64) for _ in range(n)]
    for robot, ranges in (rec.get("gaps") or {}).items():
        i = int(robot) - 1
        if 0 <= i < n:
            out[i] = np.concatenate([np.arange(a, b + 1) for a, b in ranges] or
                                    [np.zeros(0, dtype=np.int64)])
    return out


def gaps(summary: dict[str, Any], kills: list[Kill], t0: float, n: int) -> dict[str, Any]:
    """Fill each kill's ``gap`` (the samples missing in its window, explained or not) and
    return the recording's missing samples, explained and not (``t0``: the soak's start,
    Unix time; windows are given in seconds into the soak)."""
    rec = summary.get("recording") or {}
    h = float(rec.get("period_s") or 0.02)
    scale = float((summary.get("runtime") or {}).get("time_scale") or 1.0)
    t0_wall = rec.get("t0_wall")
    missing = _missing(rec, n)
    total = int(sum(m.size for m in missing))
    outages = [(float(o["from_wall"]) - OUTAGE_MARGIN_S[0],
                math.inf if o.get("to_wall") is None else float(o["to_wall"]) + OUTAGE_MARGIN_S[1])
               for o in rec.get("router_outages") or []]
    if t0_wall is None:
        return {"missing_samples": total, "explained": 0, "unexplained": total,
                "unexplained_by_robot": {}, "note": "no t0_wall: the run never started"}
    sched = [float(t0_wall) + m * h / scale for m in missing]
    explained = [np.zeros(m.size, dtype=bool) for m in missing]
    for lo, hi in outages:
        for i in range(n):
            explained[i] |= (sched[i] >= lo) & (sched[i] <= hi)
    for k in kills:
        if k.wall is None:
            continue
        lo = k.wall - GAP_MARGIN_S[0]
        hi = (math.inf if k.back_wall is None else k.back_wall) + GAP_MARGIN_S[1]
        if k.what == "router":  # its gap is the outage the recording states
            hi = max([hi, *(b for a, b in outages if a <= hi)])
        robots = [k.robot - 1] if k.what == "robot" and k.robot else range(n)
        count = expl = 0
        for i in robots:
            inside = (sched[i] >= lo) & (sched[i] <= hi)
            if k.what == "robot":
                explained[i] |= inside
            count += int(inside.sum())
            expl += int((inside & explained[i]).sum())
        k.gap = {"window_s": [lo - t0, None if math.isinf(hi) else hi - t0],
                 "missing_samples": count, "explained": expl, "unexplained": count - expl,
                 "by": {"robot": "its restart", "router": "the router's outage"}.get(k.what)
                 if count else None}
    left = {str(i + 1): int((~explained[i]).sum()) for i in range(n) if (~explained[i]).any()}
    return {"missing_samples": total, "explained": total - sum(left.values()),
            "unexplained": sum(left.values()), "unexplained_by_robot": left}


def _growth(points: list[tuple[float, float]]) -> tuple[float, float]:
    """(slope MB/s, growth MB over the points' span) of a least-squares line."""
    t = np.array([p[0] for p in points])
    y = np.array([p[1] for p in points])
    slope = float(np.polyfit(t - t[0], y, 1)[0]) if t.size >= 2 and np.ptp(t) > 0 else 0.0
    return slope, slope * float(np.ptp(t))


def memory(series: list[Series], recorder_bytes_per_sample: float, samples_per_s: float
           ) -> list[dict[str, Any]]:
    """Per process that lived :data:`MIN_LIFE_S` in the soak: its RSS growth over the
    second half of its life, what is allowed, and whether it is flat."""
    rows = []
    for s in series:
        life = s.last[0] - s.first[0]
        if life < MIN_LIFE_S:
            continue
        mid = s.first[0] + life / 2.0
        half = [(p[0], p[2]) for p in s.points if p[0] >= mid]
        if len(half) < 3:
            continue
        slope, growth = _growth(half)
        span = half[-1][0] - half[0][0]
        allowed = max(MEM_TOL_MB, MEM_TOL_FRACTION * half[0][1])
        expected = None
        if kind(s.role) == "recorder":
            expected = recorder_bytes_per_sample * samples_per_s * span / 1e6
            allowed += expected
        rows.append({"pid": s.pid, "role": s.role, "from_s": half[0][0], "to_s": half[-1][0],
                     "rss_mb_from": half[0][1], "rss_mb_to": half[-1][1],
                     "slope_mb_per_min": 60.0 * slope, "growth_mb": growth,
                     "expected_mb": expected, "allowed_mb": allowed,
                     "flat": growth <= allowed})
    return rows


def errors(lines: Iterable[str], logs: Path) -> list[str]:
    """Lines of the launcher's output (``lines``) and of every log in ``logs`` that report
    an error (a traceback, ``error``, ``failed``), each prefixed with where it was."""
    found = [f"output: {ln}" for ln in lines if _ERROR.search(ln)]
    for log in sorted(logs.glob("*.log")):
        try:
            text = log.read_text(errors="replace")
        except OSError:
            continue
        found += [f"{log.name}: {ln}" for ln in text.splitlines() if _ERROR.search(ln)]
    return found
