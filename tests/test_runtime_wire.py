"""The wire format and key space (net.wire): the public contract of docs/wire.md."""

from __future__ import annotations

import random

import msgpack
import pytest

from net.wire import WIRE_VERSION, Keys, WireError, decode, encode, parse_robot_key


def _state(**over):
    fields = dict(robot=2, seq=7, t=0.14, z=[0.1] * 5, q=[0.2] * 5, zdot=[0.0] * 5,
                  u=[1.0, 2.0, 3.0], nu=[0.5] * 3)
    fields.update(over)
    return fields


def test_keys_are_per_robot_under_the_prefix():
    k = Keys("fleetA")
    assert k.state(3) == "fleetA/robot/3/state"
    assert k.inbox(2, 1) == "fleetA/robot/2/inbox/1"
    assert k.clock(4) == "fleetA/robot/4/clock"
    assert k.status(1) == "fleetA/robot/1/status"
    assert k.alive(1) == "fleetA/robot/1/alive"
    assert k.everything == "fleetA/**"
    assert parse_robot_key("fleetA", k.inbox(2, 1)) == (2, "inbox", 1)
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
    (encode("grant", robot=1, t=1.0, expect=[1, 2]), "'expect' is malformed"),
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
