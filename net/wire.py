"""The key space and wire format of a networked fleet: the public contract.

Every process of a fleet (agents, network emulator, recorder, launcher, and any outside
tool) talks through the keys below, under one key prefix per fleet, so that two fleets
share one router without crosstalk. Robots are numbered 1..N, as in the paper.

=====================================  =============  ===============================
key                                    put by         payload ``kind``
=====================================  =============  ===============================
``<prefix>/robot/<i>/state``           agent i        ``init``, ``state`` (realtime),
                                                      ``states`` (lockstep: a round)
``<prefix>/robot/<i>/inbox``           emulator       ``bundle`` (what i hears, one per
                                                      period: the period's clock)
``<prefix>/robot/<i>/clock``           emulator       ``start``, ``go``, ``lost``,
                                                      ``resume``, ``stop``
``<prefix>/robot/<i>/status``          agent i        ``status``
``<prefix>/emulator/stats``            emulator       ``netstats``
``<prefix>/emulator/status``           emulator       ``status``
``<prefix>/recorder/status``           recorder       ``status``
``<prefix>/control/stop``              launcher/user  ``stop``
``<prefix>/control/estop``             operator       ``estop`` (latched until cleared)
``<prefix>/robot/<i>/bridge/status``   bridge i       ``status`` (MAVLink bridge)
``<prefix>/robot/<i>/bridge/pose``     bridge i       ``pose`` (the vehicle's measured pose)
=====================================  =============  ===============================

Liveliness tokens (not payloads): ``<prefix>/robot/<i>/alive``, ``<prefix>/emulator/alive``,
``<prefix>/recorder/alive``.

Every payload is a msgpack map with string keys, ``v`` (:data:`WIRE_VERSION`) and
``kind``; floats are IEEE doubles, vectors are arrays of floats. See ``docs/wire.md``.
Schema v2 (issue 16) carries one message per robot per period each way: the emulator
hands each receiver one ``bundle`` of every delivery due by the period's start, which is
also its clock (realtime: sent :data:`BUNDLE_MARGIN_S` before the period's wall time;
lockstep: the grant), and a lockstep agent answers a grant with one ``states`` batch of
the periods it integrated. A v1 payload is refused with a message saying so.
:func:`decode` never raises: a malformed or foreign payload gives a
:class:`WireError` that the caller counts and drops.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np
from nhfleet.agents.errors import WireError
from nhfleet.agents.held import DELIVERY_ROW
from nhfleet.net.config.runtime import DEFAULT_PREFIX_ROOT, validate_prefix
from nhfleet.net.keys import Keys, parse_robot_key
from nhfleet.net.messages import (
    BUNDLE_MARGIN_S,
    BUNDLE_WAIT_PERIODS,
    ITEMS,
    MESSAGES,
    WIRE_VERSION,
    Bundle,
    Delivery,
    DeliveryPacker,
    Estop,
    Go,
    Init,
    Lost,
    Message,
    NetStats,
    Pose,
    Record,
    Resume,
    Start,
    State,
    States,
    Status,
    Stop,
    decode,
    decode_typed,
    typed_kind,
    typed_message,
)

__all__ = [
    "WIRE_VERSION",
    "DEFAULT_PREFIX_ROOT",
    "WireError",
    "Keys",
    "Message",
    "Init",
    "State",
    "Delivery",
    "DeliveryPacker",
    "Bundle",
    "States",
    "Record",
    "BUNDLE_MARGIN_S",
    "BUNDLE_WAIT_PERIODS",
    "Start",
    "Go",
    "Stop",
    "Lost",
    "Resume",
    "Status",
    "NetStats",
    "Pose",
    "Estop",
    "MESSAGES",
    "ITEMS",
    "encode",
    "decode",
    "parse",
    "decode_state",
    "parse_state",
    "parse_samples",
    "parse_bundle",
    "decode_bundle",
    "read_bundle",
    "bundle_rows",
    "BUNDLE_ROW",
    "pack_samples",
    "state_rows",
    "STATE_ROW",
    "STATE_COLUMNS",
    "ROUNDS_COMPILED",
    "pack_deliveries",
    "parse_record",
    "decode_kind",
    "validate_prefix",
    "parse_robot_key",
    "schema_markdown",
]


def encode(kind: str, **fields: Any) -> bytes:
    """Pack a map of ``kind`` (adds ``v`` and ``kind``) as it is; floats stay doubles.

    For tests and foreign tools that write raw maps; processes send typed messages
    (:meth:`Message.to_wire`).
    """
    return msgpack.packb({"v": WIRE_VERSION, "kind": kind, **fields}, use_bin_type=True)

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


def parse(payload: bytes | bytearray | memoryview, kinds: tuple[str, ...] | None = None
          ) -> Message | WireError:
    """:func:`decode` into the typed :class:`Message` of its kind (never raises)."""
    msg = decode(payload, kinds)
    if isinstance(msg, WireError):
        return msg
    try:
        return MESSAGES[msg["kind"]].from_map(msg)
    except Exception as exc:  # pragma: no cover - decode checked every field
        return WireError(f"unbuildable {msg['kind']}: {type(exc).__name__}: {exc!s:.80}")


def parse_state(payload: bytes | bytearray | memoryview, robot: int, n: int
                ) -> Init | State | WireError:
    """:func:`decode_state` into an :class:`Init` or a :class:`State` (never raises)."""
    msg = decode_state(payload, robot, n)
    if isinstance(msg, WireError):
        return msg
    return (Init if msg["kind"] == "init" else State).from_map(msg)


_SAMPLE_KINDS = ("init", "state", "states")


def parse_samples(payload: bytes | bytearray | memoryview, robot: int, n: int, *,
                  structs: bool = False) -> list[Init | State] | WireError:
    """What robot ``robot`` put on its state key: an ``init``, a ``state`` or the samples
    of a ``states`` batch, as typed messages in order (never raises).

    Every sample's ``robot`` must equal the key's robot (one of 1..``n``), and a batch's
    ``seq`` must be consecutive.

    ``structs``: a batch's samples as the structures of the one-pass check where it took
    them (:func:`decode_typed`: the attributes of :class:`State`, an absent optional field
    ``msgspec.UNSET`` instead of None), not made :class:`State` each: for a reader of a
    lockstep round's 25 samples from every robot (the emulator, the recorder), making them
    was a third of the recorder's filing.
    """
    typed = decode_typed(payload, _SAMPLE_KINDS)
    if typed is not None:  # unpacked and checked in one pass (most payloads)
        kind = typed_kind(typed)
        if kind == "states":
            return _batch(robot, n, typed.robot, list(typed.s) if structs else
                          [typed_message(State, item) for item in typed.s])
        return _batch(robot, n, typed.robot,
                      [typed_message(Init if kind == "init" else State, typed)])
    msg = decode(payload, _SAMPLE_KINDS)
    if isinstance(msg, WireError):
        return msg
    if msg["kind"] == "init":
        return _batch(robot, n, msg["robot"], [Init.from_map(msg)])
    if msg["kind"] == "state":
        return _batch(robot, n, msg["robot"], [State.from_map(msg)])
    return _batch(robot, n, msg["robot"], [State.from_map(item) for item in msg["s"]])


def _batch(robot: int, n: int, of: int, out: list[Init | State]
           ) -> list[Init | State] | WireError:
    """``out`` if the payload's ``robot`` (``of``) and every sample's are the key's robot
    (one of 1..``n``) and their ``seq`` consecutive."""
    if of != robot or not 1 <= robot <= n:
        return WireError(f"robot field {of} does not match the key "
                         f"(robot {robot} of 1..{n})")
    for n_, st in enumerate(out):
        if st.robot != robot:
            return WireError(f"states element s[{n_}] of robot {st.robot} on robot "
                             f"{robot}'s key")
        if n_ and st.seq != out[n_ - 1].seq + 1:
            return WireError(f"states elements not consecutive: seq {out[n_ - 1].seq} "
                             f"then {st.seq}")
    return out


def parse_record(payload: bytes | bytearray | memoryview, n: int
                 ) -> list[tuple[int, bytes]] | WireError:
    """A ``record`` (lockstep, from the emulator): ``(robot, payload)`` pairs in the order
    heard, each robot one of 1..``n`` and each payload bytes, unchecked (the recorder
    checks each as heard on that robot's state key); never raises."""
    msg = decode(payload, ("record",))
    if isinstance(msg, WireError):
        return msg
    robots, payloads = msg["robots"], msg["p"]
    if len(robots) != len(payloads):
        return WireError(f"record with {len(robots)} robots for {len(payloads)} payloads")
    for robot, item in zip(robots, payloads, strict=True):
        if not 1 <= robot <= n or not isinstance(item, bytes):
            return WireError(f"record element of robot {robot!r:.20} (1..{n}) is not a "
                             "payload (msgpack bin)")
    return list(zip(robots, payloads, strict=True))


def decode_bundle(payload: bytes | bytearray | memoryview, robot: int
                  ) -> dict[str, Any] | WireError:
    """A ``bundle`` for robot ``robot`` as its checked map, each delivery a map of the
    fields of ``delivery`` (never raises), by the field-by-field check (an agent reads its
    bundles with :func:`read_bundle`, which tries the typed path first)."""
    msg = decode(payload, ("bundle",))
    if isinstance(msg, WireError):
        return msg
    if msg["robot"] != robot:
        return WireError(f"bundle for robot {msg['robot']} on robot {robot}'s inbox")
    return msg


def read_bundle(payload: bytes | bytearray | memoryview, robot: int
                ) -> tuple[float, bool, Sequence[Delivery]] | WireError:
    """What an agent takes of a ``bundle`` for robot ``robot``: its ``t``, its ``tick`` and
    its deliveries, typed (never raises). A bundle comes every period (a round's carries
    every in-neighbour's samples of the round): it is unpacked and checked in one pass
    where that path accepts it (:func:`decode_typed`), and its deliveries are then the
    structures of that pass, with the attributes of :class:`Delivery` (an absent optional
    field ``msgspec.UNSET``; making each a :class:`Delivery` cost as much as the decoding:
    ~290 us of a Case 2 round's 550); where the check decides, :class:`Delivery` instances."""
    typed = decode_typed(payload, ("bundle",))
    if typed is not None:
        if typed.robot != robot:
            return WireError(f"bundle for robot {typed.robot} on robot {robot}'s inbox")
        return typed.t, typed.tick, typed.d
    msg = decode_bundle(payload, robot)
    if isinstance(msg, WireError):
        return msg
    return msg["t"], msg["tick"], [Delivery.from_map(item) for item in msg["d"]]


try:  # compiled (net/_rounds.c); without it every message goes the general way
    from nhfleet.net import _rounds
except ImportError:  # pragma: no cover - a build without a C compiler
    _rounds = None

#: Whether the compiled readers and packers of rounds (net/_rounds.c) are built.
ROUNDS_COMPILED = _rounds is not None

#: The columns of a row of :func:`bundle_rows`: the index of the delivery's sender among
#: the given senders (-1: another), ``td``, ``t``, ``seq``, ``z`` (5), ``zdot`` (5).
BUNDLE_ROW = DELIVERY_ROW


def bundle_rows(payload: bytes | bytearray | memoryview, robot: int, senders: Sequence[int]
                ) -> tuple[float, bool, np.ndarray, int] | None:
    """A lockstep grant's deliveries as one block of floats, without an object per delivery:
    ``(t, tick, rows, unknown)``, ``rows`` of :data:`BUNDLE_ROW` columns in the bundle's
    order and ``unknown`` the count of them whose sender is not in ``senders``.

    Only for the canonical layout, the emulator's (:meth:`Bundle.spliced` of
    :class:`DeliveryPacker` items): the fields in the packer's order, every float a finite
    float64, every vector of 5. None for any other payload, valid or not: the caller then
    reads it the general way (:func:`read_bundle`), which accepts what the schema allows
    and says what is wrong with the rest; whatever this takes, that way takes with the same
    values (``tests/test_round_blocks.py``). Never raises for a payload; None without the
    compiled reader.
    """
    if _rounds is None:
        return None
    got = _rounds.rows(payload, robot, WIRE_VERSION, senders)
    if got is None:
        return None
    t, tick, blob, unknown = got
    return t, tick, np.frombuffer(blob, dtype=np.float64).reshape(-1, BUNDLE_ROW), unknown


def pack_samples(robot: int, k0: int, h: float, last_k: int, wire: np.ndarray,
                 chart: np.ndarray, stale: np.ndarray, senders: Sequence[int], tw: float
                 ) -> bytes | None:
    """The maps of a round's samples ``k0, k0 + 1, ...`` (an element of ``states``' ``s``
    each), packed from their floats without an object per value: those the agent builds
    (``Reporting._map_of``: ``t = k h``, not saturated, ``last`` for ``k = last_k``, the
    stale senders of each row's flags, one ``tw``), byte for byte as
    :func:`nhfleet.net.schema_typed.pack` packs them (``tests/test_round_blocks.py``); for
    :meth:`States.spliced`. ``wire``: rows of the 25 floats of a sample in the wire's order
    (every one finite), ``chart`` one per row, ``stale`` a 0/1 per sender per row (float64,
    C order). None without the compiled packer."""
    if _rounds is None:
        return None
    return _rounds.samples(robot, k0, h, last_k, wire, chart, stale, senders, tw)


#: The columns of a row of :func:`state_rows`, a sample's fields in the wire's order
#: (``stale`` left out; ``saturated``, ``chart`` and ``last`` as 0.0 or 1.0): name -> slice.
STATE_COLUMNS = {"seq": slice(0, 1), "t": slice(1, 2), "z": slice(2, 7), "q": slice(7, 12),
                 "zdot": slice(12, 17), "u": slice(17, 20), "nu": slice(20, 23),
                 "margins": slice(23, 25), "margins_min": slice(25, 27),
                 "saturated": slice(27, 28), "chart": slice(28, 29), "last": slice(29, 30),
                 "tw": slice(30, 31)}
STATE_ROW = 31


def state_rows(payload: bytes | bytearray | memoryview, robot: int) -> bytes | None:
    """A lockstep round's ``states`` of ``robot`` as one block of floats, without an object
    per sample: float64 rows of :data:`STATE_ROW` columns (:data:`STATE_COLUMNS`, C order),
    in the batch's order (the emulator's deliveries and the recorder's filing).

    Only for the canonical layout, the agent's (:func:`pack_samples`, and msgspec's bytes
    of the maps it builds otherwise): the fields in that order, every float a finite
    float64. Within it, what :func:`parse_samples` checks: the version, the kind, every
    sample's robot the key's, ``seq`` consecutive. None for any other payload, valid or
    not: the caller reads it the general way, which says what is wrong; whatever this
    takes, that way takes with the same values (``tests/test_emulator_blocks.py``). Never
    raises for a payload; None without the compiled reader.
    """
    if _rounds is None:
        return None
    return _rounds.state_rows(payload, robot, WIRE_VERSION)


def pack_deliveries(rows: bytes, start: int, sender: int, tau: float, limit: float
                    ) -> tuple[bytes, int]:
    """The deliveries of ``sender``'s state rows (:func:`state_rows`) from row ``start`` on,
    over a link of constant delay ``tau``, for as long as ``td = t + tau <= limit``:
    :meth:`DeliveryPacker.packed` of each, byte for byte, concatenated (for
    :meth:`Bundle.spliced`), and how many. Needs the compiled packer (only called where
    :func:`state_rows` gave rows)."""
    assert _rounds is not None
    return _rounds.deliveries(rows, start, sender, tau, limit)


def parse_bundle(payload: bytes | bytearray | memoryview, robot: int
                 ) -> tuple[Bundle, list[Delivery]] | WireError:
    """A ``bundle`` for robot ``robot`` and its deliveries, typed (never raises)."""
    msg = decode_bundle(payload, robot)
    if isinstance(msg, WireError):
        return msg
    return Bundle.from_map(msg), [Delivery.from_map(item) for item in msg["d"]]


def _type_name(spec: Any) -> str:
    if isinstance(spec, int):
        return f"{spec} floats"
    return {"ints": "list of int"}.get(spec, spec)


def schema_markdown() -> str:
    """The field tables of docs/wire.md, one per kind, generated from the dataclasses."""
    parts = []
    for kind, cls in {**MESSAGES, **ITEMS}.items():
        rows = [f"| `{name}` | {_type_name(spec)} | {'yes' if req else 'no'} | {doc} |"
                for name, (spec, req, doc) in cls.fields_doc().items()]
        parts.append("\n".join([f"#### `{kind}`", "", "| field | type | required | meaning |",
                                "|---|---|---|---|", *rows]))
    return "\n\n".join(parts) + "\n"


if __name__ == "__main__":
    print(schema_markdown(), end="")
