"""The ``[faults]`` table: what the fleet does when a robot process is lost.

Layout (every field optional)::

    [faults]
    on_robot_lost = "hold"   # "hold": neighbours keep its last value (held past the hold's
                             #   horizon, listed as stale), as a broken link would;
                             # "drop": its links are removed, a switching topology: each
                             #   receiver's in-degree d_i and neighbour sum S_i run over the
                             #   links that remain, from the next period on;
                             # "wait" (lockstep only): no loss is declared; the clock waits
                             #   while `nhfleet run --restart` brings the robot back from its
                             #   checkpoint (written at every round), and the run equals the
                             #   undisturbed one bit for bit; gone past lost_timeout_s, the
                             #   run stops in order (it can no longer be exact)
    lost_timeout_s = 2.0     # how long the emulator waits for a robot whose liveliness token
                             # went away (a crash, or a hang past the 2 s link lease) before
                             # it declares it lost; in lockstep the clock waits that long,
                             # then goes on without it (never a silent hang)

A robot is lost when its process's liveliness token disappears before its last sample; the
run goes on, and ``summary.json`` -> ``network.lost_robots`` names each lost robot with the
simulated time of its last sample and the wall time it was declared lost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from nhfleet.net.config.fields import Table
from nhfleet.net.config.scenario import Scenario

__all__ = ["POLICIES", "FAULT_KEYS", "CHECKPOINT_DIR", "FaultsConfig", "load_faults"]

#: What neighbours do when a robot is lost.
POLICIES: tuple[str, ...] = ("hold", "drop", "wait")
#: The folder of the run directory where lockstep agents checkpoint under "wait".
CHECKPOINT_DIR = "checkpoints"
#: The fields of ``[faults]``.
FAULT_KEYS = {"on_robot_lost", "lost_timeout_s"}


@dataclass(frozen=True)
class FaultsConfig:
    """How the fleet goes on without a lost robot (see the module docstring)."""

    on_robot_lost: str = "hold"
    lost_timeout_s: float = 2.0

    def to_json(self) -> dict[str, Any]:
        return {"on_robot_lost": self.on_robot_lost, "lost_timeout_s": self.lost_timeout_s}


def load_faults(scenario: Scenario) -> FaultsConfig:
    """Validate the scenario's ``[faults]`` table (absent: the defaults)."""
    t = Table.of(scenario.source or scenario.name, scenario.raw, "faults")
    t.refuse_unknown(FAULT_KEYS)
    return FaultsConfig(
        on_robot_lost=t.string("on_robot_lost", "hold", choices=POLICIES),
        lost_timeout_s=t.number("lost_timeout_s", 2.0, positive=True),
    )
