"""Reading the shipped scenario files as TOML mappings and editing them for a test."""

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
