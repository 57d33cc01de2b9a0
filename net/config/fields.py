"""The one reader of configuration fields: typed values, messages that name the field.

Every table of a scenario file (``[scenario]`` ... ``[runtime]``, ``[network]``,
``[[network.outages]]``) is read through a :class:`Table`, so a bad value is reported the
same way everywhere: ``<file>: [table] field: what is wrong and what to write instead``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from nhfleet.agents.errors import ConfigError
from nhfleet.net.checks import is_real
from numpy.typing import NDArray

__all__ = ["Table", "config_error", "endpoint_problem", "ENDPOINT_PROTOCOLS"]

Array = NDArray[np.float64]


#: Zenoh's link protocols; those of the first set take ``host:port``.
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
ENDPOINT_PROTOCOLS = (*_HOST_PORT_PROTOCOLS, "unixsock-stream", "unixpipe", "serial", "vsock")
_ENDPOINT_EXAMPLE = "tcp/127.0.0.1:7447"


def endpoint_problem(text: object) -> str | None:
    """What is wrong with a Zenoh endpoint such as ``tcp/127.0.0.1:7447`` (None: nothing).

    The protocol must be one Zenoh knows; an IP protocol's address is ``host:port`` with
    the port in 1..65535 (an IPv6 host in brackets). Zenoh's ``#`` and ``?`` suffixes
    (interface, options) are left to Zenoh.
    """
    if not isinstance(text, str):
        return f"an endpoint is a string like '{_ENDPOINT_EXAMPLE}', got {text!r}"
    proto, sep, address = text.partition("/")
    if not sep or not address:
        return f"{text!r} is not an endpoint: write protocol/address, e.g. '{_ENDPOINT_EXAMPLE}'"
    if proto not in ENDPOINT_PROTOCOLS:
        return f"{text!r}: unknown protocol {proto!r}; use one of {', '.join(ENDPOINT_PROTOCOLS)}"
    if proto not in _HOST_PORT_PROTOCOLS:
        return None
    hostport = address.split("#", 1)[0].split("?", 1)[0]
    host, colon, port = hostport.rpartition(":")
    if not colon or not host or host in ("[]",) or ("]" in host) != host.startswith("["):
        return f"{text!r}: the address must be host:port, e.g. '{_ENDPOINT_EXAMPLE}'"
    if not (port.isdigit() and 1 <= int(port) <= 65535):
        return f"{text!r}: the port must be a number in 1..65535, got {port!r}"
    return None


def config_error(source: str, where: str, msg: str) -> ConfigError:
    """``ConfigError("<source>: <where>: <msg>")``."""
    return ConfigError(f"{source}: {where}: {msg}")


class Table:
    """One table of a configuration document.

    Parameters
    ----------
    source : str
        How messages name the document (usually its path).
    label : str
        How messages name the table, e.g. ``[network]`` or ``[[network.outages]] #2``.
    data : dict
        The table's parsed TOML content.
    """

    def __init__(self, source: str, label: str, data: Any) -> None:
        if not isinstance(data, dict):
            raise config_error(source, label, "must be a table")
        self.source, self.label, self.data = source, label, data

    @classmethod
    def of(cls, source: str, document: dict[str, Any], name: str) -> Table:
        """Table ``[name]`` of ``document`` (an empty one if absent)."""
        return cls(source, f"[{name}]", document.get(name, {}))

    def sub(self, name: str, label: str | None = None) -> Table:
        """A nested table, e.g. ``[network.gilbert_elliott]``."""
        inner = self.label.strip("[]")
        return Table(self.source, label or f"[{inner}.{name}]", self.data.get(name, {}))

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def where(self, key: str) -> str:
        """The field's name in messages: ``[table] key``."""
        return f"{self.label} {key}"

    def error(self, key: str | None, msg: str) -> ConfigError:
        """A :class:`ConfigError` naming the source, this table and ``key``."""
        return config_error(self.source, self.label if key is None else self.where(key), msg)

    def refuse_unknown(self, known: set[str]) -> None:
        """Refuse a field that is not in ``known`` (a typo would be silently ignored)."""
        unknown = sorted(set(self.data) - known)
        if unknown:
            raise self.error(unknown[0], f"unknown field; known: {sorted(known)}")

    def number(
        self, key: str, default: float | None = None, *, positive: bool = False,
        nonneg: bool = False, lo: float | None = None, hi: float | None = None,
        finite: bool = True,
    ) -> float:
        """A real number (an int or a float, never a bool), checked against the bounds."""
        if key not in self.data:
            if default is None:
                raise self.error(key, "is required")
            return default
        value = self.data[key]
        ok = is_real(value) if finite else (
            isinstance(value, int | float) and not isinstance(value, bool))
        if not ok:
            what = "a finite number" if finite else "a number"
            raise self.error(key, f"must be {what}, got {value!r}")
        value = float(value)
        if positive and not value > 0:
            raise self.error(key, f"must be a positive finite number, got {value}")
        if nonneg and not value >= 0:
            raise self.error(key, f"must be >= 0, got {value}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(key, f"must be in [{lo}, {hi}], got {value}")
        return value

    def integer(self, key: str, default: int | None = None, *, lo: int | None = None,
                hi: int | None = None) -> int:
        """An integer (a float with an integral value is accepted, a bool is not)."""
        if key not in self.data:
            if default is None:
                raise self.error(key, "is required")
            return default
        value = self.data[key]
        if not is_real(value) or float(value) != int(value):
            raise self.error(key, f"must be an integer, got {value!r}")
        value = int(value)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            shown = f"{lo if lo is not None else ''}..{hi if hi is not None else ''}"
            raise self.error(key, f"must be in {shown}, got {value}")
        return value

    def string(self, key: str, default: str | None = None,
               choices: tuple[str, ...] | None = None) -> str:
        """A string, optionally one of ``choices``."""
        if key not in self.data:
            if default is None:
                raise self.error(key, "is required")
            return default
        value = self.data[key]
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {choices}, got {value!r}")
        return value

    def boolean(self, key: str, default: bool) -> bool:
        """``true`` or ``false``."""
        value = self.data.get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def matrix(self, key: str, shape: tuple[int | None, ...]) -> Array:
        """A rectangular array of finite numbers of ``shape`` (``None``: any length)."""
        if key not in self.data:
            raise self.error(key, "is required")
        try:
            arr = np.asarray(self.data[key], dtype=float)
        except (TypeError, ValueError):
            raise self.error(key, "must be a rectangular array of numbers") from None
        fits = arr.ndim == len(shape) and all(
            want is None or got == want for got, want in zip(arr.shape, shape, strict=True)
        )
        if not fits:
            shown = " x ".join("N" if s is None else str(s) for s in shape)
            raise self.error(key, f"must be {shown} (got shape {arr.shape})")
        if not np.all(np.isfinite(arr)):
            raise self.error(key, "has a non-finite entry")
        return arr

    def per_robot(self, key: str, n: int, width: int | None = None) -> Array:
        """A per-robot array: ``n`` rows (of ``width``), or one value/row given for all."""
        if width is None:
            value = self.data[key]
            if is_real(value):
                return np.full(n, float(value))
            self._robots_fit(key, n, 1)
            return self.matrix(key, (n,))
        arr = np.asarray(self.data[key], dtype=object)
        if arr.ndim == 1 and len(arr) == width and all(is_real(x) for x in arr):
            return np.tile(np.asarray(arr, dtype=float), (n, 1))
        self._robots_fit(key, n, 2, width)
        return self.matrix(key, (n, width))

    def _robots_fit(self, key: str, n: int, ndim: int, width: int | None = None) -> None:
        """A per-robot array of the right rank whose robot count is not the fleet's: said
        as such (the fleet's size comes from ``[graph]``, and a change there is what
        usually leaves a per-robot list of another length)."""
        try:
            arr = np.asarray(self.data[key], dtype=float)
        except (TypeError, ValueError):
            return  # not rectangular numbers: matrix() says so
        if arr.ndim != ndim or (width is not None and arr.shape[1] != width) \
                or arr.shape[0] == n:
            return
        one = "one number" if width is None else f"one row of {width}"
        raise self.error(key, f"has {arr.shape[0]} entries for a fleet of {n} robot"
                         f"{'s' if n != 1 else ''} (its size from [graph]): give {n}, one "
                         f"per robot, or {one} for all")

    def endpoints(self, key: str, default: tuple[str, ...]) -> tuple[str, ...]:
        """Zenoh endpoints: a string or a non-empty list of ``proto/address`` strings."""
        if key not in self.data:
            return default
        v = self.data[key]
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list) or not v:
            raise self.error(key, "must be a list of Zenoh endpoints like "
                             f"'{_ENDPOINT_EXAMPLE}', got {v!r}")
        for e in v:
            problem = endpoint_problem(e)
            if problem is not None:
                raise self.error(key, problem)
        return tuple(v)
