"""The key space of a fleet: every key expression under one prefix, and their parsing.

Part of the wire contract (:mod:`nhfleet.net.wire` re-exports it): the table of keys, who
puts each and what, is in that module's docstring and in ``docs/wire.md``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from nhfleet.net.config.runtime import validate_prefix

__all__ = ["Keys", "parse_robot_key"]

_ROBOT_RE = re.compile(r"[1-9][0-9]*")
@dataclass(frozen=True)
class Keys:
    """The key expressions of one fleet under ``prefix``."""

    prefix: str

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def state(self, i: int) -> str:
        """Robot ``i``'s published state."""
        return f"{self.prefix}/robot/{int(i)}/state"

    def inbox(self, i: int) -> str:
        """Robot ``i``'s bundles: what the emulator delivers to it, one per period."""
        return f"{self.prefix}/robot/{int(i)}/inbox"

    def clock(self, i: int) -> str:
        """Clock and control messages to robot ``i``."""
        return f"{self.prefix}/robot/{int(i)}/clock"

    def status(self, i: int) -> str:
        """Robot ``i``'s status reports."""
        return f"{self.prefix}/robot/{int(i)}/status"

    def alive(self, i: int) -> str:
        """Robot ``i``'s liveliness token."""
        return f"{self.prefix}/robot/{int(i)}/alive"

    def bridge_status(self, i: int) -> str:
        """Robot ``i``'s MAVLink bridge's status and statistics."""
        return f"{self.prefix}/robot/{int(i)}/bridge/status"

    def bridge_pose(self, i: int) -> str:
        """Robot ``i``'s vehicle's measured pose (bridge ``--feedback``)."""
        return f"{self.prefix}/robot/{int(i)}/bridge/pose"

    def bridge_alive(self, i: int) -> str:
        """Robot ``i``'s bridge's liveliness token."""
        return f"{self.prefix}/robot/{int(i)}/bridge/alive"

    @property
    def all_bridges(self) -> str:
        """Every bridge's status and pose."""
        return f"{self.prefix}/robot/*/bridge/*"

    @property
    def control_estop(self) -> str:
        """The fleet-wide emergency stop (:class:`Estop`)."""
        return f"{self.prefix}/control/estop"

    @property
    def all_states(self) -> str:
        return f"{self.prefix}/robot/*/state"

    @property
    def all_clocks(self) -> str:
        """Every robot's clock key: the emulator answers a query on ``robot/<i>/clock`` with
        robot i's ``go`` once given (a bridge or tool joining a running fleet)."""
        return f"{self.prefix}/robot/*/clock"

    @property
    def all_status(self) -> str:
        return f"{self.prefix}/robot/*/status"

    @property
    def all_robot_alive(self) -> str:
        return f"{self.prefix}/robot/*/alive"

    @property
    def emulator_stats(self) -> str:
        return f"{self.prefix}/emulator/stats"

    @property
    def emulator_status(self) -> str:
        return f"{self.prefix}/emulator/status"

    @property
    def emulator_alive(self) -> str:
        return f"{self.prefix}/emulator/alive"

    def emulator_states(self, robot: int | str = "*") -> str:
        """The emulator's queryable of the robots' recent state payloads (realtime): a
        restarted recorder asks ``emulator/states/*``, one reply per payload, on
        ``emulator/states/<i>``."""
        return f"{self.prefix}/emulator/states/{robot}"

    @property
    def emulator_record(self) -> str:
        """Lockstep: the state payloads the emulator heard, relayed to the recorder in one
        ``record`` message for many (the recorder hears no robot's state key then)."""
        return f"{self.prefix}/emulator/record"

    @property
    def recorder_status(self) -> str:
        return f"{self.prefix}/recorder/status"

    @property
    def recorder_alive(self) -> str:
        return f"{self.prefix}/recorder/alive"

    @property
    def control_stop(self) -> str:
        return f"{self.prefix}/control/stop"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"


def _robot_number(text: str) -> int | None:
    """``int(text)`` if ``text`` is a canonical positive decimal integer, else None."""
    # int() alone would take "01", "+1", "1_0", " 1" and non-ASCII digits
    return int(text) if _ROBOT_RE.fullmatch(text) else None


def parse_robot_key(prefix: str, key: str) -> tuple[int, str, int | None] | None:
    """Split ``<prefix>/robot/<i>/<what>[/<j>]`` into ``(i, what, j)``; None if not one.

    ``i`` and ``j`` must be canonical positive decimal integers (``1``, ``12``; not
    ``01``, ``+1``, ``1_0``) and ``what`` a non-empty chunk.
    """
    head = f"{prefix}/robot/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) not in (2, 3) or not parts[1]:
        return None
    i = _robot_number(parts[0])
    if i is None:
        return None
    if len(parts) == 2:
        return i, parts[1], None
    j = _robot_number(parts[2])
    return None if j is None else (i, parts[1], j)
