"""Typed decoders generated from the schema: a payload unpacked and checked in one C pass.

Every process checks every message it hears, and the samples of a round (a ``states``
batch, a bundle's deliveries) are most of what a lockstep fleet decodes: unpacking each map
with :mod:`msgpack` and then testing its fields in Python cost ~16 us per sample here.
`msgspec <https://jcristharif.com/msgspec/>`_ decodes a payload straight into structures
of declared types and checks them as it goes (~3 us per sample), so the schema's table is
turned into msgspec types here, once, and the hot readers (:func:`nhfleet.net.wire.
parse_samples`, :func:`nhfleet.net.wire.parse_bundle`) take that path first.

The typed path accepts only what the field-by-field check of
:func:`nhfleet.net.messages.decode` accepts; whenever it refuses a payload, the caller runs
that check, which alone words the error (and accepts what this path does not know, such
as unknown fields, kept in ``extra``). The two agree on:

* ``v`` is exactly the schema version (an ``int``; ``True`` is not ``1``);
* an ``int`` is an integer that is not a ``bool``; a ``float`` is a finite number (an
  integer where a float goes is taken, as a float); a vector exactly ``n`` of them;
* an optional field is absent or of its type (an explicit nil is refused);
* no field the kind does not know (a map with one goes the field-by-field way).

The other way, :data:`pack` packs a payload.

* :func:`compile_struct` gives a kind's msgspec type; :func:`compile_decoder` a decoder of a
  tuple of kinds (tagged by ``kind``); :func:`compile_typed` the function that fills the
  kind's frozen dataclass from a decoded structure, as :meth:`Message.from_map
  <nhfleet.net.messages.Message.from_map>` does from a checked map.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Literal, Union

import msgspec

__all__ = ["compile_struct", "compile_decoder", "compile_typed", "pack"]

#: (attribute, wire name, spec, required): a row of the schema table of a kind.
Row = tuple[str, str, Any, bool]

#: ``pack(obj) -> bytes``: the payload of a map, byte for byte what
#: ``msgpack.packb(obj, use_bin_type=True)`` gives for the schema's values (maps, lists and
#: tuples, str, bytes, bool, ints, float64, nil; tested), ~4x faster (a round's ``states``
#: of 26 samples: 89 -> 21 us).
pack: Callable[[Any], bytes] = msgspec.msgpack.Encoder().encode

#: A finite float: msgspec compares against the bounds, which a NaN fails too.
_FINITE = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]

_SCALARS: dict[str, Any] = {"int": int, "float": _FINITE, "str": str, "bool": bool,
                            "map": dict, "list": list, "ints": list[int]}


def _type(spec: Any) -> Any:
    if isinstance(spec, int):  # a vector of ``spec`` finite floats (a tuple, as declared)
        return tuple[(_FINITE,) * spec]  # type: ignore[misc]
    return _SCALARS[spec]


def compile_struct(kind: str, rows: Sequence[Row], *, version: int | None,
                   nested: tuple[str, type] | None = None) -> type[msgspec.Struct]:
    """The msgspec type of ``kind``: a payload (``version``: its ``v``, tagged by ``kind``)
    or, with ``version=None``, an element of another kind's list (neither ``v`` nor
    ``kind``). ``nested``: the list field whose elements are of the given type."""
    fields: list[tuple[Any, ...]] = []
    if version is not None:
        fields.append(("v", Literal[version]))  # type: ignore[valid-type]
    for attr, wire, spec, required in rows:
        typ = list[nested[1]] if nested and wire == nested[0] else _type(spec)  # type: ignore[valid-type]
        name = {} if wire == attr else {"name": wire}
        if required:
            fields.append((attr, typ, msgspec.field(**name)) if name else (attr, typ))
        else:  # absent: UNSET (an explicit nil is not of the type, so it is refused)
            fields.append((attr, Union[typ, msgspec.UnsetType],  # noqa: UP007 - a type object
                           msgspec.field(default=msgspec.UNSET, **name)))
    tag = {"tag_field": "kind", "tag": kind} if version is not None else {}
    return msgspec.defstruct(f"{kind}_wire", fields, kw_only=True, forbid_unknown_fields=True,
                             frozen=True, gc=False, **tag)


def compile_decoder(structs: Sequence[type[msgspec.Struct]]) -> msgspec.msgpack.Decoder:
    """A decoder of any of ``structs`` (payload kinds), told apart by ``kind``."""
    typ = structs[0] if len(structs) == 1 else Union[tuple(structs)]  # noqa: UP007
    return msgspec.msgpack.Decoder(typ)


def compile_typed(cls: type, rows: Sequence[Row]) -> Callable[[Any], Any]:
    """``typed(s)``: an instance of the frozen dataclass ``cls`` from a decoded structure of
    its kind (an absent optional field ``None``, no ``extra``: the structure has none)."""
    lines = ["def typed(s):", "    obj = _new(_cls)", "    obj.__dict__.update("]
    for attr, _wire, _spec, required in rows:
        if required:
            lines.append(f"        {attr}=s.{attr},")
        else:
            lines.append(f"        {attr}=None if (v := s.{attr}) is _UNSET else v,")
    lines += ["        extra={})", "    return obj"]
    namespace: dict[str, Any] = {}
    exec("\n".join(lines), {"_new": object.__new__, "_cls": cls, "_UNSET": msgspec.UNSET},
         namespace)  # the source is built from the schema alone
    return namespace["typed"]
