"""Per-kind functions generated from the schema: a fast acceptance test and a builder.

:func:`nhfleet.net.messages.decode` checks every field of every payload, and every
process decodes every message it hears (an agent a bundle per period, the emulator a
state per robot-period, the recorder every sample). The generic check walks a table and
calls a predicate per field and per float; written out per kind, as :mod:`dataclasses`
writes ``__init__``, the same test is one function of inline type tests, ~5x faster.

* :func:`compile_accepts` gives ``accepts(msg) -> bool``: true only if the generic check
  would pass (exact built-in types, finite floats, vectors of the right length). False
  means "not sure": the caller runs the generic check, which alone words the error (or
  accepts what the fast test does not know, such as an integer where a float goes).
* :func:`compile_builder` gives ``build(msg) -> instance``: :meth:`Message.from_map
  <nhfleet.net.messages.Message.from_map>` for one kind (the same attributes, vectors as
  tuples, unknown wire fields in ``extra`` in their order).
* :func:`compile_maker` gives ``made(**fields) -> instance``: :meth:`Message.made
  <nhfleet.net.messages.Message.made>`, whose signature refuses an unknown or a missing
  field as ``__init__`` does.
* :func:`compile_fields_map` gives ``fields_map(obj) -> dict``: :meth:`Message.fields_map
  <nhfleet.net.messages.Message.fields_map>` (``extra`` first, absent optionals left out,
  the schema's order).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["compile_accepts", "compile_builder", "compile_maker", "compile_fields_map"]

#: (attribute, wire name, spec, required): a row of the schema table of a kind.
Row = tuple[str, str, Any, bool]

_MISSING = object()
_FLOAT_ONLY = frozenset({float})
_INT_ONLY = frozenset({int})


def _vector_ok(value: Any, n: int) -> bool:
    """Exactly ``n`` floats, all finite (the common case of a vector; else "not sure").

    The sum of finite floats overflows only past 1e308: then this says "not sure" and the
    generic check decides.
    """
    return ((type(value) is list or type(value) is tuple) and len(value) == n
            and _FLOAT_ONLY.issuperset(map(type, value)) and math.isfinite(sum(value)))


def _test(spec: Any) -> str:
    """The inline test of a present value ``v`` of this spec (true: certainly valid)."""
    if isinstance(spec, int):
        return f"_vector_ok(v, {spec})"
    return {
        "int": "type(v) is int",
        "float": "(type(v) is float and v - v == 0.0)",
        "str": "type(v) is str",
        "bool": "type(v) is bool",
        "map": "type(v) is dict",
        "list": "(type(v) is list or type(v) is tuple)",
        "ints": "((type(v) is list or type(v) is tuple) and _INT_ONLY.issuperset(map(type, v)))",
    }[spec]


def _compile(name: str, lines: list[str], env: dict[str, Any]) -> Callable[..., Any]:
    namespace: dict[str, Any] = {}
    exec("\n".join(lines), env, namespace)  # the source is built from the schema alone
    return namespace[name]


def compile_accepts(rows: Sequence[Row]) -> Callable[[dict[str, Any]], bool]:
    """``accepts(msg)``: true only if every field of ``rows`` passes the generic check."""
    lines = ["def accepts(msg):", "    get = msg.get"]
    for _attr, wire, spec, required in rows:
        lines.append(f"    v = get({wire!r}, _MISSING)")
        if required:
            lines.append(f"    if v is _MISSING or not {_test(spec)}:")
        else:
            lines.append(f"    if v is not _MISSING and not {_test(spec)}:")
        lines.append("        return False")
    lines.append("    return True")
    env = {"_MISSING": _MISSING, "_vector_ok": _vector_ok, "_INT_ONLY": _INT_ONLY}
    return _compile("accepts", lines, env)


def compile_builder(cls: type, rows: Sequence[Row], known: frozenset[str]
                    ) -> Callable[[dict[str, Any]], Any]:
    """``build(msg)``: an instance of the frozen dataclass ``cls`` from a checked map,
    filled without running its ``__init__`` (the fields are checked already)."""
    lines = ["def build(msg):", "    get = msg.get", "    obj = _new(_cls)",
             "    extra = {k: msg[k] for k in msg if k not in _known} "
             "if len(msg.keys() - _known) else {}",
             "    obj.__dict__.update("]
    for attr, wire, spec, _required in rows:
        if isinstance(spec, int):  # a vector: a tuple, as the dataclass declares it
            lines.append(f"        {attr}=None if (v := get({wire!r})) is None else tuple(v),")
        else:
            lines.append(f"        {attr}=get({wire!r}),")
    lines += ["        extra=extra)", "    return obj"]
    return _compile("build", lines, {"_new": object.__new__, "_cls": cls, "_known": known})


def compile_maker(cls: type, rows: Sequence[Row]) -> Callable[..., Any]:
    """``made(**fields)``: an instance of ``cls`` of fields of their types by construction
    (keyword-only; the required ones without a default, the optional ones ``None``)."""
    params = [a for a, _w, _s, req in rows if req] + [f"{a}=None" for a, _w, _s, req in rows
                                                      if not req]
    lines = [f"def made(*, {', '.join(params)}):" if params else "def made():",
             "    obj = _new(_cls)",
             "    obj.__dict__.update(" + "".join(f"{a}={a}, " for a, *_ in rows) + "extra={})",
             "    return obj"]
    return _compile("made", lines, {"_new": object.__new__, "_cls": cls})


def compile_fields_map(rows: Sequence[Row]) -> Callable[[Any], dict[str, Any]]:
    """``fields_map(obj)``: ``obj``'s wire fields, ``extra`` first, absent optionals left out."""
    lines = ["def fields_map(obj):", "    d = obj.__dict__", "    extra = d['extra']",
             "    out = dict(extra) if extra else {}"]
    for attr, wire, _spec, _required in rows:
        lines += [f"    v = d[{attr!r}]", "    if v is not None:", f"        out[{wire!r}] = v"]
    lines.append("    return out")
    return _compile("fields_map", lines, {})
