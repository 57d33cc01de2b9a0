"""The one table of nhfleet's sub-commands, fleet processes among them.

The CLI builds its parser from :data:`COMMANDS`; the launcher starts each fleet process as
``python -m <module>`` and the compose generator writes one service per process, both
from :data:`FLEET`. A command's module exposes ``add_arguments(parser)`` and
``run(args) -> int`` (the attribute names are in the table) and is imported only when
that command runs, so ``nhfleet --help`` and every other command stay fast.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Command", "COMMANDS", "FLEET", "command", "parse_robots"]


@dataclass(frozen=True)
class Command:
    """One sub-command.

    Attributes
    ----------
    name : str
        ``nhfleet <name>``.
    module : str
        The module that implements it (``python -m <module>`` for a fleet process).
    help : str
        One line for ``nhfleet --help``.
    role : str or None
        For a fleet process, its role (``router``, ``emulator``, ``recorder``, ``agent``).
    add, run : str
        Names of the module's ``add_arguments(parser)`` and ``run(args)`` functions.
    """

    name: str
    module: str
    help: str
    role: str | None = None
    add: str = "add_arguments"
    run: str = "run"

    def load(self) -> tuple[Callable[[argparse.ArgumentParser], None],
                            Callable[[argparse.Namespace], int]]:
        """Import the module; return its ``(add_arguments, run)``."""
        mod = importlib.import_module(self.module)
        return getattr(mod, self.add), getattr(mod, self.run)


#: The fleet's processes, in the order the launcher starts them (agents: one per robot).
FLEET: dict[str, Command] = {c.role: c for c in (  # type: ignore[misc]
    Command("router", "nhfleet.net.router", "the fleet's Zenoh router", role="router"),
    Command("emulator", "nhfleet.net.emulator", "the network emulator and lockstep clock",
            role="emulator"),
    Command("recorder", "nhfleet.recorder", "record a networked run into a run directory",
            role="recorder"),
    Command("agent", "nhfleet.agents.process", "one robot agent", role="agent"),
    Command("bridge", "nhfleet.bridge.process",
            "the MAVLink bridge of one robot to its ArduPilot Rover or PX4 vehicle",
            role="bridge"),
)}

#: Every sub-command of ``nhfleet``.
COMMANDS: tuple[Command, ...] = (
    Command("run", "nhfleet.launcher",
            "run a networked fleet: router, emulator, recorder, N agents"),
    Command("reference", "nhfleet.reference", "centralized reference solution of a scenario"),
    Command("report", "nhfleet.report", "figures and report.md of a run directory",
            add="add_report_arguments", run="report_main"),
    Command("check", "nhfleet.check", "validate a scenario and print its theorem check"),
    Command("paper", "nhfleet.report", "reproduce the paper's Figs. 3-7 and 9-13",
            add="add_paper_arguments", run="paper_main"),
    Command("compare", "nhfleet.report", "overlay the z profiles of several runs",
            add="add_compare_arguments", run="compare_main"),
    Command("bench", "nhfleet.bench", "benchmarks: reference solver, agents, fleets"),
    Command("scenario", "nhfleet.generate",
            "write a scenario: N robots, a graph that meets the law's assumptions"),
    Command("compose", "nhfleet.compose",
            "write a docker-compose file: one container per fleet process"),
    Command("secure", "nhfleet.secure",
            "write certificates, credentials and access rules for a fleet"),
    Command("soak", "nhfleet.soak",
            "a long realtime run under loss, link flaps and killed robots, with a report"),
    Command("recover", "nhfleet.recover",
            "rebuild trajectory.npz and summary.json of a crashed run from its recording"),
    Command("animate", "nhfleet.animate",
            "animate a run: robots, wheels, trails, links, clock (GIF or MP4)"),
    Command("export", "nhfleet.foxglove.export",
            "export a run for Foxglove: MCAP with well-known schemas, and a layout"),
    *FLEET.values(),
)


def command(name: str) -> Command:
    """The command called ``name``."""
    for c in COMMANDS:
        if c.name == name:
            return c
    raise KeyError(name)


def parse_robots(text: str, n: int) -> list[int]:
    """Robot numbers from ``"1-3,7"`` style text, each checked against 1..N.

    What ``nhfleet run --robots`` and ``nhfleet compose --robots`` take: the agents of one
    part of a split fleet.
    """
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--robots {text!r}: use numbers and ranges like 1-3,7") from None
        if not 1 <= first <= last <= n:
            raise ValueError(f"--robots {text!r}: robots are numbered 1..{n}")
        out.extend(range(first, last + 1))
    return sorted(set(out))
