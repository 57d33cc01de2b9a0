"""The command line of a bridge: ``nhfleet bridge CONFIG --robot I --mavlink CONN ...``.

:func:`add_arguments` declares the flags, :func:`options_of` lays them over the robot's
``[[bridge]]`` table into :class:`BridgeOptions` (checked as the table's fields are),
:func:`resolve_bridge_run` puts the bridge on the wall clock (a bridge only makes sense on a
realtime fleet) and :func:`default_tlog` says where the ``.tlog`` goes.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from nhfleet.agents.errors import ConfigError
from nhfleet.bridge.mav import read_signing_key
from nhfleet.bridge.profiles import PROFILES, Profile
from nhfleet.bridge.safety import Geofence
from nhfleet.net.config import flags
from nhfleet.net.config.bridge import (
    COMMAND_MODES,
    FEEDBACK_KINDS,
    HEADING_GAIN_MAX,
    BridgeConfig,
    bridge_of,
    position_gain_error,
)
from nhfleet.net.config.runtime import RuntimeConfig, add_run_arguments, resolve_run
from nhfleet.net.config.scenario import Scenario

__all__ = ["BridgeOptions", "add_arguments", "options_of", "default_tlog",
           "resolve_bridge_run"]


@dataclass(frozen=True)
class BridgeOptions:
    """Everything one bridge runs with: its ``[[bridge]]`` table under the CLI flags."""

    config: BridgeConfig
    profile: Profile
    tlog: Path | None
    signing_key: bytes | None
    geofence: Geofence | None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet bridge`` / ``python -m nhfleet.bridge.process``."""
    add_run_arguments(parser)
    parser.add_argument("--robot", type=flags.integer(1), required=True,
                        help="robot number, 1..N")
    parser.add_argument("--mavlink", default=None, metavar="CONN",
                        help="pymavlink connection string: tcp:HOST:PORT, udpin:HOST:PORT, "
                        "udpout:HOST:PORT, /dev/ttyUSB0,57600 (default: [[bridge]] mavlink)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default=None,
                        help="autopilot conventions (default: [[bridge]] profile, else "
                        "ardupilot-rover)")
    parser.add_argument("--rate", type=flags.positive, default=None, metavar="HZ",
                        help="setpoint stream rate (default 10)")
    parser.add_argument("--arm", action="store_true",
                        help="arm the vehicle (a normal request: its checks apply); without "
                        "it the bridge waits for the vehicle to be armed")
    parser.add_argument("--signing-key", default=None, metavar="FILE",
                        help="MAVLink 2 signing key (32 bytes or 64 hex digits): outgoing "
                        "signed, incoming unsigned or wrongly signed rejected")
    parser.add_argument("--feedback", nargs="?", const=True, default=None,
                        choices=FEEDBACK_KINDS,
                        help="mark the measured pose for the agent, which uses it with its own "
                        "--feedback (both read feedback of the [[bridge]] table): pose (x, y, "
                        "theta), position (x, y; the agent keeps its modelled theta), none "
                        "given: the profile's (ardupilot-rover: position, px4: pose)")
    parser.add_argument("--scale", type=flags.positive, default=None, metavar="M_PER_M",
                        help="vehicle metres per simulated metre (default 1)")
    parser.add_argument("--max-speed", type=flags.positive, default=None, metavar="M_S",
                        help="largest speed sent, m/s (default 1)")
    parser.add_argument("--max-yaw-rate", type=flags.positive, default=None, metavar="RAD_S",
                        help="largest yaw rate sent, rad/s (default 1)")
    parser.add_argument("--stale-after", type=flags.positive, default=None, metavar="SECONDS",
                        help="commands older than this stop the vehicle (default 0.2, <= 0.5)")
    parser.add_argument("--ready-timeout", type=flags.positive, default=None, metavar="SECONDS",
                        help="how long to wait for the vehicle to be ready (default 120)")
    parser.add_argument("--geofence-circle", type=flags.real(), nargs=3, default=None,
                        metavar=("NORTH", "EAST", "RADIUS"),
                        help="stop before leaving this circle (vehicle local NED, m)")
    parser.add_argument("--geofence-polygon", default=None, metavar="'N,E N,E N,E ...'",
                        help="stop before leaving this polygon: its vertices in vehicle local "
                        "NED, m, in one argument, e.g. '-5,-5 -5,30 30,30 30,-5'")
    parser.add_argument("--geofence-margin", type=flags.nonneg, default=None, metavar="M",
                        help="keep this far inside the geofence (default 0)")
    # dest: not "command", the sub-command's name (`nhfleet bridge`), which the bridge's
    # identity in a secured fleet is told by
    parser.add_argument("--command", dest="command_mode", choices=COMMAND_MODES, default=None,
                        help="velocity: the robot's body velocity (holonomic bases); track: "
                        "follow the robot's position by forward speed and yaw rate (car-like "
                        "and skid-steer vehicles). Default: [[bridge]] command, else the "
                        "profile's (ardupilot-rover: track, px4: velocity)")
    parser.add_argument("--lookahead", type=flags.positive, default=None, metavar="SECONDS",
                        help="track: wall seconds of look-ahead on the robot's predicted path "
                        "(default 1)")
    parser.add_argument("--lead", type=flags.nonneg, default=None, metavar="SECONDS",
                        help="velocity: send v + SECONDS x dv/dt, the vehicle's own velocity "
                        "lag compensated (default 0: off)")
    parser.add_argument("--heading-gain", type=flags.nonneg, default=None, metavar="PER_S",
                        help="velocity: add PER_S x (the robot's heading - the vehicle's) to "
                        "the yaw rate sent, holding the robot's heading (default: the "
                        "profile's, px4 2, ardupilot-rover 0; 0: off)")
    parser.add_argument("--position-gain", type=flags.nonneg, default=None, metavar="PER_S",
                        help="velocity on a base that moves sideways (px4): add PER_S x (the "
                        "robot's position - the vehicle's) to the velocity sent, holding the "
                        "robot's position (default: the profile's, px4 2; 0: off)")
    parser.add_argument("--tlog", default=None, metavar="FILE",
                        help="the .tlog of all MAVLink traffic (default: DIR/bridge-<I>.tlog "
                        "with --out DIR, else runs/bridge-<I>-<UTC time>.tlog; said at start)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="the run directory the bridge's .tlog goes to (nhfleet run: the "
                        "run's)")


def options_of(args: argparse.Namespace, scenario: Scenario) -> BridgeOptions:
    """The bridge's options: robot ``args.robot``'s ``[[bridge]]`` table, flags over it."""
    table = bridge_of(scenario, args.robot)
    if not 1 <= args.robot <= scenario.n:
        raise ConfigError(f"--robot must be a robot number 1..{scenario.n}, got {args.robot}")
    mav = args.mavlink or (table.mavlink if table else None)
    if not mav:
        raise ConfigError(f"robot {args.robot}: no MAVLink connection: give --mavlink CONN or "
                          "a [[bridge]] table with robot and mavlink")
    base = table or BridgeConfig(robot=args.robot, mavlink=mav)
    changes: dict[str, Any] = {"mavlink": mav}
    for flag, name in (("profile", "profile"), ("rate", "rate_hz"),
                       ("scale", "scale_m_per_m"), ("max_speed", "max_speed_m_s"),
                       ("max_yaw_rate", "max_yaw_rate_rad_s"),
                       ("stale_after", "stale_after_s"), ("ready_timeout", "ready_timeout_s"),
                       ("lookahead", "lookahead_s"), ("lead", "lead_s"),
                       ("heading_gain", "heading_gain_per_s"),
                       ("position_gain", "position_gain_per_s"),
                       ("signing_key", "signing_key"), ("geofence_margin", "geofence_margin_m")):
        value = getattr(args, flag, None)
        if value is not None:
            changes[name] = value
    if args.arm:
        changes["arm"] = True
    if args.feedback:
        changes["feedback"] = "default" if args.feedback is True else args.feedback
    if getattr(args, "command_mode", None) is not None:
        changes["command"] = args.command_mode
    if args.geofence_circle is not None and args.geofence_polygon is not None:
        raise ConfigError("give --geofence-circle or --geofence-polygon, not both")
    if args.geofence_circle is not None:
        changes["geofence_circle_m"] = tuple(args.geofence_circle)
        changes["geofence_polygon_m"] = None
    if args.geofence_polygon is not None:
        changes["geofence_polygon_m"] = _polygon(args.geofence_polygon)
        changes["geofence_circle_m"] = None
    cfg = replace(base, **changes)
    _check(cfg)
    prof = PROFILES[cfg.profile]
    fence = None
    if cfg.geofence_circle_m is not None:
        n, e, r = cfg.geofence_circle_m
        fence = Geofence.circle(n, e, r, cfg.geofence_margin_m, cfg.geofence_lookahead_s)
    elif cfg.geofence_polygon_m is not None:
        fence = Geofence.polygon(cfg.geofence_polygon_m, cfg.geofence_margin_m,
                                 cfg.geofence_lookahead_s)
    key = read_signing_key(cfg.signing_key) if cfg.signing_key else None
    return BridgeOptions(cfg, prof, default_tlog(args, cfg.robot), key, fence)


def default_tlog(args: argparse.Namespace, robot: int) -> Path:
    """Where the .tlog goes: ``--tlog``, else ``--out``'s run directory, else a file of its
    own under ``runs/`` (git-ignored), never the current folder's top."""
    if args.tlog:
        return Path(args.tlog).resolve()
    if getattr(args, "out", None):
        return (Path(args.out) / f"bridge-{robot}.tlog").resolve()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return (Path("runs") / f"bridge-{robot}-{stamp}.tlog").resolve()


def resolve_bridge_run(args: argparse.Namespace) -> tuple[Scenario, RuntimeConfig, str]:
    """Scenario and runtime configuration of a bridge, on the wall clock whatever the
    scenario says, and the sentence that says so.

    A bridge only makes sense on a realtime fleet: with ``--clock`` not given it runs
    realtime (a paper scenario says lockstep, the default) and checks the running fleet's
    ``go`` (clock and time scale) when it comes; ``--clock lockstep`` is refused.
    """
    if getattr(args, "clock", None) == "lockstep":
        raise ConfigError("--clock lockstep: a bridge drives a vehicle on the wall clock; "
                          "run the fleet with --clock realtime and leave --clock off here")
    scenario, rc = resolve_run(args)
    said = f"clock realtime, time_scale {rc.time_scale:g}"
    if rc.clock != "realtime":
        rc = rc.with_overrides(clock="realtime")
        said = (f"clock realtime (the scenario says {scenario.name!r} runs lockstep; a bridge "
                f"drives on the wall clock and takes the fleet's go, which must be realtime), "
                f"time_scale {rc.time_scale:g}")
    return scenario, rc, said


def _polygon(text: str) -> tuple[tuple[float, float], ...]:
    """``--geofence-polygon 'N,E N,E ...'`` as vertices (ConfigError naming the bad one).

    One argument with spaces: argparse takes it as a value even when it starts with ``-``.
    """
    out = []
    for v in text.replace(";", " ").split():
        try:
            n, e = (float(x) for x in v.split(","))
        except ValueError:
            raise ConfigError(f"--geofence-polygon: {v!r} is not NORTH,EAST (metres)") from None
        if not (math.isfinite(n) and math.isfinite(e)):
            raise ConfigError(f"--geofence-polygon: {v!r} is not finite")
        out.append((n, e))
    if len(out) < 3:
        raise ConfigError("--geofence-polygon needs at least 3 vertices")
    return tuple(out)


def _check(cfg: BridgeConfig) -> None:
    """The flags' values, checked as the ``[[bridge]]`` fields are."""
    def positive(name: str, flag: str) -> None:
        value = getattr(cfg, name)
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{flag} must be a positive number, got {value!r}")

    for name, flag in (("rate_hz", "--rate"), ("scale_m_per_m", "--scale"),
                       ("max_speed_m_s", "--max-speed"),
                       ("max_yaw_rate_rad_s", "--max-yaw-rate"),
                       ("stale_after_s", "--stale-after"), ("ready_timeout_s", "--ready-timeout"),
                       ("lookahead_s", "--lookahead")):
        positive(name, flag)
    if cfg.stale_after_s > 0.5:
        raise ConfigError(f"--stale-after must be at most 0.5 s (the watchdog stops the "
                          f"vehicle within 0.5 s of stale commands), got {cfg.stale_after_s}")
    if cfg.profile == "px4" and cfg.rate_hz <= 2.0:
        raise ConfigError(f"--rate: PX4 leaves offboard at 2 Hz or less; give more than 2, got "
                          f"{cfg.rate_hz:g}")
    if not (math.isfinite(cfg.lead_s) and 0.0 <= cfg.lead_s <= 1.0):
        raise ConfigError(f"--lead must be 0..1 s, got {cfg.lead_s!r}")
    for name, flag in (("heading_gain_per_s", "--heading-gain"),
                       ("position_gain_per_s", "--position-gain")):
        value = getattr(cfg, name)
        if value is not None and not (math.isfinite(value) and 0.0 <= value <= HEADING_GAIN_MAX):
            raise ConfigError(f"{flag} must be 0..{HEADING_GAIN_MAX:g} per s, got {value!r}")
    bad = position_gain_error(cfg)
    if bad is not None:
        raise ConfigError(f"--position-gain (or position_gain_per_s): {bad}")
    if cfg.rate_hz > 50.0:
        raise ConfigError(f"--rate must be at most 50 Hz, got {cfg.rate_hz:g}")


