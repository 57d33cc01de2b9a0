"""The key space and wire format of a networked fleet: the public contract.

Every process of a fleet (agents, network emulator, recorder, launcher, and any outside
tool) talks through the keys below, under one key prefix per fleet, so that two fleets
share one router without crosstalk. Robots are numbered 1..N, as in the paper.

=====================================  =============  ===============================
key                                    put by         payload ``kind``
=====================================  =============  ===============================
``<prefix>/robot/<i>/state``           agent i        ``init`` then ``state``
``<prefix>/robot/<i>/inbox/<j>``       emulator       ``delivery`` (what i hears of j)
``<prefix>/robot/<i>/clock``           emulator       ``start``, ``go``, ``grant``, ``stop``
``<prefix>/robot/<i>/status``          agent i        ``status``
``<prefix>/emulator/stats``            emulator       ``netstats``
``<prefix>/emulator/status``           emulator       ``status``
``<prefix>/recorder/status``           recorder       ``status``
``<prefix>/control/stop``              launcher/user  ``stop``
=====================================  =============  ===============================

Liveliness tokens (not payloads): ``<prefix>/robot/<i>/alive``, ``<prefix>/emulator/alive``,
``<prefix>/recorder/alive``.

Every payload is a msgpack map with string keys, ``v`` (:data:`WIRE_VERSION`) and
``kind``; floats are IEEE doubles, vectors are arrays of floats. See ``docs/wire.md``.
:func:`decode` never raises: a malformed or foreign payload gives a
:class:`WireError` that the caller counts and drops.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import msgpack

__all__ = [
    "WIRE_VERSION",
    "DEFAULT_PREFIX_ROOT",
    "WireError",
    "Keys",
    "encode",
    "decode",
    "decode_state",
    "decode_kind",
    "validate_prefix",
    "parse_robot_key",
]

#: Version of the payload schema (the ``v`` field of every message).
WIRE_VERSION = 1
#: First chunk of the default prefix: ``nhfleet/<scenario name>``.
DEFAULT_PREFIX_ROOT = "nhfleet"

_PREFIX_RE = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")

#: Fields each kind must carry, with their expected type: "int", "float", "str", "bool",
#: a vector length (``5`` means a list of 5 numbers), or "map".
_REQUIRED: dict[str, dict[str, Any]] = {
    "init": {"robot": "int", "seq": "int", "t": "float", "z": 5, "q": 5},
    "state": {"robot": "int", "seq": "int", "t": "float", "z": 5, "q": 5, "zdot": 5, "u": 3,
              "nu": 3},
    "delivery": {"robot": "int", "to": "int", "seq": "int", "t": "float", "td": "float",
                 "z": 5, "zdot": 5, "hist": "bool"},
    "start": {"robot": "int", "clock": "str"},
    "go": {"robot": "int", "clock": "str", "t0_wall": "float", "time_scale": "float"},
    "grant": {"robot": "int", "t": "float", "expect": "map"},
    "stop": {},
    "status": {"state": "str"},
    "netstats": {"final": "bool"},
}

#: Fields that are optional but, when present, must have this type (same notation). A
#: consumer reads them without a second check, so a ``saturated = "no"`` or a NaN ``tw``
#: must be refused here rather than be recorded as ``True`` or poison a statistic.
_OPTIONAL: dict[str, dict[str, Any]] = {
    "init": {"tw": "float"},
    "state": {"margins": 2, "saturated": "bool", "chart": "int", "last": "bool",
              "tw": "float"},
    "delivery": {"q": 5, "tw": "float"},
    "go": {"steps": "int", "period": "float"},
    "stop": {"reason": "str"},
    "status": {"t": "float", "detail": "str"},
    "netstats": {"totals": "map", "links": "list"},
}

#: A robot number in a key: a canonical positive decimal integer (no sign, no leading
#: zero, no ``_``), so that one robot has exactly one spelling of each of its keys.
_ROBOT_RE = re.compile(r"[1-9][0-9]*")


class WireError(ValueError):
    """A payload that is not a valid message of this schema."""


def validate_prefix(prefix: str) -> str:
    """Return ``prefix`` if it is a usable key prefix (no wildcards, no empty chunks)."""
    if not isinstance(prefix, str) or not _PREFIX_RE.match(prefix):
        raise ValueError(
            f"key prefix {prefix!r} must be chunks of letters, digits, '_', '-', '.' "
            "separated by '/', without wildcards or a trailing '/'"
        )
    return prefix


@dataclass(frozen=True)
class Keys:
    """The key expressions of one fleet under ``prefix``."""

    prefix: str

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def state(self, i: int) -> str:
        """Robot ``i``'s published state."""
        return f"{self.prefix}/robot/{int(i)}/state"

    def inbox(self, i: int, j: int) -> str:
        """What the emulator delivers to robot ``i`` of robot ``j``'s state."""
        return f"{self.prefix}/robot/{int(i)}/inbox/{int(j)}"

    def inbox_all(self, i: int) -> str:
        """Every inbox of robot ``i``."""
        return f"{self.prefix}/robot/{int(i)}/inbox/*"

    def clock(self, i: int) -> str:
        """Clock and control messages to robot ``i``."""
        return f"{self.prefix}/robot/{int(i)}/clock"

    def status(self, i: int) -> str:
        """Robot ``i``'s status reports."""
        return f"{self.prefix}/robot/{int(i)}/status"

    def alive(self, i: int) -> str:
        """Robot ``i``'s liveliness token."""
        return f"{self.prefix}/robot/{int(i)}/alive"

    @property
    def all_states(self) -> str:
        return f"{self.prefix}/robot/*/state"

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


def encode(kind: str, **fields: Any) -> bytes:
    """Pack a message of ``kind`` (adds ``v`` and ``kind``); floats stay doubles."""
    return msgpack.packb({"v": WIRE_VERSION, "kind": kind, **fields}, use_bin_type=True)


def _is_real(value: Any) -> bool:
    """A finite int or float (``bool`` is not a number here)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a double
        return False


def _field_ok(want: Any, value: Any) -> bool:
    """Whether ``value`` has the type ``want`` of :data:`_REQUIRED` / :data:`_OPTIONAL`."""
    if want == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if want == "float":
        return _is_real(value)
    if want == "str":
        return isinstance(value, str)
    if want == "bool":
        return isinstance(value, bool)
    if want == "map":
        return isinstance(value, dict)
    if want == "list":
        return isinstance(value, list | tuple)
    # a vector: exactly ``want`` finite numbers (a NaN or inf state would propagate into
    # every neighbour's law and into the recording without any trace of where it came from)
    return isinstance(value, list | tuple) and len(value) == want and all(
        _is_real(x) for x in value)


def _check(kind: str, msg: dict[str, Any]) -> None:
    for name, want in _REQUIRED[kind].items():
        if name not in msg:
            raise WireError(f"{kind} message without field {name!r}")
        if not _field_ok(want, msg[name]):
            raise WireError(f"{kind} message field {name!r} is malformed: {msg[name]!r:.80}")
    for name, want in _OPTIONAL.get(kind, {}).items():
        if name in msg and not _field_ok(want, msg[name]):
            raise WireError(f"{kind} message field {name!r} is malformed: {msg[name]!r:.80}")


def decode(payload: bytes | bytearray | memoryview, kinds: tuple[str, ...] | None = None
           ) -> dict[str, Any] | WireError:
    """Unpack and check a payload; return the map, or the :class:`WireError` (never raise).

    Parameters
    ----------
    payload : bytes
        The raw Zenoh payload.
    kinds : tuple of str, optional
        Kinds the caller accepts; anything else is a foreign message.
    """
    try:
        return _decode(payload, kinds)
    except Exception as exc:  # a bug in a check must not take a process down either
        return WireError(f"undecodable payload: {type(exc).__name__}: {exc!s:.80}")


def _decode(payload: bytes | bytearray | memoryview, kinds: tuple[str, ...] | None
            ) -> dict[str, Any] | WireError:
    try:
        msg = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except Exception as exc:  # any decoding failure is a malformed payload
        return WireError(f"not msgpack: {type(exc).__name__}")
    if not isinstance(msg, dict):
        return WireError(f"not a msgpack map but {type(msg).__name__}")
    v = msg.get("v")
    # type() rather than ==: True == 1 and 1.0 == 1, but neither is schema version 1
    if type(v) is not int or v != WIRE_VERSION:
        return WireError(f"foreign schema version v={v!r:.40} (expected {WIRE_VERSION})")
    kind = msg.get("kind")
    # isinstance first: a list or map kind is unhashable and would raise in the lookup
    if not isinstance(kind, str) or kind not in _REQUIRED:
        return WireError(f"unknown kind {kind!r:.40}")
    if kinds is not None and kind not in kinds:
        return WireError(f"unexpected kind {kind!r} here (expected one of {kinds})")
    try:
        _check(kind, msg)
    except WireError as exc:
        return exc
    return msg


def decode_kind(payload: bytes, kind: str) -> dict[str, Any] | WireError:
    """:func:`decode` accepting one kind only."""
    return decode(payload, (kind,))


def decode_state(
    payload: bytes | bytearray | memoryview, robot: int, n: int
) -> dict[str, Any] | WireError:
    """Decode an ``init`` or ``state`` put on ``<prefix>/robot/<robot>/state`` (never raise).

    Besides the checks of :func:`decode` (which already refuses a non-finite vector), the
    ``robot`` field must equal the key's robot, and that robot must be one of 1..``n``.
    """
    msg = decode(payload, ("init", "state"))
    if isinstance(msg, WireError):
        return msg
    if msg["robot"] != robot or not 1 <= robot <= n:
        return WireError(f"robot field {msg['robot']} does not match the key "
                         f"(robot {robot} of 1..{n})")
    return msg
