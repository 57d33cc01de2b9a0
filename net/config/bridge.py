"""The ``[[bridge]]`` tables of a scenario: robots driven on a real vehicle over MAVLink.

Each table makes ``nhfleet run`` start one bridge process (``nhfleet.bridge.process``) for its
robot; ``nhfleet bridge CONFIG --robot I`` reads the same table, its flags overriding it::

    [[bridge]]
    robot = 1                          # required, 1..N, one table per robot
    mavlink = "tcp:127.0.0.1:5760"     # required: a pymavlink connection string
    profile = "ardupilot-rover"        # or "px4"
    rate_hz = 10.0                     # setpoint stream rate (PX4: > 2 Hz)
    arm = false                        # arm the vehicle from the bridge (never by default)
    signing_key = ""                   # MAVLink 2 signing key file (32 bytes, or 64 hex)
    command = "velocity"               # or "track" (default: the profile's, see below)
    lookahead_s = 1.0                  # track: look-ahead on the robot's path, wall s
    reverse = true                     # track: drive backwards to a point behind (Rover)
    lead_s = 0.0                       # velocity: lead for the vehicle's own lag, s
    heading_gain_per_s = 2.0           # velocity: hold the robot's heading, 1/s (0: off)
    position_gain_per_s = 2.0          # velocity, px4: hold the robot's position, 1/s
                                       # (both: px4 2, ardupilot-rover 0, see below)
    feedback = false                   # true, "pose" or "position": measured pose -> agent
    feedback_tau_s = 6.0               # feedback: the correction's time constant, wall s
    feedback_leash_m = 1.0             # feedback: farthest a robot runs from its vehicle, m
                                       # (both: per feedback kind, position 6 s 1 m, pose 3 s
                                       # 0.05 m)
    feedback_heading_tau_s = 60.0      # feedback = "pose": the heading's time constant, s
    scale_m_per_m = 1.0                # vehicle metres per simulated metre
    max_speed_m_s = 1.0                # clamp of |velocity| sent
    max_yaw_rate_rad_s = 1.0           # clamp of |yaw rate| sent
    stale_after_s = 0.2                # commands older than this stop the vehicle
    ready_timeout_s = 120.0            # how long to wait for the vehicle to be ready
    geofence_circle_m = [0.0, 0.0, 20.0]          # north, east, radius in vehicle NED
    geofence_polygon_m = [[0, 0], [0, 10], [10, 10]]   # or a polygon (north, east)
    geofence_margin_m = 0.5
    geofence_lookahead_s = 2.0

``command``: ``velocity`` sends the robot's body velocity (holonomic bases follow all of
it); ``track`` makes the vehicle follow the robot's position by forward speed and yaw rate
(car-like and skid-steer vehicles, which cannot move sideways). ``feedback``: ``pose`` hands
the agent the measured ``(x, y, theta)``, ``position`` the measured ``(x, y)`` only (the
agent keeps its modelled ``theta, beta``), ``true`` the profile's kind. Defaults per profile
(:data:`PROFILE_DEFAULTS`): ardupilot-rover ``track`` + ``position``, px4 ``velocity`` +
``pose``. ``feedback_tau_s``: the measured pose draws the agent's to it with this time
constant (0: at once), compared at the measurement's own time
(:func:`nhfleet.agents.feedback.corrected`); longer than the vehicle's tracking lag, so that
the law does not run on the lag (default per feedback kind: :data:`FEEDBACK_TAU_S`);
``feedback_leash_m`` (vehicle metres): beyond it the error is taken at once, so a robot never
runs farther than that from its vehicle (default per kind: :data:`FEEDBACK_LEASH_M`);
``feedback_heading_tau_s`` (``pose`` only): the measured heading draws the agent's with this
time constant of its own (default :data:`FEEDBACK_HEADING_TAU_S`). ``position_gain_per_s``
(``velocity`` on a base that moves sideways, ``px4``): the velocity sent is corrected by this
gain times the vehicle's position error against its robot
(:func:`nhfleet.bridge.frames.position_hold`), so the vehicle closes on its robot by itself
instead of the feedback drawing the robot to it; ``heading_gain_per_s`` does the same for
the heading (:func:`nhfleet.bridge.frames.heading_hold`). Both default to the profile's
(:data:`HOLD_GAIN_PER_S`: px4 2 per s under ``velocity``, else 0): a base that follows a
velocity and a yaw rate leaves both loops open, and its pose fed back then draws the robots
to wherever each vehicle's own errors took it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from nhfleet.net.config.fields import Table, config_error

__all__ = ["BRIDGE_KEYS", "BRIDGE_PROFILES", "COMMAND_MODES", "FEEDBACK_KINDS",
           "FEEDBACK_TAU_S", "FEEDBACK_LEASH_M", "feedback_filter", "FEEDBACK_TAU_MAX_S",
           "feedback_heading_filter",
           "FEEDBACK_HEADING_TAU_S", "FEEDBACK_HEADING_TAU_MAX_S",
           "HEADING_GAIN_MAX",
           "PROFILE_DEFAULTS",
           "REVERSES", "LATERAL", "HOLD_GAIN_PER_S", "position_gain_error", "BridgeConfig",
           "parse_bridges", "load_bridges", "bridge_of", "link_error"]

#: The profiles a bridge knows (``nhfleet.bridge.profiles``; repeated here: config imports no
#: bridge).
BRIDGE_PROFILES: tuple[str, ...] = ("ardupilot-rover", "px4")
#: What a bridge sends: the robot's body velocity, or a law that tracks its position.
COMMAND_MODES: tuple[str, ...] = ("velocity", "track")
#: What the agent takes of the measured pose.
FEEDBACK_KINDS: tuple[str, ...] = ("pose", "position")
#: Per profile, the command mode and the feedback kind ``feedback = true`` means. A Rover
#: (car-like or skid-steer) cannot move sideways: the robot's velocity leaves it drifting off
#: the robot's path, and the full pose fed back carries that drift into the law; tracking the
#: robot's position keeps its path on the robot's, and feeding back only the position keeps
#: the modelled heading and steering the law needs. A holonomic PX4 base follows the whole
#: velocity, so the velocity and the whole pose close the loop.
PROFILE_DEFAULTS: dict[str, tuple[str, str]] = {
    "ardupilot-rover": ("track", "position"), "px4": ("velocity", "pose")}
#: Per profile, whether ``track`` drives backwards to a point behind: ArduPilot Rover
#: reverses on a velocity + yaw-rate setpoint (type_mask 1511, the bridge's; the notes);
#: PX4's holonomic bases take ``velocity``, and ``track`` on them forward only by default.
REVERSES: dict[str, bool] = {"ardupilot-rover": True, "px4": False}
#: Per profile: whether its vehicle follows a lateral velocity (a holonomic base).
LATERAL: dict[str, bool] = {"ardupilot-rover": False, "px4": True}
#: Per profile, under ``command = "velocity"``: the default ``heading_gain_per_s`` and
#: ``position_gain_per_s``, 1/s. PX4-like holonomic bases, Case 1 with every robot bridged
#: and the pose fed back (docs/bridge.md): z1's spread 7x the unbridged run's without the
#: heading hold, z3's 2.2-2.7x without the position hold; with both at 2, every z within 2x
#: (z1 1.5-1.7x, z3 0.9-1.0x). A Rover cannot hold a position sideways (``track`` is its
#: mode), so nothing there.
HOLD_GAIN_PER_S: dict[str, float] = {"ardupilot-rover": 0.0, "px4": 2.0}
#: Per feedback kind, the default ``feedback_tau_s`` (wall s) and ``feedback_leash_m``
#: (vehicle m). ``position`` (a Rover in ``track``): the vehicle follows its robot a second
#: or so late (its speed lag, its turns, the yaw rate it lacks at low speed); several times
#: that, so that law (22) runs on its own model over the lag while the vehicle's position
#: draws the robot's over seconds, and a leash of a metre, so that the robot never runs far
#: from a vehicle that cannot keep up (Case 1's first second asks 7 m/s). Measured on the
#: emulated Rover (tests/test_bridge_fleet.py, docs/bridge.md): at once (tau 0) the fleet
#: does not converge (z2..z5 spread 1-3); tau 2 s 0.2; tau 4-8 s with the leash, within
#: twice the unbridged run's. ``pose`` (a holonomic base following the velocity, led by
#: ``lead_s``): its path stays within centimetres, but its heading lags the robot's by its
#: yaw loop, and a heading error turns z2, z3 (Eq. 3) by it; taken at once, z1's spread is
#: 0.07 (unbridged 0.001), with 3 s and a leash of 0.05 m 0.014, the path within 0.1 m.
FEEDBACK_TAU_S: dict[str, float] = {"position": 6.0, "pose": 3.0}
FEEDBACK_LEASH_M: dict[str, float] = {"position": 1.0, "pose": 0.05}
#: The default ``feedback_heading_tau_s`` of ``pose``, wall s: twenty times the position's. The
#: vehicle's heading error against its robot (its yaw loop's lag, the phase of its own
#: setpoint stream, its telemetry's) differs from vehicle to vehicle by a few milliradians
#: as the fleet turns; drawn in with the position's 3 s, each robot's heading took its
#: vehicle's error and z1's spread was 5-9x the unbridged run's (PX4-like bases, Case 1,
#: heading held by the bridge at 2 per s); with 30 s, 1.2-1.8x; with 60 s (and the position
#: held too, ``position_gain_per_s``), 1.3-1.4x, and 1.2x with 120 s (z2..z5 and the paths
#: alike: the twelfth session). The bridge's heading hold (``heading_gain_per_s``) turns the
#: vehicle to its robot meanwhile: the inner loop fast, the outer slow.
FEEDBACK_HEADING_TAU_S = 60.0


def feedback_filter(kind: str, tau_s: float | None, leash_m: float | None
                    ) -> tuple[float, float]:
    """A feedback's time constant (wall s) and leash (vehicle m): each as given, else the
    feedback ``kind``'s default (:data:`FEEDBACK_TAU_S`, :data:`FEEDBACK_LEASH_M`; none:
    0 s and no leash)."""
    tau = FEEDBACK_TAU_S.get(kind, 0.0) if tau_s is None else tau_s
    leash = FEEDBACK_LEASH_M.get(kind, math.inf) if leash_m is None else leash_m
    return tau, leash


def feedback_heading_filter(kind: str, tau_s: float | None) -> float | None:
    """A feedback's heading time constant (wall s): for ``pose``, ``tau_s`` as given, else
    :data:`FEEDBACK_HEADING_TAU_S`; None for any other kind (no heading taken)."""
    if kind != "pose":
        return None
    return FEEDBACK_HEADING_TAU_S if tau_s is None else tau_s


#: The largest ``heading_gain_per_s`` and ``position_gain_per_s``, 1/s: beyond it the loop
#: would outrun the telemetry it closes on (20 Hz).
HEADING_GAIN_MAX = 20.0
#: The longest ``feedback_tau_s``: beyond it a vehicle's pose would hardly draw its robot.
FEEDBACK_TAU_MAX_S = 30.0
#: The longest ``feedback_heading_tau_s``, s (a heading not to be drawn at all: ``position``).
FEEDBACK_HEADING_TAU_MAX_S = 300.0
#: pymavlink link kinds with a HOST:PORT.
NET_LINKS: tuple[str, ...] = ("tcp", "tcpin", "udp", "udpin", "udpout", "udpbcast")
#: The fields of a ``[[bridge]]`` table.
BRIDGE_KEYS: set[str] = {
    "robot", "mavlink", "profile", "rate_hz", "arm", "signing_key", "feedback",
    "feedback_tau_s", "feedback_leash_m", "feedback_heading_tau_s", "command", "reverse",
    "lookahead_s", "lead_s", "heading_gain_per_s", "position_gain_per_s", "scale_m_per_m",
    "max_speed_m_s",
    "max_yaw_rate_rad_s", "stale_after_s",
    "ready_timeout_s", "geofence_circle_m", "geofence_polygon_m", "geofence_margin_m",
    "geofence_lookahead_s",
}


@dataclass(frozen=True)
class BridgeConfig:
    """One bridge (see the module docstring for the fields and their defaults)."""

    robot: int
    mavlink: str
    profile: str = "ardupilot-rover"
    rate_hz: float = 10.0
    arm: bool = False
    signing_key: str = ""
    #: "" (off), "default" (the profile's kind), "pose" or "position"
    feedback: str = ""
    #: the feedback's time constant, wall s; None: the feedback kind's (FEEDBACK_TAU_S)
    feedback_tau_s: float | None = None
    #: the feedback's leash, vehicle m; None: the feedback kind's (FEEDBACK_LEASH_M)
    feedback_leash_m: float | None = None
    #: pose: the heading's time constant, wall s; None: FEEDBACK_HEADING_TAU_S
    feedback_heading_tau_s: float | None = None
    #: "" (the profile's), "velocity" or "track"
    command: str = ""
    #: track: wall seconds of look-ahead on the robot's predicted path
    lookahead_s: float = 1.0
    #: track: pursue a point behind backwards; None: the profile's (REVERSES)
    reverse: bool | None = None
    #: velocity: a first-order lead of this many s (the vehicle's own velocity lag)
    lead_s: float = 0.0
    #: velocity: the yaw rate corrected by this gain times the heading error of the
    #: vehicle against its robot, 1/s (0: rates only; nhfleet.bridge.frames.heading_hold);
    #: None: the profile's (HOLD_GAIN_PER_S)
    heading_gain_per_s: float | None = None
    #: velocity, a base that moves sideways: the velocity corrected by this gain times the
    #: vehicle's position error against its robot, 1/s (0: off;
    #: nhfleet.bridge.frames.position_hold); None: the profile's (HOLD_GAIN_PER_S)
    position_gain_per_s: float | None = None
    scale_m_per_m: float = 1.0
    max_speed_m_s: float = 1.0
    max_yaw_rate_rad_s: float = 1.0
    stale_after_s: float = 0.2
    ready_timeout_s: float = 120.0
    geofence_circle_m: tuple[float, float, float] | None = None
    geofence_polygon_m: tuple[tuple[float, float], ...] | None = None
    geofence_margin_m: float = 0.0
    geofence_lookahead_s: float = 2.0

    @property
    def command_mode(self) -> str:
        """``velocity`` or ``track``: as given, else the profile's."""
        return self.command or PROFILE_DEFAULTS[self.profile][0]

    @property
    def feedback_kind(self) -> str:
        """``""`` (no feedback), ``pose`` or ``position`` (``default``: the profile's)."""
        if self.feedback == "default":
            return PROFILE_DEFAULTS[self.profile][1]
        return self.feedback

    @property
    def reverses(self) -> bool:
        """``track``: whether the vehicle drives backwards to a point behind."""
        return REVERSES[self.profile] if self.reverse is None else self.reverse

    @property
    def heading_gain(self) -> float:
        """``velocity``: the heading hold's gain, 1/s, as given, else the profile's
        (:data:`HOLD_GAIN_PER_S`); 0 under ``track`` (pure pursuit steers by itself)."""
        if self.command_mode != "velocity":
            return 0.0
        given = self.heading_gain_per_s
        return HOLD_GAIN_PER_S[self.profile] if given is None else given

    @property
    def position_gain(self) -> float:
        """``velocity`` on a base that moves sideways: the position hold's gain, 1/s, as
        given, else the profile's (:data:`HOLD_GAIN_PER_S`); 0 otherwise."""
        if self.command_mode != "velocity" or not LATERAL[self.profile]:
            return 0.0
        given = self.position_gain_per_s
        return HOLD_GAIN_PER_S[self.profile] if given is None else given

    @property
    def feedback_tau(self) -> float:
        """The feedback's time constant, wall s: as given, else its kind's default."""
        return feedback_filter(self.feedback_kind, self.feedback_tau_s, None)[0]

    @property
    def feedback_heading_tau(self) -> float | None:
        """``pose``: the heading's time constant, wall s (as given, else
        :data:`FEEDBACK_HEADING_TAU_S`); None for any other kind (no heading taken)."""
        return feedback_heading_filter(self.feedback_kind, self.feedback_heading_tau_s)

    @property
    def feedback_leash(self) -> float:
        """The feedback's leash, vehicle m (inf: none): as given, else its kind's default."""
        return feedback_filter(self.feedback_kind, None, self.feedback_leash_m)[1]

    def to_json(self) -> dict[str, Any]:
        """The resolved table, as ``summary.json`` records it."""
        out = dict(self.__dict__)
        out["command"], out["feedback"] = self.command_mode, self.feedback_kind or False
        out["feedback_tau_s"], out["reverse"] = self.feedback_tau, self.reverses
        out["feedback_heading_tau_s"] = self.feedback_heading_tau
        out["heading_gain_per_s"], out["position_gain_per_s"] = \
            self.heading_gain, self.position_gain
        leash = self.feedback_leash
        out["feedback_leash_m"] = leash if math.isfinite(leash) else None
        for k in ("geofence_circle_m", "geofence_polygon_m"):
            if out[k] is not None:
                out[k] = np.asarray(out[k], dtype=float).tolist()
        return out


def _one(t: Table, n: int) -> BridgeConfig:
    t.refuse_unknown(BRIDGE_KEYS)
    robot = t.integer("robot", lo=1, hi=n)
    mavlink = t.string("mavlink")
    bad = link_error(mavlink)
    if bad is not None:
        raise t.error("mavlink", bad)
    prof = t.string("profile", "ardupilot-rover", choices=BRIDGE_PROFILES)
    rate = t.number("rate_hz", 10.0, positive=True)
    if prof == "px4" and rate <= 2.0:
        raise t.error("rate_hz", f"PX4 leaves offboard below 2 Hz: give more than 2, got "
                      f"{rate:g}")
    if rate > 50.0:
        raise t.error("rate_hz", f"must be at most 50 Hz (a setpoint stream, not a servo "
                      f"loop), got {rate:g}")
    circle = polygon = None
    if "geofence_circle_m" in t and "geofence_polygon_m" in t:
        raise t.error("geofence_polygon_m", "give geofence_circle_m or geofence_polygon_m, "
                      "not both")
    if "geofence_circle_m" in t:
        c = t.matrix("geofence_circle_m", (3,))
        if not c[2] > 0:
            raise t.error("geofence_circle_m", f"is [north, east, radius] with radius > 0 m, "
                          f"got radius {c[2]:g}")
        circle = (float(c[0]), float(c[1]), float(c[2]))
    if "geofence_polygon_m" in t:
        p = t.matrix("geofence_polygon_m", (None, 2))
        if p.shape[0] < 3:
            raise t.error("geofence_polygon_m", "needs at least 3 [north, east] vertices")
        polygon = tuple((float(a), float(b)) for a, b in p)
    cfg = BridgeConfig(
        robot=robot, mavlink=mavlink, profile=prof, rate_hz=rate,
        arm=t.boolean("arm", False), signing_key=t.string("signing_key", ""),
        feedback=_feedback(t),
        feedback_tau_s=(t.number("feedback_tau_s", 0.0, nonneg=True, hi=FEEDBACK_TAU_MAX_S)
                        if "feedback_tau_s" in t else None),
        feedback_leash_m=(t.number("feedback_leash_m", 1.0, positive=True)
                          if "feedback_leash_m" in t else None),
        feedback_heading_tau_s=(t.number("feedback_heading_tau_s", FEEDBACK_HEADING_TAU_S,
                                         nonneg=True, hi=FEEDBACK_HEADING_TAU_MAX_S)
                                if "feedback_heading_tau_s" in t else None),
        command=t.string("command", "", choices=COMMAND_MODES),
        lookahead_s=t.number("lookahead_s", 1.0, positive=True, hi=5.0),
        reverse=t.boolean("reverse", False) if "reverse" in t else None,
        lead_s=t.number("lead_s", 0.0, nonneg=True, hi=1.0),
        heading_gain_per_s=(t.number("heading_gain_per_s", 0.0, nonneg=True,
                                     hi=HEADING_GAIN_MAX)
                            if "heading_gain_per_s" in t else None),
        position_gain_per_s=(t.number("position_gain_per_s", 0.0, nonneg=True,
                                      hi=HEADING_GAIN_MAX)
                             if "position_gain_per_s" in t else None),
        scale_m_per_m=t.number("scale_m_per_m", 1.0, positive=True),
        max_speed_m_s=t.number("max_speed_m_s", 1.0, positive=True),
        max_yaw_rate_rad_s=t.number("max_yaw_rate_rad_s", 1.0, positive=True),
        stale_after_s=t.number("stale_after_s", 0.2, positive=True, hi=0.5),
        ready_timeout_s=t.number("ready_timeout_s", 120.0, positive=True),
        geofence_circle_m=circle, geofence_polygon_m=polygon,
        geofence_margin_m=t.number("geofence_margin_m", 0.0, nonneg=True),
        geofence_lookahead_s=t.number("geofence_lookahead_s", 2.0, nonneg=True),
    )
    if cfg.feedback_heading_tau_s is not None and cfg.feedback_kind != "pose":
        raise t.error("feedback_heading_tau_s", f"applies to feedback = \"pose\" (the "
                      f"measured heading), and this table's feedback is "
                      f"{cfg.feedback_kind or 'off'}: remove it, or set feedback = \"pose\"")
    bad = position_gain_error(cfg)
    if bad is not None:
        raise t.error("position_gain_per_s", bad)
    return cfg


def position_gain_error(cfg: BridgeConfig) -> str | None:
    """Why ``cfg``'s ``position_gain_per_s`` cannot apply (None: fine): it corrects a
    velocity command in any direction, so it needs ``command = "velocity"`` on a profile
    whose vehicle follows a lateral velocity."""
    if cfg.position_gain_per_s is None or cfg.position_gain_per_s <= 0.0:
        return None  # the profile's default never needs refusing (0 where it cannot apply)
    if cfg.command_mode != "velocity":
        return (f"applies to command = \"velocity\"; this bridge's command is "
                f"{cfg.command_mode}, which follows the robot's position already: remove it")
    if not LATERAL[cfg.profile]:
        return (f"needs a vehicle that moves sideways (px4), and {cfg.profile} does not: "
                "remove it, or use command = \"track\" (it follows the robot's position by "
                "speed and yaw rate)")
    return None


def _feedback(t: Table) -> str:
    """``feedback``: false / true (the profile's kind) / "pose" / "position"."""
    value = t.data.get("feedback", False)
    if isinstance(value, bool):
        return "default" if value else ""
    if value in FEEDBACK_KINDS:
        return str(value)
    raise t.error("feedback", f"must be false, true, \"pose\" (measured x, y, theta) or "
                  f"\"position\" (measured x, y; modelled theta), got {value!r}")


def link_error(link: str) -> str | None:
    """Why ``link`` is not a pymavlink connection string the bridge can open (None: fine).

    ``tcp:HOST:PORT``, ``tcpin:``, ``udp:``/``udpin:``, ``udpout:``, ``udpbcast:`` with a port
    1..65535, or a serial device (``/dev/...``, ``COMn``) with an optional ``,BAUD``.
    Anything else pymavlink would take for a log file to replay.
    """
    fix = ("must be a pymavlink connection string: tcp:HOST:PORT (SITL: tcp:127.0.0.1:5760), "
           "udpin:HOST:PORT, udpout:HOST:PORT, or a serial device with an optional baud rate "
           "(/dev/ttyUSB0,57600)")
    text = link.strip()
    if not text:
        return fix
    kind, sep, rest = text.partition(":")
    if sep and kind.lower() in NET_LINKS:
        host, sep2, port = rest.rpartition(":")
        if not sep2 or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"{link!r}: {kind}: needs HOST:PORT with a port 1..65535; {fix}"
        return None
    device, _, baud = text.partition(",")
    serial = device.startswith("/dev/") or (device.upper().startswith("COM")
                                            and device[3:].isdigit())
    if not serial:
        return f"{link!r}: {fix}"
    if baud and not (baud.isdigit() and int(baud) > 0):
        return f"{link!r}: the baud rate after the comma must be a positive integer; {fix}"
    return None


def parse_bridges(value: Any, source: str, n: int) -> tuple[BridgeConfig, ...]:
    """Validate the ``bridge`` entry of a scenario document (absent: no bridge).

    Raises
    ------
    ConfigError
        Naming the file, ``[[bridge]] #k`` and the field, with the fix.
    """
    if value is None:
        return ()
    if isinstance(value, dict):
        raise config_error(source, "[bridge]", "must be an array of tables: write "
                           "[[bridge]] (one per bridged robot), not [bridge]")
    if not isinstance(value, list):
        raise config_error(source, "[bridge]", f"must be [[bridge]] tables, got {value!r:.60}")
    out: list[BridgeConfig] = []
    seen: set[int] = set()
    for k, data in enumerate(value, start=1):
        t = Table(source, f"[[bridge]] #{k}", data)
        b = _one(t, n)
        if b.robot in seen:
            raise t.error("robot", f"robot {b.robot} has two [[bridge]] tables: one vehicle "
                          "per robot")
        seen.add(b.robot)
        out.append(b)
    return tuple(out)


def load_bridges(scenario: Any) -> tuple[BridgeConfig, ...]:
    """The bridges of a loaded :class:`nhfleet.net.config.scenario.Scenario` (from its ``raw``)."""
    return parse_bridges(scenario.raw.get("bridge"), scenario.source or scenario.name,
                         scenario.n)


def bridge_of(scenario: Any, robot: int) -> BridgeConfig | None:
    """Robot ``robot``'s ``[[bridge]]`` table, or None."""
    for b in load_bridges(scenario):
        if b.robot == robot:
            return b
    return None
