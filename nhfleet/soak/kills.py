"""What a soak kills (``kill -9``) and when, and how it tells that the fleet took each kill
(the launcher restarted the process, and the process is back in the fleet).

A robot process is killed every ``--kill-every`` s after the warm-up; the router, the emulator
and the recorder once each, at the times ``--kill-router``, ``--kill-emulator`` and
``--kill-recorder`` give (seconds into the soak; by default a quarter, a half and three
quarters of it; 0: never). A kill is made only once the fleet is whole again: every process
of it running and every earlier kill taken (:class:`Recovery`), and :data:`SETTLE_S` after
that; a kill that had to wait for it says how long (``deferred_s``).
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nhfleet.agents.errors import ConfigError

__all__ = ["SERVICES", "DEFAULT_FRACTION", "WARMUP_S", "END_MARGIN_S", "MIN_SPACING_S",
           "SETTLE_S", "RECOVER_LIMIT_S", "Kill", "service_times", "plan_kills",
           "pick_robot", "Recovery"]

#: The fleet's services a soak kills once each, in the order of their default times.
SERVICES = ("router", "emulator", "recorder")
#: Where in the soak each service is killed by default (a fraction of its length).
DEFAULT_FRACTION = {"router": 0.25, "emulator": 0.5, "recorder": 0.75}
#: Seconds after the launch before the first kill and the first CPU and memory figures.
WARMUP_S = 10.0
#: No kill in the soak's last seconds: the fleet must have taken it before the run ends.
END_MARGIN_S = 10.0
#: The services are killed at least this far apart (one death at a time).
MIN_SPACING_S = 5.0
#: Seconds between a kill taken (the process back in the fleet) and the next kill.
SETTLE_S = 3.0
#: A kill not taken within this many seconds is a failure of the soak.
RECOVER_LIMIT_S = 60.0

#: The line each process's log gains when it is back in the fleet after a kill (the log of
#: a restarted process is appended to): (log file, text). A robot's is the emulator's note
#: of its rejoin; the router's, its listening again.
_BACK: dict[str, tuple[str, tuple[str, ...]]] = {
    "router": ("router.log", ("router listening on",)),
    "emulator": ("emulator.log", ("emulator: restarted: carries on the running fleet",)),
    "recorder": ("recorder.log", ("missed samples recovered from the emulator",
                                  "could not ask the emulator for the missed samples")),
}


@dataclass
class Kill:
    """One planned ``kill -9`` and what came of it (times in seconds into the soak)."""

    what: str  #: "robot" or one of SERVICES
    planned_s: float
    robot: int | None = None
    at_s: float | None = None
    wall: float | None = None  #: Unix time of the kill
    pid: int | None = None
    restart_s: float | None = None  #: the launcher said it restarts it
    back_s: float | None = None  #: the process is back in the fleet (its log says so)
    back_wall: float | None = None
    skipped: str | None = None  #: why it was not made
    gap: dict[str, Any] = field(default_factory=dict)  #: what it left in the recording

    @property
    def name(self) -> str:
        """The process's name in the run (``agent-3``, ``router``, ...)."""
        return f"agent-{self.robot}" if self.what == "robot" else self.what

    def to_json(self) -> dict[str, Any]:
        out = {"what": self.what, "robot": self.robot, "planned_s": self.planned_s,
               "at_s": self.at_s, "deferred_s": None if self.at_s is None
               else max(0.0, self.at_s - self.planned_s), "wall": self.wall, "pid": self.pid,
               "restart_s": self.restart_s, "back_s": self.back_s, "back_wall": self.back_wall,
               "gap": self.gap}
        if self.skipped is not None:
            out["skipped"] = self.skipped
        return out


def service_times(soak_s: float, given: Mapping[str, float | None]) -> dict[str, float]:
    """Seconds into a ``soak_s`` s soak at which each service is killed (absent: never).

    ``given[name]``: the flag's value, None for its default (:data:`DEFAULT_FRACTION` of the
    soak), 0 for never. Each time must fall after the warm-up and :data:`END_MARGIN_S` before
    the end, the services :data:`MIN_SPACING_S` apart; otherwise a
    :class:`~nhfleet.agents.errors.ConfigError` names the flag and the fix.
    """
    out: dict[str, float] = {}
    for name in SERVICES:
        value = given.get(name)
        flag = f"--kill-{name}"
        if value is None:
            value = round(DEFAULT_FRACTION[name] * soak_s, 3)
            if not WARMUP_S <= value <= soak_s - END_MARGIN_S:
                raise ConfigError(
                    f"{flag}: a {soak_s:g} s soak is too short to kill the {name} at its "
                    f"default time ({DEFAULT_FRACTION[name]:g} of it, {value:g} s; a kill "
                    f"falls at least {WARMUP_S:g} s after the start and {END_MARGIN_S:g} s "
                    f"before the end): soak at least {_shortest():g} minutes, or give {flag} S "
                    "(0: never)")
        elif value == 0:
            continue
        elif value < WARMUP_S:
            raise ConfigError(f"{flag} {value:g}: must be at least {WARMUP_S:g} s into the soak "
                              "(its warm-up), or 0 for never")
        elif value > soak_s - END_MARGIN_S:
            raise ConfigError(f"{flag} {value:g}: must be at most {soak_s - END_MARGIN_S:g} s "
                              f"into a {soak_s:g} s soak ({END_MARGIN_S:g} s to take it before "
                              "the end), or 0 for never")
        out[name] = float(value)
    ordered = sorted(out.items(), key=lambda kv: kv[1])
    for (a, ta), (b, tb) in itertools.pairwise(ordered):
        if tb - ta < MIN_SPACING_S:
            raise ConfigError(f"--kill-{a} {ta:g} and --kill-{b} {tb:g}: kill the services at "
                              f"least {MIN_SPACING_S:g} s apart (one death at a time)")
    return out


def _shortest() -> float:
    """Minutes of the shortest soak whose default service kills all fit."""
    need = max(WARMUP_S / min(DEFAULT_FRACTION.values()),
               END_MARGIN_S / (1.0 - max(DEFAULT_FRACTION.values())))
    return round(need / 60.0 + 0.005, 2)


def plan_kills(soak_s: float, kill_every: float, services: Mapping[str, float]) -> list[Kill]:
    """Every kill of a soak in time order: a robot every ``kill_every`` s after the warm-up
    (0: none) up to :data:`END_MARGIN_S` before the end, and each of ``services`` at its
    time (:func:`service_times`)."""
    kills = [Kill(name, t) for name, t in services.items()]
    if kill_every > 0:
        k = 1
        while WARMUP_S + k * kill_every <= soak_s - END_MARGIN_S:
            kills.append(Kill("robot", round(WARMUP_S + k * kill_every, 3)))
            k += 1
    return sorted(kills, key=lambda kill: kill.planned_s)


def pick_robot(rng: random.Random, robots: list[int], done: list[Kill]) -> int:
    """A robot to kill: one of those killed least so far (so that no robot uses up the
    launcher's restarts, ``MAX_RESTARTS`` each, before every robot was killed as often)."""
    counts = {r: 0 for r in robots}
    for k in done:
        if k.robot in counts:
            counts[k.robot] += 1
    least = min(counts.values())
    return rng.choice(sorted(r for r, c in counts.items() if c == least))


class Recovery:
    """Tells from a run's logs and the launcher's output whether a kill was taken.

    Parameters
    ----------
    logs : Path
        The run's ``logs`` directory.
    """

    def __init__(self, logs: Path) -> None:
        self.logs = logs

    def _count(self, log: str, texts: tuple[str, ...]) -> int:
        try:
            content = (self.logs / log).read_text(errors="replace")
        except OSError:
            return 0
        return sum(content.count(t) for t in texts)

    def back(self, kill: Kill, earlier: list[Kill]) -> bool:
        """``kill``'s process is back in the fleet: its log has one more "back" line than
        the kills of the same process before it (the router's: one more than at its start).
        """
        same = sum(1 for k in earlier if k.name == kill.name and k.at_s is not None)
        if kill.what == "robot":
            text = f"emulator: robot {kill.robot} restarted: resumes"
            return self._count("emulator.log", (text,)) >= same + 1
        log, texts = _BACK[kill.what]
        return self._count(log, texts) >= same + 1 + (kill.what == "router")

    @staticmethod
    def restart_line(kill: Kill, line: str) -> bool:
        """``line`` of the launcher's output says it restarts ``kill``'s process."""
        who = kill.name if kill.what == "robot" else f"the {kill.name}"
        return line.startswith(f"nhfleet run: {who} exited with code") and \
            "restarting it" in line
