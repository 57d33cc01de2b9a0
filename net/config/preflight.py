"""Everything a networked run reads, checked before any of its processes starts.

``nhfleet check`` and ``nhfleet run`` (and every fleet process, through
:func:`nhfleet.net.config.runtime.resolve_run`) call :func:`check_run` once the scenario
and its ``[runtime]`` / ``[network]`` tables are loaded and the command line applied: the
tables the processes read later (``[faults]`` by the emulator, ``[[bridge]]`` by the
bridges), the files they name (``zenoh_config``, a bridge's ``signing_key``), the duration
against the control period (a whole number of periods) and the recorder's arrays against
this machine's memory. A bad value is one :class:`~nhfleet.agents.errors.ConfigError`
naming the file, the field and the fix, so nothing starts that would stop on it later.

A new table or field that a process reads is added here (its reader, in its own module of
``nhfleet.net.config``, called from :func:`check_run`), so that ``check`` catches it too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nhfleet.agents.errors import ConfigError
from nhfleet.net.config.bridge import BridgeConfig, load_bridges
from nhfleet.net.config.faults import FaultsConfig, load_faults
from nhfleet.net.config.fields import config_error
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.config.sizes import nearest_whole, require_fits, whole_periods

__all__ = ["Preflight", "check_run", "readable_file"]


@dataclass(frozen=True)
class Preflight:
    """What :func:`check_run` read: the tables the processes read later, and the size."""

    faults: FaultsConfig
    bridges: tuple[BridgeConfig, ...]
    periods: int


def readable_file(path: str, source: str, where: str, what: str, fix: str) -> Path:
    """``path`` if it names a readable UTF-8 text file; else a ConfigError naming ``where``.

    Parameters
    ----------
    path : str
        The file a field names.
    source, where : str
        The document and field of the message (``<file>: [runtime] zenoh_config``).
    what : str
        What the file should be, for the message (``a Zenoh JSON5 configuration``).
    fix : str
        What to do about it.
    """
    p = Path(path)
    if not p.exists():
        problem = "no such file"
    elif p.is_dir():
        problem = "is a directory"
    elif not p.is_file():
        problem = "is not a regular file"
    else:
        try:
            p.read_text(encoding="utf-8")
            return p
        except UnicodeDecodeError:
            problem = "is not UTF-8 text"
        except OSError as exc:
            problem = f"cannot be read ({exc.strerror or exc})"
    raise config_error(source, where, f"{p}: {problem}; it must be {what}: {fix}")


def _bridge_files(bridges: tuple[BridgeConfig, ...], source: str) -> None:
    for k, b in enumerate(bridges, start=1):
        if not b.signing_key:
            continue
        p = Path(b.signing_key)
        if not p.is_file():
            problem = "is a directory" if p.is_dir() else "no such file"
            raise config_error(source, f"[[bridge]] #{k} signing_key",
                               f"{p}: {problem}; give the file holding the 32-byte MAVLink 2 "
                               "signing key (32 raw bytes or 64 hex digits), or leave it out")


def check_run(scenario: Scenario, rc: Any, *, duration_flag: bool = False,
              period_flag: bool = False) -> Preflight:
    """Check what the run's processes will read, beyond the scenario and ``[runtime]``.

    Parameters
    ----------
    scenario : Scenario
        The loaded scenario (``--duration`` applied).
    rc : RuntimeConfig
        Its runtime configuration (the command line's overrides applied).
    duration_flag, period_flag : bool
        Whether the duration (period) came from ``--duration`` (``--period``), so that the
        message names the flag rather than the file's field.

    Raises
    ------
    ConfigError
        The first bad value, naming the file, the field and the fix.
    """
    source = scenario.source or scenario.name
    faults = load_faults(scenario)
    if faults.on_robot_lost == "wait" and rc.clock != "lockstep":
        raise config_error(source, "[faults] on_robot_lost",
                           '"wait" holds the lockstep clock while a robot restarts: run '
                           'with --clock lockstep, or use "hold" or "drop" (realtime '
                           "restarts resume on the wall clock whatever the policy)")
    bridges = load_bridges(scenario)
    _bridge_files(bridges, source)
    duration, period = scenario.duration, float(rc.period_s)
    d_where = ("--duration" if duration_flag else "--period" if period_flag
               else f"{source}: [scenario] duration_s")
    p_name = "--period" if period_flag else "[runtime] period_s"
    # the recorder's arrays (one row per period) before the duration is divided by it
    periods = require_fits(duration, period, scenario.n, where=d_where, step_name=p_name,
                           what="control periods")
    if whole_periods(duration, period) is None:
        raise ConfigError(
            f"{d_where}: {duration:g} s is not a whole number of control periods of "
            f"{period:g} s ({p_name}): use {nearest_whole(duration, period)} s, or a "
            "period that divides it")
    if rc.zenoh_config is not None and rc.security_dir is None:
        readable_file(rc.zenoh_config, source, "[runtime] zenoh_config (or --zenoh-config)",
                      "a Zenoh JSON5 configuration",
                      "give its path, or leave it out for the defaults")
    return Preflight(faults=faults, bridges=bridges, periods=periods)
