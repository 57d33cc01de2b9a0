"""Small checks every layer shares: finite numbers, integers, and a log of bad input.

A leaf module (standard library only), so the configuration, the wire contract and the
processes apply one rule: a number is a finite ``int`` or ``float`` and never a ``bool``.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["is_real", "is_int", "real_or", "MalformedLog"]


def is_real(value: Any) -> bool:
    """A finite int or float (``bool`` is not a number here)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a double
        return False


def is_int(value: Any) -> bool:
    """An ``int`` that is not a ``bool``."""
    return isinstance(value, int) and not isinstance(value, bool)


def real_or(value: Any, default: float) -> float:
    """``float(value)`` if it is a finite real number (not a bool), else ``default``."""
    return float(value) if is_real(value) else default


class MalformedLog:
    """Counts the messages a process dropped and keeps the first few, for its status.

    Parameters
    ----------
    keep : int
        How many example descriptions to keep (the count goes on).
    """

    def __init__(self, keep: int = 10) -> None:
        self.count = 0
        self.examples: list[str] = []
        self.keep = keep

    def __call__(self, what: str) -> None:
        """Count one dropped message, described by ``what``."""
        self.count += 1
        if len(self.examples) < self.keep:
            self.examples.append(what[:200])
