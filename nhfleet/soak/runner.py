"""The soak's watch over a running fleet: its launcher's output, the kills of the plan, each
process's figures from ``/proc``, and the processes left once the launcher has exited.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from nhfleet.procfs import Series, fleet_pids, role, sample
from nhfleet.soak.kills import (
    END_MARGIN_S,
    RECOVER_LIMIT_S,
    SERVICES,
    SETTLE_S,
    WARMUP_S,
    Kill,
    Recovery,
    pick_robot,
)

__all__ = ["Watch", "SAMPLE_EVERY_S", "LEFT_GRACE_S"]

#: Seconds between two figures of each process (CPU, RSS, PSS).
SAMPLE_EVERY_S = 2.0
#: Seconds the fleet's processes get to go after the launcher exited.
LEFT_GRACE_S = 10.0


class Watch:
    """Runs the launcher command ``cmd`` and the kills of ``plan`` on its fleet.

    Parameters
    ----------
    cmd : list of str
        The ``nhfleet run`` command line (``--restart``, its own port and prefix).
    markers : tuple of str
        What every process of this fleet names in its title (its prefix, its endpoint).
    n : int
        Robots in the fleet.
    logs : Path
        The run's ``logs`` directory.
    plan : list of Kill
        The kills, in time order (:func:`nhfleet.soak.kills.plan_kills`).
    soak_s : float
        Seconds the fleet runs; figures are taken up to then (not while files are written).
    seed : int
        Seed of the choice of the robots killed.
    """

    def __init__(self, cmd: list[str], markers: tuple[str, ...], n: int, logs: Path,
                 plan: list[Kill], soak_s: float, seed: int) -> None:
        self.cmd, self.markers, self.n, self.plan = cmd, markers, n, plan
        self.soak_s = soak_s
        self.recovery = Recovery(logs)
        self.rng = random.Random(seed)
        self.series: dict[int, Series] = {}
        self.lines: list[tuple[float, str]] = []
        self.left_behind: list[str] = []
        self.t0 = 0.0
        self.returncode: int | None = None
        self.wall = 0.0  #: seconds from the launch to the launcher's exit
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- the launcher
    def _echo(self, proc: subprocess.Popen[str]) -> None:
        """Print the launcher's output as it comes, and keep it with its times."""
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            with self._lock:
                self.lines.append((time.time() - self.t0, line.rstrip("\n")))

    def run(self) -> int:
        """Run the fleet to its end; return the launcher's exit code."""
        self.t0 = time.time()
        proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, bufsize=1)
        echo = threading.Thread(target=self._echo, args=(proc,), daemon=True)
        echo.start()
        next_sample = self.t0 + WARMUP_S
        seen = 0
        try:
            while proc.poll() is None:
                time.sleep(0.5)
                now = time.time()
                pids = {p: c for p, c in fleet_pids(*self.markers).items()
                        if c.startswith("nhfleet ")}
                if now >= next_sample and now - self.t0 <= self.soak_s:
                    self._sample(pids, now)
                    next_sample = now + SAMPLE_EVERY_S
                with self._lock:
                    new, seen = self.lines[seen:], len(self.lines)
                self._follow(new, now)
                self._kill_due(pids, now)
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGINT)
            proc.wait()
        self.wall = time.time() - self.t0
        echo.join(timeout=5.0)
        self.returncode = proc.returncode
        self._left()
        return int(proc.returncode)

    # ---------------------------------------------------------------- figures
    def _sample(self, pids: dict[int, str], now: float) -> None:
        for s in self.series.values():
            if s.pid not in pids:
                s.alive_at_end = False
        for pid, cmd in pids.items():
            got = sample(pid)
            if got is None:
                continue
            if pid not in self.series:
                self.series[pid] = Series(pid, role(cmd))
            self.series[pid].add(now - self.t0, got)

    # ---------------------------------------------------------------- kills
    def _made(self) -> list[Kill]:
        return [k for k in self.plan if k.at_s is not None]

    def _follow(self, new: list[tuple[float, str]], now: float) -> None:
        """Note each kill's restart (the launcher's line) and its return (its log)."""
        made = self._made()
        for t, line in new:
            for k in made:
                if k.restart_s is None and t >= k.at_s and self.recovery.restart_line(k, line):
                    k.restart_s = t
                    break
        for i, k in enumerate(made):
            if k.back_s is None and self.recovery.back(k, made[:i]):
                k.back_s, k.back_wall = now - self.t0, now

    def _whole(self, pids: dict[int, str], now: float) -> bool:
        """Every process of the fleet runs, and every kill so far was taken a while ago."""
        made = self._made()
        if any(k.back_s is None for k in made):
            return False
        if made and now - self.t0 < max(k.back_s or 0.0 for k in made) + SETTLE_S:
            return False
        roles = [role(c) for c in pids.values()]
        return all(s in roles for s in SERVICES) and \
            sum(r.startswith("agent ") for r in roles) >= self.n

    def _kill_due(self, pids: dict[int, str], now: float) -> None:
        """Make the next kill of the plan if it is due and the fleet is whole."""
        rest = [k for k in self.plan if k.at_s is None and k.skipped is None]
        if not rest or now - self.t0 < rest[0].planned_s:
            return
        k = rest[0]
        late = now - self.t0 - k.planned_s
        if not self._whole(pids, now):
            if late > RECOVER_LIMIT_S or now - self.t0 > self.soak_s - END_MARGIN_S / 2:
                waiting = [f"{x.name} (killed at {x.at_s:.0f} s)" for x in self._made()
                           if x.back_s is None]
                k.skipped = ("the fleet was not whole: " + (", ".join(waiting) +
                                                           " not back" if waiting else
                                                           "a process missing"))
            return
        if k.what == "robot":
            running = {int(r.split()[1]): p for p, c in pids.items()
                       if (r := role(c)).startswith("agent ") and r.split()[1].isdigit()}
            k.robot = pick_robot(self.rng, sorted(running), self._made())
            k.pid = running[k.robot]
        else:
            k.pid = next(p for p, c in pids.items() if role(c) == k.what)
        k.at_s, k.wall = now - self.t0, now
        try:
            os.kill(k.pid, signal.SIGKILL)
        except ProcessLookupError:  # it died on its own: the kill is not the soak's
            k.at_s = k.wall = None
            k.skipped = f"{k.name} (pid {k.pid}) had exited before its kill"
        else:
            print(f"nhfleet soak: killed {k.name} (pid {k.pid}) at {k.at_s:.1f} s",
                  flush=True)

    # ---------------------------------------------------------------- at the end
    def _left(self) -> None:
        """Wait for the fleet's processes to go; kill and note those that stay."""
        deadline = time.time() + LEFT_GRACE_S
        while (left := fleet_pids(*self.markers)) and time.time() < deadline:
            time.sleep(0.2)
        self.left_behind = [f"{pid}: {cmd}" for pid, cmd in left.items()]
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def output(self) -> list[str]:
        with self._lock:
            return [line for _, line in self.lines]
