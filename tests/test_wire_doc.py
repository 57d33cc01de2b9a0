"""docs/wire.md and net/messages.py cannot drift: the field tables are the dataclasses'."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from nhfleet.net.wire import (
    ITEMS,
    MESSAGES,
    WIRE_VERSION,
    Bundle,
    Delivery,
    Message,
    State,
    States,
    WireError,
    parse,
    parse_bundle,
    parse_samples,
    schema_markdown,
)

DOC = (Path(__file__).resolve().parents[1] / "docs" / "wire.md").read_text()


def test_field_tables_are_generated_from_the_dataclasses() -> None:
    section = DOC.split("<!-- schema:begin -->\n", 1)[1].split("<!-- schema:end -->", 1)[0]
    assert section == schema_markdown(), "regenerate with: python -m nhfleet.net.wire"


def _prose_table(kind: str) -> set[str]:
    """Field names of the hand-written table that follows **`kind`** in the prose."""
    start = DOC.index(f"**`{kind}`**")
    rows = re.findall(r"^\| `?([a-z_0-9]+)`? \|", DOC[start:].split("\n\n|", 1)[1].split(
        "\n\n", 1)[0], flags=re.M)
    return {r for r in rows if r != "field"}


@pytest.mark.parametrize("cls", [State, Bundle, Delivery])
def test_every_documented_field_is_in_the_dataclass_and_back(cls: type[Message]) -> None:
    documented = _prose_table(cls.KIND)
    in_code = set(cls.fields_doc())
    # the prose table of a delivery groups the copied fields on one row
    if cls is Delivery:
        documented |= {"seq", "t", "z", "zdot", "q", "tw"}
    assert documented == in_code


def test_every_kind_is_documented() -> None:
    for kind in [*MESSAGES, *ITEMS]:
        assert f"`{kind}`" in DOC


@pytest.mark.parametrize("kind", sorted(MESSAGES))
def test_typed_round_trip(kind: str) -> None:
    """Every kind built from its required fields survives to_wire -> parse unchanged."""
    cls = MESSAGES[kind]
    sample = {"int": 1, "float": 0.5, "str": "x", "bool": True, "map": {}, "list": [],
              "ints": [2]}
    kw = {}
    for f, (spec, req, _doc) in cls.fields_doc().items():
        name = f
        value = tuple([0.25] * spec) if isinstance(spec, int) else sample[spec]
        if req or f in ("tw", "q"):
            kw[name] = value
    msg = cls(**kw)
    back = parse(msg.to_wire())
    assert back == msg and back.to_map()["v"] == WIRE_VERSION


def test_a_delivery_names_its_sender_robot_and_lives_only_in_a_bundle() -> None:
    d = Delivery(sender=2, seq=0, t=0.0, td=0.5, z=(0.0,) * 5, zdot=(0.0,) * 5, hist=False)
    item = d.fields_map()
    assert item["robot"] == 2 and "sender" not in item and "v" not in item
    # not a payload of its own
    assert isinstance(parse(d.to_wire()), WireError)
    b = Bundle(robot=1, t=0.5, tick=True, d=[item])
    got = parse_bundle(b.to_wire(), 1)
    assert not isinstance(got, WireError) and got[1] == [d]
    assert isinstance(parse_bundle(b.to_wire(), 2), WireError)  # another robot's bundle


def test_a_bundle_with_a_malformed_delivery_is_refused_naming_it() -> None:
    bad = {"robot": 2, "seq": 0, "t": 0.0, "td": float("nan"), "z": [0.0] * 5,
           "zdot": [0.0] * 5, "hist": False}
    err = parse_bundle(Bundle(robot=1, t=0.0, tick=True, d=[bad]).to_wire(), 1)
    assert isinstance(err, WireError) and "d[0]" in str(err) and "'td'" in str(err)


def test_a_round_of_states_comes_back_sample_by_sample() -> None:
    rows = [State(robot=3, seq=k, t=0.02 * k, z=(0.5,) * 5, q=(0.25,) * 5, zdot=(0.0,) * 5,
                  u=(0.0,) * 3, nu=(0.0,) * 3, tw=1.5e9) for k in (4, 5, 6)]
    batch = States(robot=3, s=[r.fields_map() for r in rows]).to_wire()
    assert parse_samples(batch, 3, 4) == rows
    assert isinstance(parse_samples(batch, 2, 4), WireError)  # on another robot's key
    gap = States(robot=3, s=[rows[0].fields_map(), rows[2].fields_map()]).to_wire()
    assert "consecutive" in str(parse_samples(gap, 3, 4))


def test_a_v1_payload_is_refused_with_a_clear_message() -> None:
    import msgpack

    old = msgpack.packb({"v": 1, "kind": "delivery", "robot": 2, "to": 1, "seq": 0,
                         "t": 0.0, "td": 0.0, "z": [0.0] * 5, "zdot": [0.0] * 5,
                         "hist": False})
    err = parse(old)
    assert isinstance(err, WireError)
    assert "v1" in str(err) and f"v{WIRE_VERSION}" in str(err) and "same nhfleet" in str(err)


def test_unknown_fields_pass_through() -> None:
    s = State(robot=1, seq=0, t=0.0, z=(0.0,) * 5, q=(0.0,) * 5, zdot=(0.0,) * 5,
              u=(0.0,) * 3, nu=(0.0,) * 3, extra={"future_field": 3})
    back = parse(s.to_wire())
    assert isinstance(back, State) and back.extra == {"future_field": 3}


def test_the_packer_gives_the_map_of_the_typed_delivery() -> None:
    from nhfleet.net.wire import DeliveryPacker

    z, zd, q = (0.5, -1.0, 2.0, 0.25, 3.0), (1e-3,) * 5, (1.0, 2.0, 0.5, 0.1, -0.2)
    packer = DeliveryPacker(3, 17, 0.34, z, zd, q, 1.7e9)
    for td in (0.84, 0.85):
        typed = Delivery(sender=3, seq=17, t=0.34, td=td, z=z, zdot=zd, hist=False, q=q,
                         tw=1.7e9)
        assert packer.item(td) == typed.fields_map()


def test_made_equals_the_constructor_and_refuses_what_it_would() -> None:
    from nhfleet.net.wire import State

    fields = dict(robot=3, seq=7, t=0.14, z=(0.1,) * 5, q=(0.2,) * 5, zdot=(0.0,) * 5,
                  u=(1.0, 2.0, 3.0), nu=(0.5,) * 3, margins=(0.9, 0.8), last=False)
    made, built = State.made(**fields), State(**fields)
    assert made == built
    assert made.fields_map() == built.fields_map() and made.to_wire() == built.to_wire()
    assert made.stale is None and made.extra == {}
    with pytest.raises(TypeError, match="no field 'zz'"):
        State.made(**fields, zz=1)
    with pytest.raises(TypeError, match="needs 'robot'"):
        State.made(**{k: v for k, v in fields.items() if k != "robot"})


def test_a_bundle_of_packed_deliveries_is_the_bundle_byte_for_byte() -> None:
    from nhfleet.net.wire import DeliveryPacker

    z, zd, q = (0.5, -1.0, 2.0, 0.25, 3.0), (1e-3,) * 5, (1.0, 2.0, 0.5, 0.1, -0.2)
    packers = [DeliveryPacker(j, 17 + j, 0.34, z, zd, q if j % 2 else None, 1.7e9)
               for j in range(1, 4)]
    for count in (0, 1, 3, 20):  # the list's header: one byte up to 15 items, three past
        tds = [0.84 + 0.02 * (n % 3) for n in range(count)]
        picks = [packers[n % 3] for n in range(count)]
        spliced = Bundle.spliced(4, 0.9, True,
                                 [p.packed(td) for p, td in zip(picks, tds, strict=True)])
        maps = [p.item(td) for p, td in zip(picks, tds, strict=True)]
        assert spliced == Bundle(robot=4, t=0.9, tick=True, d=maps).to_wire()
        got = parse_bundle(spliced, 4)
        assert not isinstance(got, WireError) and len(got[1]) == count
