"""A fleet's processes seen from ``/proc``: which are running, and each one's CPU time and
memory (RSS, PSS), for the soak (over its hours) and the bench (:class:`nhfleet.bench_fleet.
RoleCpu`, over one run).

Every fleet process carries a title (``nhfleet <role> ...``, :func:`nhfleet.net.lifecycle.
set_process_title`) naming the fleet's key prefix or endpoint, so one fleet's processes are
told apart from another's on the same host.
"""

from __future__ import annotations

import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["fleet_pids", "cpu_seconds", "sample", "role", "kind", "Series", "process_table",
           "kind_table"]


def fleet_pids(*markers: str) -> dict[int, str]:
    """Live processes (not zombies) whose command line (or title) names one of ``markers``."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if any(m in cmd for m in markers) and ") Z " not in stat:
            out[int(entry.name)] = cmd.strip()
    return out


def cpu_seconds(pid: int | str) -> float | None:
    """A process's CPU time so far (user + system), s, or None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def sample(pid: int) -> dict[str, float] | None:
    """CPU seconds, RSS and PSS (MB) of a process, or None if it is gone."""
    cpu = cpu_seconds(pid)
    if cpu is None:
        return None
    try:
        mem = {}
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            key = line.split(":", 1)[0]
            if key in ("Rss", "Pss"):
                mem[key] = int(line.split()[1]) / 1024.0
        return {"cpu_s": cpu, "rss_mb": mem.get("Rss", -1.0), "pss_mb": mem.get("Pss", -1.0)}
    except (OSError, IndexError, ValueError):
        return None


def role(cmd: str) -> str:
    """``agent 3``, ``router``, ``emulator``, ... from a fleet process's title."""
    words = cmd.split()
    if "nhfleet" in words:
        i = words.index("nhfleet")
        rest = words[i + 1:i + 3]
        return " ".join(rest) if rest and rest[0] == "agent" else (rest[0] if rest else cmd)
    return words[0] if words else "?"


def kind(role_: str) -> str:
    """The kind of a process: ``agent`` for every robot, else its role."""
    return role_.split()[0] if role_ else "?"


@dataclass
class Series:
    """One process's figures over the soak: (seconds into the soak, CPU s, RSS MB, PSS MB)."""

    pid: int
    role: str
    points: list[tuple[float, float, float, float]] = field(default_factory=list)
    alive_at_end: bool = True

    def add(self, t: float, s: dict[str, float]) -> None:
        self.points.append((t, s["cpu_s"], s["rss_mb"], s["pss_mb"]))

    @property
    def first(self) -> tuple[float, float, float, float]:
        return self.points[0]

    @property
    def last(self) -> tuple[float, float, float, float]:
        return self.points[-1]

    def cpu_percent(self) -> float | None:
        """CPU share between its first and its last figures, percent of one core."""
        span = self.last[0] - self.first[0]
        return None if span <= 0 else 100.0 * (self.last[1] - self.first[1]) / span


def process_table(series: list[Series]) -> list[dict[str, Any]]:
    """Per process: role, CPU share, memory at its first and at its last figures."""
    rows = []
    for s in sorted(series, key=lambda s: (s.role, s.first[0])):
        rows.append({"pid": s.pid, "role": s.role, "alive_at_end": s.alive_at_end,
                     "from_s": s.first[0], "to_s": s.last[0], "cpu_percent": s.cpu_percent(),
                     "rss_mb_start": s.first[2], "rss_mb_end": s.last[2],
                     "pss_mb_start": s.first[3], "pss_mb_end": s.last[3]})
    return rows


def kind_table(series: list[Series]) -> list[dict[str, Any]]:
    """Per kind of process: how many there were, their CPU share (mean of one process, of
    those alive at the end), and their median RSS and PSS at the start of the soak (those
    there after the warm-up) and at its end (those alive at the end)."""
    out = []
    kinds = sorted({kind(s.role) for s in series})
    for k in kinds:
        mine = [s for s in series if kind(s.role) == k]
        t0 = min(s.first[0] for s in mine)
        first = [s for s in mine if s.first[0] <= t0 + 5.0] or mine
        last = [s for s in mine if s.alive_at_end] or mine
        cpu = [c for s in last if (c := s.cpu_percent()) is not None]
        out.append({
            "kind": k, "processes": len(mine), "alive_at_end": sum(s.alive_at_end for s in mine),
            "cpu_percent": statistics.fmean(cpu) if cpu else None,
            "rss_mb_start": statistics.median(s.first[2] for s in first),
            "rss_mb_end": statistics.median(s.last[2] for s in last),
            "pss_mb_start": statistics.median(s.first[3] for s in first),
            "pss_mb_end": statistics.median(s.last[3] for s in last)})
    return out
