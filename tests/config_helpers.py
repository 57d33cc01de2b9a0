"""The tests' one place to read the shipped scenario files and edit them: as TOML mappings
(:func:`load_toml`, :func:`with_changes`) or as a file (:func:`write_config`)."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def load_toml(name: str) -> dict[str, Any]:
    """``configs/<name>.toml`` as a mapping."""
    return tomllib.loads((CONFIGS / f"{name}.toml").read_text())


def with_changes(data: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """A deep copy of ``data`` with ``table__key=value`` changes (``None`` deletes the key)."""
    out = copy.deepcopy(data)
    for name, value in changes.items():
        table, key = name.split("__")
        if value is None:
            out.setdefault(table, {}).pop(key, None)
        else:
            out.setdefault(table, {})[key] = value
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if not isinstance(v, float) or v == v else "nan"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _dump(data: dict[str, Any]) -> str:
    lines: list[str] = []
    for table, body in data.items():
        lines.append(f"[{table}]")
        for k, v in body.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def write_config(tmp: Path, base: str, name: str | None = None, **tables: dict[str, Any]
                 ) -> Path:
    """A copy of ``configs/<base>.toml`` with the given tables merged in (key by key)."""
    data = load_toml(base)
    for table, values in tables.items():
        data.setdefault(table, {}).update(values)
    path = tmp / f"{name or base}.toml"
    path.write_text(_dump(data))
    return path
