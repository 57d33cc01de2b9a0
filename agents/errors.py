"""Every exception of nhfleet, in one leaf module (it imports nothing of the project).

A caller can catch a whole family (``except NhfleetError``) or one kind; each message
names what was wrong and how to fix it.
"""

from __future__ import annotations

__all__ = [
    "NhfleetError",
    "SingularStateError",
    "AssumptionError",
    "ConfigError",
    "RunFileError",
    "WireError",
    "StopRequested",
    "ConnectError",
]


class NhfleetError(Exception):
    """Base of every error nhfleet raises on purpose."""


class SingularStateError(NhfleetError, ValueError):
    """A robot state lies in, or too near, a singular set of the transformation (3)."""


class AssumptionError(NhfleetError, ValueError):
    """A configuration breaks the assumption of the theorem its law relies on."""


class ConfigError(NhfleetError, ValueError):
    """A scenario or runtime setting is malformed; the message names the field and the fix."""


class RunFileError(NhfleetError, ValueError):
    """A run directory's file is missing, truncated, or not one nhfleet wrote."""


class WireError(NhfleetError, ValueError):
    """A payload that is not a valid message of the wire schema (counted and dropped)."""


class StopRequested(NhfleetError):  # noqa: N818 - a request, not a fault
    """A process was asked to stop (signal, ``stop`` message, parent gone) while waiting."""


class ConnectError(NhfleetError):
    """A fleet process could not open its Zenoh session: the router was not reached (or
    refused it) however often it tried; the message names the endpoints and the fix."""
