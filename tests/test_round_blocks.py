"""A lockstep round's messages as blocks of floats (net/_rounds.c) against the general
reading and packing (msgspec with the schema's checks).

``bundle_rows``: whatever the compiled reader takes of a grant, the general one
(``read_bundle``) takes with the same values; what it does not take (another layout, a
value the schema refuses, bytes that are no bundle) it leaves to the general one, never
raising. ``pack_samples``: a round's samples packed from their floats are the bytes of the
maps the agent builds, byte for byte, and a ``states`` of them reads back as sent.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nhfleet.agents.errors import WireError
from nhfleet.net import wire
from nhfleet.net.schema_typed import pack
from nhfleet.net.wire import (
    WIRE_VERSION,
    Bundle,
    DeliveryPacker,
    States,
    bundle_rows,
    pack_samples,
    parse_samples,
    read_bundle,
)

pytestmark = pytest.mark.skipif(wire._rounds is None,
                                reason="nhfleet.net._rounds is not built (pip install -e .)")

ROBOT = 5
SENDERS = (2, 4, 7)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec = st.tuples(*[finite] * 5)


@st.composite
def deliveries(draw) -> list[bytes]:
    out = []
    for _ in range(draw(st.integers(0, 12))):
        sender = draw(st.sampled_from([*SENDERS, 9, 300, -1]))
        hist = draw(st.booleans())
        q = draw(st.none() | vec)
        tw = draw(st.none() | finite)
        packer = DeliveryPacker(sender, draw(st.integers(-1, 2**40)), draw(finite), draw(vec),
                                draw(vec), q, tw, hist=hist)
        out.append(packer.packed(draw(finite)))
    return out


def _same(payload: bytes, got) -> None:
    """``got`` (bundle_rows) is what the general reading gives of ``payload``."""
    t, tick, ds = read_bundle(payload, ROBOT)
    bt, btick, rows, unknown = got
    assert (bt, btick) == (t, tick) and len(rows) == len(ds)
    assert unknown == sum(d.sender not in SENDERS for d in ds)
    for row, d in zip(rows.tolist(), ds, strict=True):
        link = SENDERS.index(d.sender) if d.sender in SENDERS else -1
        assert row == [link, d.td, d.t, d.seq, *d.z, *d.zdot]


@given(deliveries(), finite, st.booleans())
@settings(max_examples=300, deadline=None)
def test_the_emulators_bundles_read_as_the_general_way_reads_them(items, t, tick) -> None:
    payload = Bundle.spliced(ROBOT, t, tick, items)
    got = bundle_rows(payload, ROBOT, SENDERS)
    assert got is not None
    _same(payload, got)


def _bundle(**change) -> bytes:
    d = {"robot": 2, "seq": 3, "t": 0.06, "td": 0.56, "z": (0.1, 0.2, 0.3, 0.4, 0.5),
         "zdot": (1.0, 2.0, 3.0, 4.0, 5.0), "hist": False, "q": (0.0,) * 5, "tw": 1.7e9}
    d.update(change.pop("d", {}))
    d = {k: v for k, v in d.items() if v is not None}
    top = {"v": WIRE_VERSION, "kind": "bundle", "robot": ROBOT, "t": 0.5, "tick": True,
           "d": [d]}
    top.update(change)
    return msgpack.packb(top, use_bin_type=True)


def test_the_canonical_layout_is_taken() -> None:
    payload = _bundle()
    assert payload == Bundle.spliced(ROBOT, 0.5, True, [DeliveryPacker(
        2, 3, 0.06, (0.1, 0.2, 0.3, 0.4, 0.5), (1.0, 2.0, 3.0, 4.0, 5.0), (0.0,) * 5,
        1.7e9).packed(0.56)])
    _same(payload, bundle_rows(payload, ROBOT, SENDERS))


@pytest.mark.parametrize("payload", [
    # valid, in another layout: left to the general reading, which takes them
    _bundle(d={"td": 1}),  # an integer where the packer puts a float
    msgpack.packb({"kind": "bundle", "v": WIRE_VERSION, "robot": ROBOT, "t": 0.5,
                   "tick": True, "d": []}),  # another order of the fields
    msgpack.packb({"v": WIRE_VERSION, "kind": "bundle", "robot": ROBOT, "t": 0.5,
                   "tick": True, "d": [{"seq": 3, "robot": 2, "t": 0.06, "td": 0.56,
                                        "z": [0.0] * 5, "zdot": [0.0] * 5, "hist": False}]}),
    _bundle(d={"extra": 1.0}),  # a field of a later minor version, kept as extra
], ids=["int-float", "top-order", "delivery-order", "extra"])
def test_another_valid_layout_is_left_to_the_general_reading(payload) -> None:
    assert bundle_rows(payload, ROBOT, SENDERS) is None
    assert not isinstance(read_bundle(payload, ROBOT), WireError)


@pytest.mark.parametrize("payload", [
    _bundle(v=WIRE_VERSION - 1),
    _bundle(kind="states"),
    _bundle(robot=ROBOT + 1),
    _bundle(d={"z": (0.1, 0.2, math.nan, 0.4, 0.5)}),
    _bundle(d={"td": math.inf}),
    _bundle(d={"q": (0.0,) * 4}),
    _bundle(d={"hist": 1}),
    _bundle(d={"zdot": None}),
    _bundle()[:-1],
    _bundle() + b"\x00",
    b"",
    b"\x86",
], ids=["version", "kind", "robot", "nan", "inf", "q4", "hist-int", "no-zdot",
        "truncated", "trailing", "empty", "header-only"])
def test_what_the_schema_refuses_is_left_to_the_general_reading(payload) -> None:
    assert bundle_rows(payload, ROBOT, SENDERS) is None
    assert isinstance(read_bundle(payload, ROBOT), WireError)


@given(st.binary(max_size=400))
@settings(max_examples=500, deadline=None)
def test_any_bytes_are_read_or_left_never_raising(junk) -> None:
    got = bundle_rows(junk, ROBOT, SENDERS)
    if got is not None:
        _same(junk, got)


@given(deliveries(), st.data())
@settings(max_examples=300, deadline=None)
def test_a_mutated_bundle_is_read_as_the_general_way_reads_it_or_left(items, data) -> None:
    """One byte of a real bundle changed, or its end cut: taken only with the values the
    general reading gives."""
    payload = bytearray(Bundle.spliced(ROBOT, 0.5, True, items))
    if data.draw(st.booleans()) and payload:
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    else:
        payload = payload[:data.draw(st.integers(0, len(payload)))]
    got = bundle_rows(bytes(payload), ROBOT, SENDERS)
    if got is not None:
        _same(bytes(payload), got)


def test_rows_are_float64_in_the_bundles_order() -> None:
    items = [DeliveryPacker(j, k, 0.02 * k, (float(k),) * 5, (0.0,) * 5, None, None)
             .packed(0.02 * k + 0.5) for k in range(3) for j in SENDERS]
    t, tick, rows, unknown = bundle_rows(Bundle.spliced(ROBOT, 1.0, True, items), ROBOT,
                                         SENDERS)
    assert (t, tick) == (1.0, True)
    assert rows.dtype == np.float64 and rows.shape == (9, wire.BUNDLE_ROW) and unknown == 0
    assert rows[:, 0].tolist() == [0.0, 1.0, 2.0] * 3
    assert rows[:, 3].tolist() == [0.0] * 3 + [1.0] * 3 + [2.0] * 3


def _maps(robot, k0, h, last_k, wire, chart, stale, senders, tw) -> list[dict]:
    """The agent's maps of these samples (``Reporting._map_of``)."""
    out = []
    for p, f in enumerate(wire.tolist()):
        k = k0 + p
        out.append({"robot": robot, "seq": k, "t": k * h, "z": tuple(f[0:5]),
                    "q": tuple(f[5:10]), "zdot": tuple(f[10:15]), "u": tuple(f[15:18]),
                    "nu": tuple(f[18:21]), "margins": tuple(f[21:23]),
                    "margins_min": tuple(f[23:25]), "saturated": False,
                    "stale": [int(j) for j, s in zip(senders, stale[p], strict=True) if s],
                    "chart": int(chart[p] != 0), "last": k == last_k, "tw": tw})
    return out


@pytest.mark.parametrize("robot", [1, 127, 128, 255, 256, 70000])
@pytest.mark.parametrize("k0", [0, 1, 120, 250, 65530, 2**32 - 3])
@pytest.mark.parametrize("links", [0, 4, 20])
def test_a_rounds_samples_pack_as_the_agents_maps(robot, k0, links) -> None:
    """Every integer width (robot, seq across 127/128, 255/256, 65535/65536, 2^32), stale
    lists empty to 20 senders (an array16 header), both charts, the last sample."""
    rng = np.random.default_rng(robot * 7 + k0 + links)
    n = 10
    wire_ = rng.normal(size=(n, 25)) * 10.0 ** rng.integers(-300, 300, size=(n, 25))
    chart = rng.integers(0, 2, n).astype(float)
    stale = (rng.random((n, links)) < 0.4).astype(float)
    if links:
        stale[0] = 1.0
    senders = [int(x) for x in rng.integers(1, 70000, links)]
    args = (robot, k0, 0.02, k0 + 5, wire_, chart, stale, senders, 1.7e9 + 0.123)
    maps = _maps(*args)
    assert pack_samples(*args) == b"".join(pack(m) for m in maps)
    payload = States.spliced(robot, n, [pack_samples(*args)])
    assert payload == States(robot=robot, s=maps).to_wire()


def test_a_states_of_packed_and_built_samples_reads_back_as_sent() -> None:
    """A round packed at once, then a period integrated on its own (a map): one
    ``states``, read back (the emulator's and the recorder's way) sample by sample."""
    wire_ = np.arange(3 * 25, dtype=float).reshape(3, 25) / 7.0
    args = (3, 10, 0.02, 13, wire_, np.zeros(3), np.zeros((3, 2)), [2, 4], 1.7e9)
    extra = _maps(3, 13, 0.02, 13, np.ones((1, 25)), np.ones(1), np.ones((1, 2)), [2, 4],
                  1.7e9)[0]
    payload = States.spliced(3, 4, [pack_samples(*args), pack(extra)])
    got = parse_samples(payload, 3, 5)
    assert not isinstance(got, WireError), got
    assert [s.seq for s in got] == [10, 11, 12, 13]
    assert [s.last for s in got] == [False, False, False, True]
    assert got[3].stale == [2, 4] and got[3].chart == 1 and got[0].stale == []
    assert got[1].z == tuple(wire_[1, :5].tolist()) and got[2].t == 12 * 0.02
