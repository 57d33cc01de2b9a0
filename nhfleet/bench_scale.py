"""``nhfleet bench --sections scale``: a thousand robot processes on this machine.

One real run of ``nhfleet run`` (lockstep; ring with chords, degree 4, law (31), common
delay 0.5 s; 1,000 robots, 10 s simulated), every agent its own process forked from the
fork server (:mod:`nhfleet.agents.forkserver`), with its own Zenoh session. Reported beside
the goals of the performance issue:

* ``startup_s``: launch to the emulator's ``go``, which it sends once every robot's
  ``init`` sample is in (goal: <= 60 s);
* ``speedup``: simulated seconds per wall second from ``go`` to the last sample;
* ``agent_pss_mb``: each agent's proportional memory (``/proc/<pid>/smaps_rollup``; a
  page shared by k processes counts 1/k), median and largest, sampled while every agent
  was alive (goal: <= 10 MB), and the agents' own last reports;
* the router's, the emulator's, the recorder's and the fork server's largest PSS and RSS.

The memory is read from outside (:class:`MemoryWatch`) every few seconds: a full sweep of a
thousand processes costs a fraction of a second of CPU, not worth taking more often.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

__all__ = ["GOAL_STARTUP_S", "GOAL_AGENT_PSS_MB", "MemoryWatch", "scale_run", "scale_section"]

#: Goals of the performance issue for a thousand robot processes.
GOAL_STARTUP_S = 60.0
GOAL_AGENT_PSS_MB = 10.0
#: Wall seconds between two sweeps of the fleet's memory.
SWEEP_S = 5.0
_ROLES = ("router", "emulator", "recorder", "forkserver", "run")


def _memory(pid: int) -> tuple[float, float] | None:
    """PSS and RSS of ``pid``, MB (None: gone)."""
    found = {}
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                key = line.split(":", 1)[0]
                if key in ("Pss", "Rss"):
                    found[key] = int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return (found["Pss"], found["Rss"]) if len(found) == 2 else None


def _fleet_processes(prefix: str) -> dict[int, str]:
    """pid -> role (``agent``, ``router``, ...) of the processes whose title names ``prefix``."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if prefix not in cmd or not cmd.startswith("nhfleet "):
            continue
        role = cmd.split()[1]
        if role in ("agent", *_ROLES):
            out[int(entry.name)] = role
    return out


class MemoryWatch:
    """Sweeps a running fleet's memory (by its key prefix) until :meth:`stop`.

    Attributes
    ----------
    peaks : dict
        role -> the largest (PSS, RSS) seen of that process (router, emulator, ...).
    agents : list of float
        The agents' PSS in the sweep that saw the most agents alive.
    """

    def __init__(self, prefix: str, every_s: float = SWEEP_S) -> None:
        self.prefix, self.every_s = prefix, every_s
        self.peaks: dict[str, tuple[float, float]] = {}
        self.agents: list[float] = []
        self.agents_rss: list[float] = []
        self.sweeps = 0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="memory-watch")
        self._thread.start()

    def _run(self) -> None:
        while not self._done.wait(self.every_s):
            self.sweep()

    def sweep(self) -> None:
        pss, rss = [], []
        for pid, role in _fleet_processes(self.prefix).items():
            mem = _memory(pid)
            if mem is None:
                continue
            if role == "agent":
                pss.append(mem[0])
                rss.append(mem[1])
            else:
                old = self.peaks.get(role, (0.0, 0.0))
                self.peaks[role] = (max(old[0], mem[0]), max(old[1], mem[1]))
        if len(pss) >= len(self.agents):
            self.agents, self.agents_rss = pss, rss
        self.sweeps += 1

    def stop(self) -> None:
        self._done.set()
        self._thread.join(30.0)


def scale_run(robots: int = 1000, duration: float = 10.0, tau: float = 0.5,
              timeout: float = 7200.0, tmp: Path | None = None) -> dict[str, Any]:
    """One lockstep run of ``robots`` forked robot processes; its figures.

    Returns
    -------
    dict
        ``n``, ``duration_s``, ``returncode``, ``complete``, ``command_wall_s``,
        ``startup_s``, ``speedup``, ``missing``, ``agent_pss_mb`` / ``agent_pss_max_mb`` /
        ``agent_rss_mb`` (sampled from outside, ``agents_sampled`` of them),
        ``agent_pss_reported_mb`` (median of the agents' own last reports), ``memory_mb``
        (role -> largest ``{"pss", "rss"}``), and ``error`` (the command's last output) if
        it wrote no run.
    """
    from nhfleet.bench_fleet import _NHFLEET, _free_port, summary_figures
    from nhfleet.generate import generate

    tmp = tmp or Path(tempfile.mkdtemp(prefix="nhbench-scale-"))
    cfg = tmp / f"ring-chords-{robots}.toml"
    cfg.write_text(generate(robots=robots, graph="ring-chords", degree=4, law=31, delay=tau,
                            duration=duration, seed=1))
    out = tmp / f"scale-{robots}"
    port, prefix = _free_port(), f"nhbench/{uuid.uuid4().hex[:10]}"
    cmd = [*_NHFLEET, "run", str(cfg), "--out", str(out), "--listen",
           f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--quiet", "--force"]
    watch = MemoryWatch(prefix)
    started = time.time()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        code, said = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired:
        code, said = None, f"timed out after {timeout:.0f} s"
    wall = time.time() - started
    watch.stop()
    result: dict[str, Any] = {"n": robots, "duration_s": duration, "tau_s": tau,
                              "returncode": code, "command_wall_s": wall}
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
        result["error"] = said[-2000:]
    if isinstance(summary, dict):
        # a run that never began has no network statistics: its figures are missing
        summary = {**summary, **{k: summary.get(k) or {} for k in ("network", "recording")}}
        fig = summary_figures(summary, started)
        result.update({k: fig.get(k) for k in ("startup_s", "speedup", "missing", "complete",
                                                "agent_pss_mb")})
        result["agent_pss_reported_mb"] = result.pop("agent_pss_mb")
    pss = watch.agents
    result.update({
        "agents_sampled": len(pss),
        "agent_pss_mb": statistics.median(pss) if pss else None,
        "agent_pss_max_mb": max(pss) if pss else None,
        "agent_rss_mb": statistics.median(watch.agents_rss) if pss else None,
        "memory_mb": {role: {"pss": p, "rss": r} for role, (p, r) in watch.peaks.items()},
    })
    return result


def _f(x: Any, digits: int = 1) -> str:
    return f"{x:.{digits}f}" if isinstance(x, int | float) and not isinstance(x, bool) else "-"


def scale_section(quick: bool, robots: int | None = None, say: Any = print) -> dict[str, Any]:
    """The ``scale`` section: :func:`scale_run` of 1,000 robots, 10 s (quick: 50, 2 s)."""
    n = robots or (50 if quick else 1000)
    duration = 2.0 if quick else 10.0
    say(f"scale: {n} robot processes forked from one parent, lockstep, ring with chords "
        f"(degree 4), law 31, tau 0.5 s, {duration:g} s; goals: every init in <= "
        f"{GOAL_STARTUP_S:g} s, agent PSS <= {GOAL_AGENT_PSS_MB:g} MB")
    r = scale_run(n, duration)
    r["passed"] = (r.get("returncode") == 0 and r.get("complete") is True
                   and isinstance(r.get("startup_s"), float)
                   and r["startup_s"] <= GOAL_STARTUP_S
                   and isinstance(r.get("agent_pss_mb"), float)
                   and r["agent_pss_max_mb"] <= GOAL_AGENT_PSS_MB)
    mem = r["memory_mb"]
    say(f"  start-up to every init {_f(r.get('startup_s'))} s; {_f(r.get('speedup'), 3)}x "
        f"real time; command {_f(r.get('command_wall_s'))} s; missing {r.get('missing')}; "
        f"exit {r.get('returncode')}")
    say(f"  agent PSS median {_f(r.get('agent_pss_mb'), 2)} MB, largest "
        f"{_f(r.get('agent_pss_max_mb'), 2)} MB ({r.get('agents_sampled')} sampled; RSS "
        f"{_f(r.get('agent_rss_mb'))} MB); passed {r['passed']}")
    say("  " + ", ".join(f"{role} PSS {_f(m['pss'])} MB (RSS {_f(m['rss'])})"
                         for role, m in sorted(mem.items())))
    if "error" in r:
        say(f"  no run written: {r['error'][-300:]}")
    return r
