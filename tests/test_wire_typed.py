"""The typed decoding path (msgspec, :mod:`nhfleet.net.schema_typed`) accepts only what the
field-by-field check accepts, and gives the same messages.

The hot readers (:func:`parse_samples`, :func:`read_bundle`) take the typed path first and
fall back to :func:`decode` when it refuses; so a payload the typed path accepts and the
check would refuse would be a hole in the contract. Fuzzed maps of every kind the typed path
reads, nested samples and deliveries included, and the edge cases one by one.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nhfleet.net.messages import decode_typed, typed_kind, typed_message
from nhfleet.net.wire import (
    ITEMS,
    MESSAGES,
    WIRE_VERSION,
    Delivery,
    State,
    WireError,
    decode,
    encode,
    parse_samples,
    read_bundle,
)

FAST = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4), st.binary(max_size=4))
_REAL = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-9, 9))


def _valid(spec: Any) -> st.SearchStrategy[Any]:
    """A value the schema accepts for ``spec`` (integers among the floats sometimes)."""
    if isinstance(spec, int):
        return st.lists(_REAL, min_size=spec, max_size=spec)
    return {"int": st.integers(-(2**63), 2**64 - 1), "float": _REAL, "str": st.text(max_size=4),
            "bool": st.booleans(), "map": st.dictionaries(st.text(max_size=3), _SCALARS,
                                                           max_size=2),
            "list": st.lists(_SCALARS, max_size=2),
            "ints": st.lists(st.integers(0, 9), max_size=3)}[spec]


def _fields(cls: type) -> st.SearchStrategy[dict[str, Any]]:
    """A valid map of ``cls``'s wire fields (each optional one present or not), then at
    most two fields changed to any value, dropped, or one added that it does not know."""
    doc = cls.fields_doc()
    names = list(doc) + ["extra_field"]

    @st.composite
    def build(draw: Any) -> dict[str, Any]:
        out = {n: draw(_valid(spec)) for n, (spec, req, _d) in doc.items()
               if req or draw(st.booleans())}
        for _ in range(draw(st.integers(0, 2))):
            name = draw(st.sampled_from(names))
            if draw(st.booleans()):
                out.pop(name, None)
            else:
                out[name] = draw(st.one_of(_SCALARS, _valid(doc.get(name, ("int",))[0])))
        return out
    return build()


def _payload(kind: str, data: Any) -> dict[str, Any]:
    fields = data.draw(_fields(MESSAGES[kind]))
    if kind in ("states", "bundle"):
        item = State if kind == "states" else ITEMS["delivery"]
        name = "s" if kind == "states" else "d"
        fields[name] = data.draw(st.lists(st.one_of(_fields(item), _fields(item), _SCALARS),
                                          max_size=3))
    v = data.draw(st.sampled_from([WIRE_VERSION] * 4 + [1, True, float(WIRE_VERSION)]))
    return {"v": v, "kind": kind, **fields}


@FAST
@given(st.sampled_from(["init", "state", "states", "bundle"]), st.data())
def test_what_the_typed_path_accepts_the_check_accepts_as_the_same_message(kind: str,
                                                                           data) -> None:
    payload = msgpack.packb(_payload(kind, data), use_bin_type=True)
    typed = decode_typed(payload, (kind,))
    if typed is None:
        return  # the field-by-field check decides (and words why)
    checked = decode(payload, (kind,))
    assert not isinstance(checked, WireError), checked
    assert typed_kind(typed) == kind
    cls = MESSAGES[kind]
    if kind in ("states", "bundle"):
        name, item_cls = ("s", State) if kind == "states" else ("d", Delivery)
        assert [typed_message(item_cls, x) for x in getattr(typed, name)] == \
               [item_cls.from_map(x) for x in checked[name]]
    else:
        assert typed_message(cls, typed) == cls.from_map(checked)


def _state(**change: Any) -> dict[str, Any]:
    base = {"robot": 1, "seq": 3, "t": 0.06, "z": [0.5] * 5, "q": [0.25] * 5,
            "zdot": [0.0] * 5, "u": [0.0] * 3, "nu": [0.0] * 3, "tw": 1.5e9}
    return {k: v for k, v in {**base, **change}.items() if v is not _ABSENT}


_ABSENT = object()


@pytest.mark.parametrize("change, why", [
    ({"z": [0.5] * 4}, "a vector one short"),
    ({"z": [0.5, 0.5, math.nan, 0.5, 0.5]}, "a NaN"),
    ({"q": [math.inf] * 5}, "an infinity"),
    ({"t": True}, "a bool where a float goes"),
    ({"seq": 3.0}, "a float where an int goes"),
    ({"seq": True}, "a bool where an int goes"),
    ({"tw": None}, "an explicit nil for an optional field"),
    ({"saturated": 1}, "an int where a bool goes"),
    ({"stale": [1, True]}, "a bool in a list of ints"),
    ({"nu": _ABSENT}, "a required field missing"),
    ({"extra_field": 1}, "a field the kind does not know"),
])
def test_the_typed_path_leaves_every_doubtful_state_to_the_check(change, why) -> None:
    payload = encode("state", **_state(**change))
    assert decode_typed(payload, ("state",)) is None, why
    # what the check says of it stands: refused (named), or accepted as the check reads it
    out = parse_samples(payload, 1, 4)
    checked = decode(payload, ("state",))
    if isinstance(checked, WireError):
        assert isinstance(out, WireError) and str(out) == str(checked)
    else:
        assert out == [State.from_map(checked)]
        assert out[0].extra == State.from_map(checked).extra  # eq leaves extra out


def test_a_batch_read_as_structures_has_the_samples_values() -> None:
    """``parse_samples(..., structs=True)``: a ``states`` batch's samples as the one-pass
    check's structures (the emulator and the recorder read a lockstep round so), with
    every value of the :class:`State` each would be; an absent optional field is
    ``msgspec.UNSET`` there, None in the State. A single ``state`` is a State either way,
    and a batch the check refuses is refused the same."""
    import msgspec

    items = [_state(seq=3), _state(seq=4, tw=_ABSENT, saturated=True)]
    payload = encode("states", robot=1, s=items)
    states = parse_samples(payload, 1, 4)
    structs = parse_samples(payload, 1, 4, structs=True)
    assert not isinstance(structs, WireError) and len(structs) == 2
    assert not any(isinstance(x, State) for x in structs)
    for state, x in zip(states, structs, strict=True):
        for name in ("robot", "seq", "t", "z", "q", "zdot", "u", "nu", "saturated", "tw"):
            want = getattr(state, name)
            assert getattr(x, name) == (msgspec.UNSET if want is None else want), name
    assert structs[1].tw is msgspec.UNSET and structs[1].saturated is True
    one = parse_samples(encode("state", **_state()), 1, 4, structs=True)
    assert isinstance(one[0], State)
    bad = encode("states", robot=1, s=[_state(seq=3), _state(seq=5)])
    assert str(parse_samples(bad, 1, 4, structs=True)) == str(parse_samples(bad, 1, 4))


def test_an_unknown_field_still_travels_in_extra() -> None:
    out = parse_samples(encode("state", **_state(extra_field=7)), 1, 4)
    assert not isinstance(out, WireError) and out[0].extra == {"extra_field": 7}


@pytest.mark.parametrize("v", [1, True, 2.0, "2", None])
def test_another_version_is_left_to_the_check_which_names_it(v) -> None:
    payload = msgpack.packb({"v": v, "kind": "state", **_state()}, use_bin_type=True)
    assert decode_typed(payload, ("state",)) is None
    assert isinstance(parse_samples(payload, 1, 4), WireError)


def test_an_integer_where_a_float_goes_is_taken_as_the_check_takes_it() -> None:
    payload = encode("state", **_state(z=[1, 2, 3, 4, 5], t=0))
    typed = decode_typed(payload, ("state",))
    assert typed is not None and typed.z == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert parse_samples(payload, 1, 4) == [State.from_map(decode(payload, ("state",)))]


def test_a_bundle_reads_the_same_both_ways() -> None:
    d = {"robot": 2, "seq": 4, "t": 0.08, "td": 0.58, "z": [0.1] * 5, "zdot": [0.2] * 5,
         "hist": False, "q": [0.3] * 5, "tw": 1000.5}
    fast = encode("bundle", robot=1, t=0.5, tick=True, d=[d, {**d, "seq": 5}])
    slow = encode("bundle", robot=1, t=0.5, tick=True, d=[d, {**d, "seq": 5, "x": 1}])
    assert decode_typed(fast, ("bundle",)) is not None
    assert decode_typed(slow, ("bundle",)) is None  # an unknown field: the check's way
    a, b = read_bundle(fast, 1), read_bundle(slow, 1)
    assert not isinstance(a, WireError) and not isinstance(b, WireError)
    assert a[:2] == b[:2] == (0.5, True)
    # the typed path's deliveries are its structures, with every field of a Delivery
    assert [typed_message(Delivery, x) for x in a[2]] == list(b[2])
    assert all(isinstance(x, Delivery) for x in b[2])
    assert [x.sender for x in a[2]] == [2, 2] and [x.seq for x in a[2]] == [4, 5]
    assert "robot 1" in str(read_bundle(fast, 3))  # another robot's bundle: refused
    bad = encode("bundle", robot=1, t=0.5, tick=True, d=[{**d, "td": math.nan}])
    assert "'td'" in str(read_bundle(bad, 1))  # the check names the field


_VALUES = st.recursive(
    st.one_of(_SCALARS, st.integers(-(2**63), 2**64 - 1), st.floats(width=64)),
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.lists(inner, max_size=5).map(tuple),
                            st.dictionaries(st.text(max_size=5), inner, max_size=5)),
    max_leaves=25)


@FAST
@given(st.dictionaries(st.text(max_size=8), _VALUES, max_size=8))
def test_the_fast_packer_gives_msgpacks_bytes(value) -> None:
    from nhfleet.net.schema_typed import pack

    assert pack(value) == msgpack.packb(value, use_bin_type=True)


def test_every_kind_packs_as_msgpack_would() -> None:
    from nhfleet.net.wire import Bundle, States

    s = State(robot=3, seq=7, t=0.14, z=(0.1, -0.0, 1e300, 2.0, 3.5), q=(0.2,) * 5,
              zdot=(0.0,) * 5, u=(1.0, 2.0, 3.0), nu=(0.5,) * 3, margins=(0.9, 0.8), last=False,
              stale=[1, 2], tw=1.7e9)
    for msg in (s, States(robot=3, s=[s.fields_map()] * 3),
                Bundle(robot=1, t=0.5, tick=True, d=[]),
                State(robot=1, seq=0, t=0.0, z=(0.0,) * 5, q=(0.0,) * 5, zdot=(0.0,) * 5,
                      u=(0.0,) * 3, nu=(0.0,) * 3, extra={"x": msgpack.ExtType(5, b"ab")})):
        assert msg.to_wire() == msgpack.packb(msg.to_map(), use_bin_type=True)
