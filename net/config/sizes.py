"""What a run's sizes make of memory, and the duration against the control period.

A scenario's ``duration_s`` over its ``output_dt_s`` is the reference solver's time grid,
and over ``[runtime] period_s`` the recorder's: arrays of one row per grid point and robot
(``z``, ``q``, ``u``, ``nu``, a time each). A value such as ``duration_s = 1e12`` or
``period_s = 1e-9`` asks for hundreds of GiB; :func:`require_fits` refuses it on load, naming
the field, before anything allocates (or ``round`` overflows on ``1e308``).
"""

from __future__ import annotations

import math
import os

from nhfleet.agents.errors import ConfigError

__all__ = ["BYTES_PER_ROBOT_SAMPLE", "MEMORY_SHARE", "memory_bytes", "require_fits",
           "whole_periods", "nearest_whole"]

#: Bytes one robot's sample holds in a recording: ``z``, ``q`` (5 each), ``u``, ``nu`` (3
#: each) and its time, float64, twice (the arrays and the copy written to the file).
BYTES_PER_ROBOT_SAMPLE = 2 * 8 * (5 + 5 + 3 + 3 + 1)
#: The share of this machine's memory one run's arrays may take.
MEMORY_SHARE = 0.5
#: Assumed when the operating system does not say (16 GiB).
_FALLBACK_MEMORY = 16 * 2**30


def memory_bytes() -> int:
    """This machine's physical memory in bytes (what ``sysconf`` says, else 16 GiB)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return _FALLBACK_MEMORY


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def require_fits(duration: float, step: float, robots: int, *, where: str, step_name: str,
                 what: str) -> int:
    """The number of grid points ``duration / step + 1``, if its arrays fit in memory.

    Parameters
    ----------
    duration, step : float
        Positive finite seconds (already checked by the field reader).
    robots : int
        N.
    where : str
        The message's prefix naming the file and the field (``<file>: [table] field``).
    step_name : str
        How the message names ``step`` (``output_dt_s``, ``[runtime] period_s``, ``--period``).
    what : str
        What one grid point is (``output samples``, ``control periods``).

    Raises
    ------
    ConfigError
        If the arrays would take more than :data:`MEMORY_SHARE` of this machine's memory.
    """
    count = duration / step + 1.0  # a float: 1e308 / 0.01 is inf, not an OverflowError
    need = count * robots * BYTES_PER_ROBOT_SAMPLE
    have = memory_bytes()
    if not (math.isfinite(need) and need <= MEMORY_SHARE * have):
        size = (f"{count:.3g} {what} of {robots} robots, about {_gib(need)} of arrays"
                if math.isfinite(need) else f"more {what} than can be counted")
        raise ConfigError(
            f"{where}: {duration:g} s at {step_name} = {step:g} s is {size}; this machine "
            f"has {_gib(have)}: shorten the duration or lengthen {step_name}")
    return round(count) - 1


def whole_periods(duration: float, period: float) -> int | None:
    """``duration / period`` if it is a whole number (>= 1) of periods, else None.

    The tolerance is the one :meth:`nhfleet.net.config.runtime.RuntimeConfig.steps` applies.
    """
    ratio = duration / period
    if not math.isfinite(ratio):
        return None
    k = round(ratio)
    if k < 1 or abs(k * period - duration) > 1e-9 * max(1.0, duration):
        return None
    return int(k)


def nearest_whole(duration: float, period: float) -> str:
    """The whole numbers of periods nearest ``duration``, as a fix to propose."""
    k = max(1, math.floor(duration / period))
    near = sorted({round(k * period, 9), round((k + 1) * period, 9)})
    return " or ".join(f"{v:g}" for v in near)
