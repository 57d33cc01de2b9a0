"""docs/wire.md and net/wire.py cannot drift: the field tables are the dataclasses'."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from nhfleet.net.wire import (
    MESSAGES,
    WIRE_VERSION,
    Delivery,
    Message,
    State,
    parse,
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


@pytest.mark.parametrize("cls", [State, Delivery])
def test_every_documented_field_is_in_the_dataclass_and_back(cls: type[Message]) -> None:
    documented = _prose_table(cls.KIND)
    in_code = set(cls.fields_doc())
    # the prose table of a delivery groups the copied fields on one row
    if cls is Delivery:
        documented |= {"seq", "t", "z", "zdot", "q", "tw"}
    assert documented == in_code


def test_every_kind_is_documented() -> None:
    for kind in MESSAGES:
        assert f"`{kind}`" in DOC


@pytest.mark.parametrize("kind", sorted(MESSAGES))
def test_typed_round_trip(kind: str) -> None:
    """Every kind built from its required fields survives to_wire -> parse unchanged."""
    cls = MESSAGES[kind]
    sample = {"int": 1, "float": 0.5, "str": "x", "bool": True, "map": {}, "list": [],
              "ints": [2]}
    kw = {}
    for f, (spec, req, _doc) in cls.fields_doc().items():
        name = {"robot": "sender", "to": "receiver"}.get(f, f) if cls is Delivery else f
        value = tuple([0.25] * spec) if isinstance(spec, int) else sample[spec]
        if req or f in ("tw", "q"):
            kw[name] = value
    msg = cls(**kw)
    back = parse(msg.to_wire())
    assert back == msg and back.to_map()["v"] == WIRE_VERSION


def test_a_delivery_names_sender_and_receiver_as_schema_v1_does() -> None:
    d = Delivery(sender=2, receiver=1, seq=0, t=0.0, td=0.5, z=(0.0,) * 5, zdot=(0.0,) * 5,
                 hist=False)
    wire = d.to_map()
    assert wire["robot"] == 2 and wire["to"] == 1 and "sender" not in wire


def test_unknown_fields_pass_through() -> None:
    s = State(robot=1, seq=0, t=0.0, z=(0.0,) * 5, q=(0.0,) * 5, zdot=(0.0,) * 5,
              u=(0.0,) * 3, nu=(0.0,) * 3, extra={"future_field": 3})
    back = parse(s.to_wire())
    assert isinstance(back, State) and back.extra == {"future_field": 3}


def test_the_packer_gives_the_bytes_of_the_typed_delivery() -> None:
    from nhfleet.net.wire import DeliveryPacker

    z, zd, q = (0.5, -1.0, 2.0, 0.25, 3.0), (1e-3,) * 5, (1.0, 2.0, 0.5, 0.1, -0.2)
    packer = DeliveryPacker(3, 17, 0.34, z, zd, q, 1.7e9)
    for receiver, td in ((1, 0.84), (2, 0.85)):
        typed = Delivery(sender=3, receiver=receiver, seq=17, t=0.34, td=td, z=z, zdot=zd,
                         hist=False, q=q, tw=1.7e9)
        assert packer.pack(receiver, td) == typed.to_wire()
