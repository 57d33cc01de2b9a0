"""The wire format and key space (nhfleet.net.wire): the public contract of docs/wire.md."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest
from nhfleet.net.wire import WIRE_VERSION, Keys, WireError, decode, encode, parse_robot_key


def _state(**over):
    fields = dict(robot=2, seq=7, t=0.14, z=[0.1] * 5, q=[0.2] * 5, zdot=[0.0] * 5,
                  u=[1.0, 2.0, 3.0], nu=[0.5] * 3)
    fields.update(over)
    return fields


def test_keys_are_per_robot_under_the_prefix():
    k = Keys("fleetA")
    assert k.state(3) == "fleetA/robot/3/state"
    assert k.inbox(2) == "fleetA/robot/2/inbox"
    assert k.clock(4) == "fleetA/robot/4/clock"
    assert k.status(1) == "fleetA/robot/1/status"
    assert k.alive(1) == "fleetA/robot/1/alive"
    assert k.everything == "fleetA/**"
    assert parse_robot_key("fleetA", k.inbox(2)) == (2, "inbox", None)
    assert parse_robot_key("fleetA", k.state(3)) == (3, "state", None)
    assert parse_robot_key("fleetA", "fleetB/robot/3/state") is None
    assert parse_robot_key("fleetA", "fleetA/robot/x/state") is None


@pytest.mark.parametrize("bad", ["", "a//b", "a/*", "a/**", "a/b/", "a b", "a/$*"])
def test_prefix_without_wildcards_or_empty_chunks(bad):
    with pytest.raises(ValueError, match="key prefix"):
        Keys(bad)


def test_round_trip_with_plain_msgpack():
    payload = encode("state", **_state())
    plain = msgpack.unpackb(payload)  # what a stock subscriber does
    assert plain["v"] == WIRE_VERSION and plain["kind"] == "state"
    assert plain["robot"] == 2 and plain["seq"] == 7 and plain["z"] == [0.1] * 5
    msg = decode(payload)
    assert not isinstance(msg, WireError) and msg == plain


def test_floats_travel_as_exact_doubles():
    x = 0.1 + 0.2
    msg = decode(encode("state", **_state(t=x, z=[x, 1e-300, -2.5, 3.0, 1 / 3])))
    assert msg["t"] == x and msg["z"][4] == 1 / 3 and msg["z"][1] == 1e-300


@pytest.mark.parametrize("payload, why", [
    (b"\xc1", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "not a msgpack map"),
    (msgpack.packb({"v": 99, "kind": "state"}), "foreign schema"),
    (msgpack.packb({"kind": "state"}), "foreign schema"),
    (msgpack.packb({"v": WIRE_VERSION, "kind": "hello"}), "unknown kind"),
    (encode("state", **_state(z=[1.0] * 4)), "'z' is malformed"),
    (encode("state", **_state(seq="7")), "'seq' is malformed"),
    (encode("state", **_state(t=float("nan"))), "'t' is malformed"),
    (encode("state", **_state(robot=True)), "'robot' is malformed"),
    (encode("bundle", robot=1, t=1.0, tick=True, d={"1": 2}), "'d' is malformed"),
    (encode("bundle", robot=1, t=1.0, tick=True, d=[[1, 2]]), "d[0] is not a map"),
    (encode("states", robot=1, s=[{"robot": 1}]), "states element s[0]"),
    (msgpack.packb({"v": 1, "kind": "state"}), "older nhfleet"),
])
def test_malformed_payloads_are_reported_not_raised(payload, why):
    out = decode(payload)
    assert isinstance(out, WireError)
    assert why in str(out)


def test_missing_field_is_named():
    fields = _state()
    del fields["zdot"]
    out = decode(encode("state", **fields))
    assert isinstance(out, WireError) and "'zdot'" in str(out)


def test_unexpected_kind_is_refused_where_not_expected():
    out = decode(encode("stop"), ("state",))
    assert isinstance(out, WireError) and "unexpected kind" in str(out)


def test_decode_never_raises_on_random_bytes():
    rng = random.Random(1)
    good = encode("state", **_state())
    for _ in range(3000):
        n = rng.randrange(0, 80)
        junk = bytes(rng.randrange(256) for _ in range(n))
        assert isinstance(decode(junk), WireError | dict)
        # and corrupted valid payloads
        b = bytearray(good)
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        out = decode(bytes(b))
        assert isinstance(out, WireError | dict)


# ---------------------------------------------------------------- robustness of decode

@pytest.mark.parametrize("kind", [[1], {"a": 1}, 3, None, b"state", 1.5])
def test_a_kind_of_the_wrong_type_is_malformed_not_a_crash(kind):
    # a list or map kind is unhashable: the lookup in the schema table used to raise
    out = decode(msgpack.packb({"v": WIRE_VERSION, "kind": kind}))
    assert isinstance(out, WireError) and "unknown kind" in str(out)


@pytest.mark.parametrize("v", [True, 1.0, "1", [1], None])
def test_only_the_integer_1_is_schema_version_1(v):
    out = decode(msgpack.packb({"v": v, "kind": "state", **_state()}))
    assert isinstance(out, WireError) and "foreign schema" in str(out)


_NONFINITE = [float("nan"), float("inf"), -float("inf")]


@pytest.mark.parametrize("field, size", [("z", 5), ("q", 5), ("zdot", 5), ("u", 3),
                                         ("nu", 3), ("margins", 2)])
@pytest.mark.parametrize("bad", _NONFINITE)
def test_non_finite_vectors_are_malformed(field, size, bad):
    vec = [0.5] * size
    vec[size // 2] = bad
    fields = _state(margins=[0.5, 0.5])
    fields[field] = vec
    out = decode(encode("state", **fields))
    assert isinstance(out, WireError) and f"'{field}' is malformed" in str(out)


@pytest.mark.parametrize("kind, fields, name", [
    ("state", _state(tw=float("nan")), "tw"),
    ("state", _state(tw=float("inf")), "tw"),
    ("init", dict(robot=1, seq=-1, t=0.0, z=[0.0] * 5, q=[0.0] * 5, tw=-float("inf")), "tw"),
    ("delivery", dict(robot=1, seq=0, t=0.0, td=float("inf"), z=[0.0] * 5,
                      zdot=[0.0] * 5, hist=False), "td"),
    ("delivery", dict(robot=1, seq=0, t=0.0, td=0.5, z=[0.0] * 5,
                      zdot=[0.0] * 4 + [float("nan")], hist=False), "zdot"),
    ("go", dict(robot=1, clock="realtime", t0_wall=float("nan"), time_scale=1.0), "t0_wall"),
    ("state", _state(saturated="no"), "saturated"),
    ("state", _state(saturated=1), "saturated"),
    ("state", _state(last=0), "last"),
    ("delivery", dict(robot=1, seq=0, t=0.0, td=0.5, z=[0.0] * 5, zdot=[0.0] * 5,
                      hist="false"), "hist"),
    ("state", _state(chart=True), "chart"),
    ("status", dict(state="recording", t="soon"), "t"),
    ("netstats", dict(final=True, totals=[1, 2]), "totals"),
])
def test_fields_must_have_their_type_and_be_finite(kind, fields, name):
    if kind == "delivery":  # an element of a bundle, never a payload of its own
        kind, fields = "bundle", dict(robot=2, t=0.0, tick=True, d=[fields])
    out = decode(encode(kind, **fields))
    assert isinstance(out, WireError) and f"'{name}' is malformed" in str(out)


def test_integers_are_finite_numbers_even_the_largest_msgpack_has():
    assert isinstance(decode(encode("state", **_state(t=2 ** 64 - 1, z=[-2 ** 63] * 5))), dict)
    assert isinstance(decode(encode("state", **_state(saturated=False, last=True, tw=1.0,
                                                      margins=[1, 0.5], chart=1))), dict)


@pytest.mark.parametrize("key", [
    "p/robot/01/state", "p/robot/+1/state", "p/robot/1_0/state", "p/robot/-1/state",
    "p/robot/0/state", "p/robot/ 1/state", "p/robot/\u0661/state", "p/robot/1/inbox/02",
    "p/robot/1/inbox/+2", "p/robot/1//", "p/robot/1/", "p/robot/1/state/2/3",
    "p/robot//state", "p/robot/1\n/state",
])
def test_robot_numbers_in_keys_are_canonical(key):
    assert parse_robot_key("p", key) is None


def test_canonical_robot_numbers_parse():
    assert parse_robot_key("p", "p/robot/10/state") == (10, "state", None)
    assert parse_robot_key("p", "p/robot/3/inbox/12") == (3, "inbox", 12)


# A structured fuzz test (hypothesis is not installed): random nested msgpack maps built
# from valid messages of every kind with fields dropped, retyped and made non-finite. The
# oracle below is written independently of nhfleet.net.wire: whatever decode accepts must
# satisfy it.

_SCHEMA = {
    "init": {"robot": "i", "seq": "i", "t": "f", "z": 5, "q": 5},
    "state": {"robot": "i", "seq": "i", "t": "f", "z": 5, "q": 5, "zdot": 5, "u": 3,
              "nu": 3},
    "bundle": {"robot": "i", "t": "f", "tick": "b", "d": "l"},
    "states": {"robot": "i", "s": "l"},
    "start": {"robot": "i", "clock": "s"},
    "go": {"robot": "i", "clock": "s", "t0_wall": "f", "time_scale": "f"},
    "stop": {},
    "status": {"state": "s"},
    "netstats": {"final": "b"},
}
_EXTRA = {"state": {"margins": 2, "saturated": "b", "last": "b", "chart": "i", "tw": "f"},
          "init": {"tw": "f"}}


def _finite_number(x) -> bool:
    if type(x) is bool or not isinstance(x, int | float):
        return False
    try:
        return x == x and abs(float(x)) != float("inf")
    except OverflowError:
        return False


def _fits(want, x) -> bool:
    if want == "i":
        return type(x) is int
    if want == "f":
        return _finite_number(x)
    if want == "s":
        return type(x) is str
    if want == "b":
        return type(x) is bool
    if want == "m":
        return type(x) is dict
    if want == "l":  # a bundle's deliveries, a round's states: maps (checked apart)
        return isinstance(x, list) and all(type(e) is dict for e in x)
    return isinstance(x, list) and len(x) == want and all(_finite_number(e) for e in x)


def _valid_value(rng, want):
    if want == "i":
        return int(rng.integers(-3, 20))
    if want == "f":
        return float(rng.normal())
    if want == "s":
        return "lockstep"
    if want == "b":
        return bool(rng.integers(2))
    if want == "m":
        return {"1": 2}
    if want == "l":
        return []
    return [float(x) for x in rng.normal(size=want)]


def _junk_value(rng, depth=0):
    pick = int(rng.integers(14))
    if pick == 0:
        return None
    if pick == 1:
        return bool(rng.integers(2))
    if pick == 2:
        return int(rng.integers(-2 ** 62, 2 ** 62))
    if pick == 3:
        return [2 ** 64 - 1, -2 ** 63][int(rng.integers(2))]
    if pick == 4:
        return [float("nan"), float("inf"), -float("inf"), 1e308, -0.0][int(rng.integers(5))]
    if pick == 5:
        return float(rng.normal())
    if pick == 6:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2000, size=rng.integers(0, 6)))
    if pick == 7:
        return bytes(rng.integers(0, 256, size=rng.integers(0, 6), dtype=np.uint8))
    if pick in (8, 9) and depth < 3:
        n = int(rng.integers(0, 7))
        return [_junk_value(rng, depth + 1) for _ in range(n)]
    if pick == 10 and depth < 3:
        return {str(k): _junk_value(rng, depth + 1) for k in range(int(rng.integers(0, 4)))}
    if pick == 11 and depth < 3:  # non-string keys
        return {int(k): _junk_value(rng, depth + 1) for k in range(int(rng.integers(0, 3)))}
    if pick == 12:  # a vector with one bad element
        vec = [float(x) for x in rng.normal(size=int(rng.choice([2, 3, 5])))]
        vec[int(rng.integers(len(vec)))] = _junk_value(rng, 3)
        return vec
    return [float(x) for x in rng.normal(size=int(rng.integers(0, 7)))]


def _fuzz_message(rng):
    kind = list(_SCHEMA)[int(rng.integers(len(_SCHEMA)))]
    fields = {**_SCHEMA[kind], **_EXTRA.get(kind, {})}
    msg = {"v": WIRE_VERSION, "kind": kind,
           **{k: _valid_value(rng, w) for k, w in fields.items()}}
    for _ in range(int(rng.integers(0, 4))):
        if not msg:
            break
        name = list(msg)[int(rng.integers(len(msg)))]
        action = int(rng.integers(3))
        if action == 0:
            del msg[name]
        else:
            msg[name] = _junk_value(rng)
    if rng.random() < 0.1:
        msg["kind"] = _junk_value(rng)
    if rng.random() < 0.1:
        msg["v"] = [True, 2.0, 1, "2", [2], None][int(rng.integers(6))]
    return msg


def test_decode_is_total_on_structured_random_maps():
    rng = np.random.default_rng(20261213)
    accepted = refused = 0
    for _ in range(4000):
        msg = _fuzz_message(rng)
        payload = msgpack.packb(msg, use_bin_type=True)
        out = decode(payload)
        assert isinstance(out, WireError | dict), msg
        if isinstance(out, WireError):
            refused += 1
            continue
        accepted += 1
        assert type(out["v"]) is int and out["v"] == WIRE_VERSION, msg
        kind = out["kind"]
        assert type(kind) is str and kind in _SCHEMA, msg
        for name, want in _SCHEMA[kind].items():
            assert name in out and _fits(want, out[name]), (name, msg)
        for name, want in _EXTRA.get(kind, {}).items():
            assert name not in out or _fits(want, out[name]), (name, msg)
        for kinds in (("state",), ("status", "netstats")):  # the filter never raises either
            assert isinstance(decode(payload, kinds), WireError | dict)
    assert accepted > 300 and refused > 1500  # both sides of every check were exercised
