"""The payload kinds of the wire contract: one frozen dataclass per ``kind``, and decoding.

:mod:`nhfleet.net.wire` re-exports everything here (the contract's one import path). The
field tables of ``docs/wire.md`` are generated from these dataclasses; :func:`decode`
checks a payload against them and never raises.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
from nhfleet.agents.errors import WireError
from nhfleet.net.checks import is_int, is_real
from nhfleet.net.schema_compiled import (
    compile_accepts,
    compile_builder,
    compile_fields_map,
    compile_maker,
)
from nhfleet.net.schema_typed import (
    compile_decoder,
    compile_struct,
    compile_typed,
    pack,
)

__all__ = [
    "WIRE_VERSION",
    "WireError",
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
    "decode",
    "decode_typed",
    "typed_kind",
    "typed_message",
]

#: Version of the payload schema (the ``v`` field of every message). 2: bundled
#: deliveries and lockstep rounds (issue 16); 1 had a key per link and a grant apart.
WIRE_VERSION = 2
#: Realtime: the emulator puts the bundle of period ``k`` this many wall seconds before
#: the wall time of ``t_k`` (the agent wakes on it, integrates, puts its next state).
BUNDLE_MARGIN_S = 0.002
#: Realtime: an agent that has had no bundle of period ``k`` this many periods after the
#: wall time of ``t_k`` integrates it on its own clock with what it holds (an emulator that
#: died and restarts, or one far behind); a bundle that comes later only brings deliveries.
BUNDLE_WAIT_PERIODS = 2

M = TypeVar("M", bound="Message")
#: Packs the headers of spliced payloads (:meth:`Bundle.spliced`).
_PACKER = msgpack.Packer(use_bin_type=True)


def _spliced(head: dict[str, Any], count: int, parts: list[bytes]) -> bytes:
    """``head`` packed with its last field, an empty list, holding ``count`` elements packed
    already (``parts``, concatenated): the empty list packs as its one header byte, last,
    so that byte becomes the list's header of ``count``."""
    return b"".join([pack(head)[:-1], _PACKER.pack_array_header(count), *parts])


def _f(spec: Any, doc: str, *, optional: bool = False, wire: str | None = None) -> Any:
    """A message field: its wire type ``spec`` ("int", "float", "str", "bool", "map",
    "list", "ints", or a vector length), its meaning, and its wire name if it differs."""
    meta = {"spec": spec, "doc": doc, "wire": wire}
    return field(default=None, metadata=meta) if optional else field(metadata=meta)


@dataclass(frozen=True)
class Message:
    """A payload of the schema: a msgpack map with ``v``, ``kind`` and the fields below.

    Each subclass is one ``kind``; its dataclass fields are the wire fields (a field with
    ``wire=...`` travels under that name), optional ones default to ``None`` (absent on the
    wire). Fields a decoder does not know are kept in :attr:`extra` and sent back as they
    came, so a newer minor revision passes through an older process.
    """

    KIND: ClassVar[str] = ""
    extra: dict[str, Any] = field(default_factory=dict, kw_only=True, compare=False,
                                  repr=False, metadata={"spec": None})

    def to_map(self) -> dict[str, Any]:
        """The msgpack map (absent optionals left out, ``extra`` merged in)."""
        return {"v": WIRE_VERSION, "kind": self.KIND, **self.fields_map()}

    def fields_map(self) -> dict[str, Any]:
        """The fields alone, without ``v`` and ``kind``: an element of a ``bundle``'s ``d``
        or of a ``states``' ``s``."""
        return _FIELDS_MAP[self.KIND](self)

    def to_wire(self) -> bytes:
        """The payload bytes (floats stay IEEE doubles)."""
        if self.extra:  # whatever a decoder kept (an ext type, say): packed as it came
            return msgpack.packb(self.to_map(), use_bin_type=True)
        return pack(self.to_map())

    @classmethod
    def from_map(cls: type[M], msg: dict[str, Any]) -> M:
        """Build from a map that :func:`decode` has checked (it is not checked again)."""
        # the fields are checked already: the kind's generated builder fills the frozen
        # instance without re-running __init__ (a delivery is built ~20,000 times a
        # second in a large fleet)
        return _BUILDERS[cls](msg)

    @classmethod
    def made(cls: type[M], **fields: Any) -> M:
        """An instance of fields this process built itself, of their types by construction.

        The same instance as ``cls(**fields)``, filled at once by the kind's generated
        maker: the frozen dataclass's ``__init__`` sets each field through
        ``object.__setattr__`` (~13 us for a :class:`State`, as much as the rest of
        building a sample; a lockstep round builds one per period). A name that is not a
        field, or a required one missing, is refused as ``__init__`` would.
        """
        try:
            return _MAKERS[cls](**fields)
        except TypeError:  # say which field, in the schema's words
            names = {n for n, _w, _s, _r in _FIELDS[cls.KIND]}
            unknown = sorted(fields.keys() - names)
            if unknown:
                raise TypeError(f"{cls.__name__} has no field {unknown[0]!r}") from None
            missing = sorted(n for n, _w, _s, req in _FIELDS[cls.KIND]
                             if req and n not in fields)
            if missing:
                raise TypeError(f"{cls.__name__} needs {missing[0]!r}") from None
            raise

    @classmethod
    def from_wire(cls: type[M], payload: bytes | bytearray | memoryview) -> M | WireError:
        """Decode a payload of this kind; a :class:`WireError` (returned, never raised)."""
        msg = decode(payload, (cls.KIND,))
        return msg if isinstance(msg, WireError) else cls.from_map(msg)

    @classmethod
    def fields_doc(cls) -> dict[str, tuple[Any, bool, str]]:
        """``wire name -> (type, required, meaning)``: what docs/wire.md tabulates."""
        return {wire_name: (spec, req, _DOCS[cls.KIND][wire_name])
                for _n, wire_name, spec, req in _FIELDS[cls.KIND]}


Vec = tuple[float, ...]


@dataclass(frozen=True)
class Init(Message):
    """Robot ``robot``'s state before ``t = 0``: the constant history of the delayed laws."""

    KIND: ClassVar[str] = "init"
    robot: int = _f("int", "robot number i (must match the key)")
    seq: int = _f("int", "-1")
    t: float = _f("float", "0")
    z: Vec = _f(5, "chained-form state (3) (barred (34) for a formation)")
    q: Vec = _f(5, "plant state x m, y m, theta, beta1, beta2 rad")
    tw: float | None = _f("float", "wall-clock time of the put (Unix s)", optional=True)


@dataclass(frozen=True)
class State(Message):
    """Robot ``robot``'s sample ``seq`` at simulated time ``t``, once per control period."""

    KIND: ClassVar[str] = "state"
    robot: int = _f("int", "robot number i (must match the key)")
    seq: int = _f("int", "k, consecutive from 0; t = k * period")
    t: float = _f("float", "simulated time of the sample, s")
    z: Vec = _f(5, "chained-form state (3) (barred (34) for a formation) at t")
    q: Vec = _f(5, "plant state x m, y m, theta, beta1, beta2 rad at t")
    zdot: Vec = _f(5, "dz/dt at t (left limit; exact at t = 0)")
    u: Vec = _f(3, "chained-form input in effect at t")
    nu: Vec = _f(3, "wheel inputs nu1, nu2, nu3 rad/s matching u")
    margins: Vec | None = _f(2, "|sin(beta2 - beta1)|, |sin beta1 sin beta2|", optional=True)
    margins_min: Vec | None = _f(2, "smallest of each margin over the period ending at t",
                                 optional=True)
    saturated: bool | None = _f("bool", "the period ran with saturated nu (or held)",
                                optional=True)
    stale: list[int] | None = _f("ints", "in-neighbours older than the hold's horizon",
                                 optional=True)
    chart: int | None = _f("int", "0: beta chart, 1: (A, B) chart", optional=True)
    last: bool | None = _f("bool", "true on the final sample", optional=True)
    tw: float | None = _f("float", "wall-clock time of the put (Unix s)", optional=True)


@dataclass(frozen=True)
class Delivery(Message):
    """What the receiver hears of ``sender``'s sample: an element of a :class:`Bundle`'s
    ``d`` (not a payload of its own; the receiver is the bundle's robot)."""

    KIND: ClassVar[str] = "delivery"
    sender: int = _f("int", "sender j (a_ij > 0)", wire="robot")
    seq: int = _f("int", "the sender's seq (-1 for the history)")
    t: float = _f("float", "the sender's sample time, s")
    td: float = _f("float", "simulated time from which the receiver may use it, s")
    z: Vec = _f(5, "the sender's z at t")
    zdot: Vec = _f(5, "the sender's dz/dt at t (0 for the history)")
    hist: bool = _f("bool", "the constant-history copy of init")
    q: Vec | None = _f(5, "the sender's plant state at t", optional=True)
    tw: float | None = _f("float", "the sender's wall-clock time of its put", optional=True)


class DeliveryPacker:
    """The deliveries of one sample, one map per receiver, the common part built once.

    ``item(td)`` gives ``Delivery(sender, seq, t, td, z, zdot, hist, q, tw).fields_map()``
    (the same map) for a receiver that may use it from ``td``; the emulator puts it in
    that receiver's next :class:`Bundle`.
    """

    def __init__(self, sender: int, seq: int, t: float, z: Vec, zdot: Vec, q: Vec | None,
                 tw: float | None, hist: bool = False) -> None:
        self._map: dict[str, Any] = {"robot": sender, "seq": seq, "t": t, "td": 0.0, "z": z,
                                     "zdot": zdot, "hist": hist}
        if q is not None:
            self._map["q"] = q
        if tw is not None:
            self._map["tw"] = tw
        self._packed_td, self._packed = math.nan, b""  # the last packed(td)

    def item(self, td: float) -> dict[str, Any]:
        """The delivery usable from ``td`` (a new map)."""
        m = dict(self._map)
        m["td"] = td
        return m

    def packed(self, td: float) -> bytes:
        """``item(td)`` packed, as it goes into a bundle (:meth:`Bundle.spliced`): packed
        once per delivery time (every out-link of the same delay shares it)."""
        if td != self._packed_td:
            self._packed_td, self._packed = td, pack(self.item(td))
        return self._packed


@dataclass(frozen=True)
class Bundle(Message):
    """Everything robot ``robot`` hears in one message, on ``robot/<i>/inbox``.

    ``tick = true``: the period's clock. Realtime: every delivery due by the period start
    ``t`` (``td <= t``), put :data:`BUNDLE_MARGIN_S` before its wall time; the agent
    integrates the period starting at ``t`` on it and puts its next state. Lockstep: the
    grant ``t``: every delivery with ``td <= t`` not sent before; the agent integrates
    every period starting at or before ``t`` and puts them in one ``states``. ``tick =
    false``: deliveries only (the constant history at the start, a restart's catch-up).
    """

    KIND: ClassVar[str] = "bundle"
    robot: int = _f("int", "receiver i (must match the key)")
    t: float = _f("float", "realtime: the period start it clocks; lockstep: the grant, s")
    tick: bool = _f("bool", "true: a period's clock or a grant; false: deliveries only")
    d: list[dict[str, Any]] = _f("list", "the deliveries, each a map of the fields of "
                                 "delivery below")

    @staticmethod
    def spliced(robot: int, t: float, tick: bool, items: list[bytes],
                count: int | None = None) -> bytes:
        """The payload ``Bundle(robot, t, tick, d).to_wire()`` of deliveries packed already
        (:meth:`DeliveryPacker.packed`), byte for byte: the emulator packs each delivery
        once, not once per bundle field walk (100 bundles of ~100 deliveries a round).
        ``count``: how many deliveries ``items`` hold, if some hold more than one
        (:func:`nhfleet.net.wire.pack_deliveries`); default one each."""
        return _spliced({"v": WIRE_VERSION, "kind": "bundle", "robot": robot, "t": t,
                         "tick": tick, "d": []}, len(items) if count is None else count,
                        items)


@dataclass(frozen=True)
class States(Message):
    """Lockstep: the consecutive samples one grant let robot ``robot`` integrate."""

    KIND: ClassVar[str] = "states"
    robot: int = _f("int", "robot number i (must match the key)")
    s: list[dict[str, Any]] = _f("list", "consecutive samples, each a map of the fields of "
                                 "state above")

    @staticmethod
    def spliced(robot: int, count: int, parts: list[bytes]) -> bytes:
        """The payload ``States(robot, s).to_wire()`` of ``count`` samples packed already
        (``parts``: their maps' bytes, concatenated, one or more samples each; a round's
        from :func:`nhfleet.net.wire.pack_samples`), byte for byte."""
        return _spliced({"v": WIRE_VERSION, "kind": "states", "robot": robot, "s": []},
                        count, parts)


@dataclass(frozen=True)
class Record(Message):
    """Lockstep: every payload the emulator heard on the robots' state keys since its last
    ``record``, as it came, each with the robot of its key: what the recorder files (it
    checks each payload as if heard on that key), one message for a round or more instead
    of one per robot."""

    KIND: ClassVar[str] = "record"
    robots: list[int] = _f("ints", "the robot of each payload's key")
    p: list[bytes] = _f("list", "the payloads (msgpack bin), as put on robot/<i>/state")


@dataclass(frozen=True)
class Start(Message):
    """Publish your ``init`` now."""

    KIND: ClassVar[str] = "start"
    robot: int = _f("int", "robot i")
    clock: str = _f("str", "lockstep or realtime")


@dataclass(frozen=True)
class Go(Message):
    """The run begins; in realtime, simulated ``t`` is wall ``t0_wall + t / time_scale``."""

    KIND: ClassVar[str] = "go"
    robot: int = _f("int", "robot i")
    clock: str = _f("str", "lockstep or realtime")
    t0_wall: float = _f("float", "wall-clock time of t = 0 (Unix s)")
    time_scale: float = _f("float", "simulated seconds per wall second")
    steps: int | None = _f("int", "number of control periods K", optional=True)
    period: float | None = _f("float", "control period, s", optional=True)


@dataclass(frozen=True)
class Stop(Message):
    """End of the run (or an abort): flush and exit."""

    KIND: ClassVar[str] = "stop"
    robot: int | None = _f("int", "robot i (on a clock key)", optional=True)
    reason: str | None = _f("str", "why", optional=True)


@dataclass(frozen=True)
class Lost(Message):
    """Robot ``lost`` is gone (its process died or hung); sent to each of its receivers.

    Under ``policy = "drop"`` the receiver removes the link from the period starting at
    ``t`` on; under ``"hold"`` it keeps the last value (nothing to do: it goes stale).
    """

    KIND: ClassVar[str] = "lost"
    robot: int = _f("int", "robot i (the receiver)")
    lost: int = _f("int", "the robot that is gone")
    t: float = _f("float", "simulated time from which the policy applies, s")
    policy: str = _f("str", "hold or drop")


@dataclass(frozen=True)
class Resume(Message):
    """A restarted robot's last published state, from which it continues (realtime)."""

    KIND: ClassVar[str] = "resume"
    robot: int = _f("int", "robot i")
    seq: int = _f("int", "the seq of its last sample before the restart")
    t: float = _f("float", "that sample's time, s")
    q: Vec = _f(5, "its plant state then")
    z: Vec = _f(5, "its chained-form state then")


@dataclass(frozen=True)
class Status(Message):
    """A process's life cycle and counters (agents, emulator, recorder)."""

    KIND: ClassVar[str] = "status"
    state: str = _f("str", "waiting, running, recording, done, stopped, error")
    detail: str | None = _f("str", "what it waits for, or the error", optional=True)
    t: float | None = _f("float", "simulated time reached, s", optional=True)
    robot: int | None = _f("int", "robot i (agents)", optional=True)
    seq: int | None = _f("int", "last sample published (agents)", optional=True)


@dataclass(frozen=True)
class NetStats(Message):
    """The emulator's per-link counts and delay statistics."""

    KIND: ClassVar[str] = "netstats"
    final: bool = _f("bool", "the last statistics of the run")
    totals: dict[str, Any] | None = _f("map", "counts over every link", optional=True)
    links: list[dict[str, Any]] | None = _f("list", "one entry per link", optional=True)


@dataclass(frozen=True)
class Pose(Message):
    """Robot ``robot``'s vehicle as measured (MAVLink bridge, ``--feedback``).

    ``pose`` is in the simulation's frame (x east, y north, theta counter-clockwise,
    continuous), mapped from the vehicle's local NED through the anchor fixed when the
    bridge started driving; ``ned`` is what the vehicle reported.
    """

    KIND: ClassVar[str] = "pose"
    robot: int = _f("int", "robot i (must match the key)")
    tw: float = _f("float", "wall-clock time of the measurement (Unix s)")
    pose: Vec = _f(3, "measured x m, y m, theta rad in the simulation's frame")
    ned: Vec = _f(3, "the vehicle's north m, east m, yaw rad (clockwise from north)")
    t: float | None = _f("float", "simulated time of tw on the realtime clock, s",
                         optional=True)
    feedback: bool | None = _f("bool", "true: the agent (with --feedback) uses it in place "
                               "of its simulated pose", optional=True)


@dataclass(frozen=True)
class Estop(Message):
    """The fleet-wide emergency stop: every bridge stops its vehicle (zero velocity, HOLD)
    and stays stopped until an ``estop`` with ``engaged = false`` clears it."""

    KIND: ClassVar[str] = "estop"
    engaged: bool = _f("bool", "true: stop and latch; false: clear the latch")
    reason: str | None = _f("str", "why", optional=True)


#: Every message class by kind.
MESSAGES: dict[str, type[Message]] = {
    cls.KIND: cls for cls in (Init, State, States, Bundle, Record, Start, Go, Stop, Lost,
                              Resume, Status, NetStats, Pose, Estop)
}
#: Kinds that are elements of another kind's list, never a payload of their own.
ITEMS: dict[str, type[Message]] = {"delivery": Delivery}
#: The list field of a kind whose elements are maps of another kind's fields.
_NESTED: dict[str, tuple[str, str]] = {"bundle": ("d", "delivery"), "states": ("s", "state")}


def _schema() -> tuple[dict[str, list[tuple[str, str, Any, bool]]], dict[str, dict[str, str]]]:
    fields: dict[str, list[tuple[str, str, Any, bool]]] = {}
    docs: dict[str, dict[str, str]] = {}
    for kind, cls in {**MESSAGES, **ITEMS}.items():
        rows = []
        for f in dataclasses.fields(cls):
            if f.name == "extra":
                continue
            wire_name = f.metadata.get("wire") or f.name
            required = f.default is dataclasses.MISSING
            rows.append((f.name, wire_name, f.metadata["spec"], required))
            docs.setdefault(kind, {})[wire_name] = f.metadata["doc"]
        fields[kind] = rows
    return fields, docs


_FIELDS, _DOCS = _schema()
#: Per kind, the wire names a decoder knows.
_KNOWN = {k: {"v", "kind", *(w for _n, w, _s, _r in rows)} for k, rows in _FIELDS.items()}
#: Per class of the table, its generated :meth:`Message.from_map`; per kind, the generated
#: test that a map certainly passes :func:`_check` (see :mod:`.schema_compiled`).
_BUILDERS = {cls: compile_builder(cls, _FIELDS[k], frozenset(_KNOWN[k]))
             for k, cls in {**MESSAGES, **ITEMS}.items()}
#: Per class, its generated :meth:`Message.made`; per kind, :meth:`Message.fields_map`.
_MAKERS = {cls: compile_maker(cls, _FIELDS[k]) for k, cls in {**MESSAGES, **ITEMS}.items()}
_FIELDS_MAP = {k: compile_fields_map(rows) for k, rows in _FIELDS.items()}
_ACCEPTS = {k: compile_accepts(rows) for k, rows in _FIELDS.items()}
#: The msgspec types of the schema (see :mod:`.schema_typed`): each list element kind,
#: then each payload kind (its ``v``, tagged by ``kind``; a bundle's ``d`` and a ``states``'
#: ``s`` lists of the element type).
_ITEM_STRUCTS = {item: compile_struct(item, _FIELDS[item], version=None)
                 for _name, item in _NESTED.values()}
_STRUCTS = {k: compile_struct(k, _FIELDS[k], version=WIRE_VERSION,
                              nested=(_NESTED[k][0], _ITEM_STRUCTS[_NESTED[k][1]])
                              if k in _NESTED else None) for k in MESSAGES}
_STRUCT_KIND = {struct: k for k, struct in _STRUCTS.items()}
#: Per class, the function that fills it from a decoded structure of its kind.
_TYPED = {cls: compile_typed(cls, _FIELDS[k]) for k, cls in {**MESSAGES, **ITEMS}.items()}
_DECODERS: dict[tuple[str, ...], Any] = {}
#: Fields each kind must carry, with their type (derived from the dataclasses).
_REQUIRED: dict[str, dict[str, Any]] = {
    k: {w: spec for _n, w, spec, req in rows if req} for k, rows in _FIELDS.items()}
#: Fields that are optional but, when present, must have this type. A consumer reads them
#: without a second check, so a ``saturated = "no"`` or a NaN ``tw`` is refused here.
_OPTIONAL: dict[str, dict[str, Any]] = {
    k: {w: spec for _n, w, spec, req in rows if not req} for k, rows in _FIELDS.items()}


def _real(value: Any) -> bool:
    """:func:`nhfleet.net.checks.is_real`, with a fast path for the floats that make up a state."""
    if type(value) is float:
        return value - value == 0.0  # false for nan and +-inf
    return is_real(value)


def _vector(n: int) -> Callable[[Any], bool]:
    def ok(value: Any) -> bool:
        # exactly n finite numbers: a NaN or inf state would propagate into every
        # neighbour's law and into the recording without any trace of where it came from
        if type(value) not in (list, tuple) or len(value) != n:
            return False
        for x in value:  # inline: a call per element costs more than the test
            if type(x) is float:
                if x - x != 0.0:  # nan or +-inf
                    return False
            elif not is_real(x):
                return False
        return True
    return ok


_CHECKS: dict[Any, Callable[[Any], bool]] = {
    "int": is_int,
    "float": _real,
    "str": lambda v: isinstance(v, str),
    "bool": lambda v: isinstance(v, bool),
    "map": lambda v: isinstance(v, dict),
    "list": lambda v: isinstance(v, list | tuple),
    "ints": lambda v: isinstance(v, list | tuple) and all(map(is_int, v)),
}


#: Per kind, the compiled checks: (wire name, check, required).
_COMPILED: dict[str, list[tuple[str, Callable[[Any], bool], bool]]] = {
    kind: [(w, _CHECKS[spec] if isinstance(spec, str) else _vector(spec), req)
           for _n, w, spec, req in rows]
    for kind, rows in _FIELDS.items()
}


def _check(kind: str, msg: dict[str, Any]) -> None:
    for name, ok, required in _COMPILED[kind]:
        if name in msg:
            if not ok(msg[name]):
                raise WireError(f"{kind} message field {name!r} is malformed: "
                                f"{msg[name]!r:.80}")
        elif required:
            raise WireError(f"{kind} message without field {name!r}")


def _accepts(kind: str, msg: dict[str, Any]) -> bool:
    """The generated tests of the kind and of its nested elements all pass (true: valid)."""
    if not _ACCEPTS[kind](msg):
        return False
    nested = _NESTED.get(kind)
    if nested is None:
        return True
    name, item_kind = nested
    accepts = _ACCEPTS[item_kind]
    for item in msg[name]:
        if type(item) is not dict or not accepts(item):
            return False
    return True


def decode_typed(payload: bytes | bytearray | memoryview, kinds: tuple[str, ...]) -> Any:
    """The payload as the msgspec structure of its kind (one of ``kinds``), unpacked and
    checked in one pass, or None when that path does not accept it: then :func:`decode`
    decides, and words why (see :mod:`.schema_typed`). Never raises.

    The structure has the fields of the kind's dataclass as attributes (absent optionals
    ``msgspec.UNSET``); :func:`typed_message` makes it the dataclass.
    """
    decoder = _DECODERS.get(kinds)
    if decoder is None:
        decoder = _DECODERS[kinds] = compile_decoder([_STRUCTS[k] for k in kinds])
    try:
        return decoder.decode(payload)
    except Exception:  # msgspec's decode or validation error, or not a buffer at all
        return None


def typed_kind(struct: Any) -> str:
    """The kind of a structure :func:`decode_typed` returned."""
    return _STRUCT_KIND[type(struct)]


def typed_message(cls: type[M], struct: Any) -> M:
    """An instance of ``cls`` from a structure of its kind (:func:`decode_typed`, or an
    element of a bundle's ``d`` or of a ``states``' ``s``): as :meth:`Message.from_map` of
    the checked map."""
    return _TYPED[cls](struct)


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
        if type(v) is int and 0 < v < WIRE_VERSION:
            return WireError(f"schema v{v} payload from an older nhfleet (this process reads "
                             f"v{WIRE_VERSION}: bundled deliveries, lockstep rounds): run "
                             "every process of a fleet from the same nhfleet version")
        return WireError(f"foreign schema version v={v!r:.40} (expected {WIRE_VERSION})")
    kind = msg.get("kind")
    # isinstance first: a list or map kind is unhashable and would raise in the lookup
    if not isinstance(kind, str) or kind not in MESSAGES:
        return WireError(f"unknown kind {kind!r:.40}")
    if kinds is not None and kind not in kinds:
        return WireError(f"unexpected kind {kind!r} here (expected one of {kinds})")
    if _accepts(kind, msg):
        return msg
    try:  # not certainly valid: the field-by-field check decides, and words the error
        _check(kind, msg)
        nested = _NESTED.get(kind)
        if nested is not None:
            name, item_kind = nested
            for n, item in enumerate(msg[name]):
                if not isinstance(item, dict):
                    raise WireError(f"{kind} element {name}[{n}] is not a map")
                try:
                    _check(item_kind, item)
                except WireError as exc:
                    raise WireError(f"{kind} element {name}[{n}]: {exc}") from None
    except WireError as exc:
        return exc
    return msg
