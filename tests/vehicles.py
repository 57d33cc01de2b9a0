"""Vehicle emulators for the bridge tests, written with pymavlink: an ArduPilot Rover and a
PX4-like rover that behave as ``../shared/notes/mavlink.md`` records.

No autopilot can be installed here, so these are the bridge's counterpart in the tests.
Each is a thread serving MAVLink 2 on a pymavlink connection (``tcpin:127.0.0.1:PORT``, as
SITL serves TCP 5760) and integrating a planar vehicle at 50 Hz. What the notes measured on
a real ArduRover SITL, and the emulator does:

* it boots when its first client connects (as SITL waits for one on 5760);
* HEARTBEAT at 1 Hz: type 10 (ground rover), autopilot 3 (PX4: 12), custom mode 16
  (initialising) for ``boot_s``, then MANUAL (0);
* the EKF: "EKF3 IMU0 origin set" at half of ``ekf_delay_s``, "EKF3 IMU0 is using GPS" and
  EKF_STATUS_REPORT flags 0x10 set / 0x80 clear, SYS_STATUS pre-arm good at
  ``ekf_delay_s`` (the real one: ~20 s and ~42 s; a parameter so tests run in seconds);
  LOCAL_POSITION_NED flows from boot already (it does not prove the origin);
* arming (``MAV_CMD_COMPONENT_ARM_DISARM``) refused before that: COMMAND_ACK result 4 and a
  STATUSTEXT; GUIDED (15) and HOLD (4) via ``MAV_CMD_DO_SET_MODE``;
* ``prearm_failure``: a pre-arm check that never passes, as a fresh SITL's uncalibrated
  accelerometers ("3D Accel calibration needed"): the EKF comes good, SYS_STATUS pre-arm
  stays bad, "PreArm: <check>" every ``prearm_every_s`` (ArduPilot: 30 s) and on every
  refused arm request;
* ``SET_POSITION_TARGET_LOCAL_NED`` dropped silently outside GUIDED or without an origin;
  with acceleration not masked: STATUSTEXT "Ignoring ...; set ACC_IGNORE in mask";
  frames 1, 7, 8, 9 only; speed ``|(vx, vy)|`` (sign of vx in a body frame, capped at
  ``speed_max``) and the yaw rate (to ~95 %); never sideways;
* speed response of the measured shape (0.64 m/s after 1 s, 1.28 at 2 s, 1.00 from ~4 s
  for a 1 m/s step): a second-order lag with a dead time;
* **zero setpoints in GUIDED brake** (the speed controller): from 1 m/s below 0.1 m/s after
  1.43 s and below 0.05 m/s after 1.77 s (SITL; here 0.2 s dead time, then a 0.52 s
  exponential: 1.40 s and 1.76 s), never into reverse;
* **HOLD coasts** (throttle zero, steering centred), as do MANUAL without a pilot and a
  disarmed vehicle: from 1 m/s below 0.1 m/s after 4.25 s, below 0.05 m/s after 5.44 s
  (SITL; here a 1.8 s exponential: 4.14 s and 5.39 s);
* **yaw rate**: about 95 % of a 0.3 rad/s command and 50 % of a 1 rad/s one (SITL
  following robot 1): the achieved rate saturates at :data:`YAW_RATE_MAX` rad/s; car-like,
  it also needs speed: at most ``KAPPA_MAX x speed`` (a smallest turn radius of 1 m);
* **STATUSTEXT in bursts**: "EKF3 IMU0 is using GPS", "EKF3 IMU1 is using GPS" and "AHRS:
  EKF3 active" within one poll, and two PreArm lines for a refused arm;
* **a HEARTBEAT at once on a mode change** (HOLD confirmed 0.01-0.02 s after it is asked);
* no setpoint for 3 s: STATUSTEXT "target not received last 3secs, stopping" and it stops,
  still armed and in GUIDED;
* MAVLink 2 signing (``signing_key``): outgoing signed, incoming unsigned or wrongly signed
  rejected and counted; ``rogue_every_s`` also sends an unsigned and a wrongly signed
  STATUSTEXT "ROGUE ..." now and then, which a signing bridge must reject.

The PX4-like one: OFFBOARD (main mode 6) only after setpoints streamed for more than 1 s
(else refused), left for HOLD when they stop for ``offboard_loss_s``; velocities in
LOCAL_NED (or BODY_NED) followed with lateral motion (a holonomic base).

Everything the vehicle received and did is recorded (:attr:`Vehicle.setpoints`,
:attr:`Vehicle.commands`, :attr:`Vehicle.track`, :attr:`Vehicle.gcs_heartbeats`) for the
tests to assert on.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 (signing)

from pymavlink import mavutil

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

__all__ = ["Setpoint", "Command", "TrackPoint", "Vehicle", "ROVER", "PX4"]

ROVER, PX4 = "rover", "px4"
MANUAL, HOLD, GUIDED, INITIALISING = 0, 4, 15, 16
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_MANUAL = 1 << 16
ACC_IGNORE = 0x1C0
#: The achieved yaw rate saturates here, rad/s (SITL: ~50 % of 1 rad/s, 95 % of 0.3).
YAW_RATE_MAX = 0.5
#: Car-like: the largest curvature, 1/m (the yaw rate needs speed).
KAPPA_MAX = 1.0
#: Time constants of a stop, s: GUIDED's speed controller braking to a zero target (after
#: the 0.2 s dead time), its own 3 s timeout stop, and coasting (HOLD, MANUAL, disarmed).
TAU_BRAKE_S, TAU_TIMEOUT_S, TAU_COAST_S = 0.52, 0.45, 1.8


@dataclass(frozen=True)
class Setpoint:
    """A SET_POSITION_TARGET_LOCAL_NED as received."""

    tw: float
    frame: int
    type_mask: int
    vx: float
    vy: float
    vz: float
    yaw_rate: float
    accepted: bool
    why: str = ""


@dataclass(frozen=True)
class Command:
    """A COMMAND_LONG as received, with the result sent back."""

    tw: float
    command: int
    params: tuple[float, ...]
    result: int


@dataclass(frozen=True)
class TrackPoint:
    """The vehicle at one physics step."""

    tw: float
    north: float
    east: float
    yaw: float
    speed: float
    v_north: float
    v_east: float
    yaw_rate: float
    mode: int
    armed: bool


@dataclass
class _Target:
    vx: float = 0.0  # body forward (rover: signed speed), m/s
    vy: float = 0.0  # body right, m/s (PX4 only)
    yaw_rate: float = 0.0
    frame: int = 8
    tw: float = -math.inf


class Vehicle(threading.Thread):
    """One emulated vehicle; ``start()`` it, ``stop()`` it.

    Parameters
    ----------
    refuse_arming : int
        Refuse this many arm requests even once ready (COMMAND_ACK 4 and a STATUSTEXT, as a
        real one does for a failing check).
    port : int
        TCP port to serve (one client, as SITL's 5760).
    host : str
        Address to serve it on (``0.0.0.0``: reachable from containers too).
    kind : {"rover", "px4"}
    ekf_delay_s : float
        Wall seconds from boot until the EKF is good and pre-arm passes.
    boot_s : float
        Seconds in custom mode 16 (initialising).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key.
    rogue_every_s : float, optional
        Also inject an unsigned and a wrongly signed STATUSTEXT this often.
    yaw0, north0, east0 : float
        Initial pose (NED, rad / m).
    speed_max : float
        The vehicle's own speed cap (Rover WP_SPEED), m/s.
    prearm_failure : str, optional
        A pre-arm check that fails for good (the vehicle never arms), e.g. "3D Accel
        calibration needed".
    prearm_every_s : float
        How often a failing pre-arm check is said (ArduPilot: every 30 s while disarmed).
    """

    def __init__(self, port: int, kind: str = ROVER, *, ekf_delay_s: float = 1.0,
                 boot_s: float = 0.3, signing_key: bytes | None = None,
                 rogue_every_s: float | None = None, yaw0: float = 0.0, north0: float = 0.0,
                 east0: float = 0.0, speed_max: float = 2.0, dt: float = 0.02,
                 offboard_loss_s: float = 1.0, refuse_arming: int = 0,
                 host: str = "127.0.0.1", prearm_failure: str | None = None,
                 prearm_every_s: float = 30.0) -> None:
        super().__init__(daemon=True, name=f"vehicle-{kind}-{port}")
        self.kind = kind
        self.port = port
        self.conn = mavutil.mavlink_connection(f"tcpin:{host}:{port}", source_system=1,
                                               source_component=1)
        self.signing_key = signing_key
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.rogue_every_s = rogue_every_s
        self.ekf_delay_s, self.boot_s = ekf_delay_s, boot_s
        self.speed_max, self.dt = speed_max, dt
        self.offboard_loss_s = offboard_loss_s
        self.refuse_arming = refuse_arming  # ready, yet refuse this many arm requests
        self.prearm_failure, self.prearm_every_s = prearm_failure, prearm_every_s
        self.north, self.east, self.yaw = north0, east0, yaw0
        self.speed = 0.0  # rover: signed forward speed
        self.accel = 0.0
        self.v_north = self.v_east = 0.0  # px4
        self.yaw_rate = 0.0
        self.armed = False
        self.mode = INITIALISING if kind == ROVER else PX4_MANUAL
        self.target = _Target()
        self._delay: deque[tuple[float, float]] = deque()  # (tw, target speed): dead time
        self.timed_out_said = False
        self.setpoints: list[Setpoint] = []
        self.commands: list[Command] = []
        self.track: list[TrackPoint] = []
        self.texts_sent: list[tuple[float, str]] = []
        self.gcs_heartbeats: list[float] = []
        #: (wall time, custom_mode, armed) of every HEARTBEAT sent
        self.heartbeats_sent: list[tuple[float, int, bool]] = []
        self.intervals: dict[int, float] = {32: 0.25, 30: 0.25}  # msg id -> s
        self.modes: list[tuple[float, int]] = []
        self._heartbeat_now = False
        self._last_physics: float | None = None
        self.rejected = 0  # incoming messages refused for their signature
        self.bad_data = 0
        self.rogue_sent = 0
        self.stream_start: float | None = None  # px4: continuous setpoints since
        self._quit = threading.Event()
        #: a radio out of range: nothing sent, everything received dropped
        self.link_down = threading.Event()
        self.t0 = time.time()  # boot: when the first client connects
        self.booted: float | None = None
        self.errors: list[str] = []

    # ------------------------------------------------------------------ life cycle
    def stop(self) -> None:
        """End the thread and close the socket."""
        self._quit.set()
        self.join(5.0)
        try:
            self.conn.close()
        except Exception:
            pass

    def __enter__(self) -> Vehicle:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def ekf_good(self) -> bool:
        """The EKF uses GPS (EKF_STATUS_REPORT good)."""
        return time.time() - self.t0 >= self.ekf_delay_s

    @property
    def ready(self) -> bool:
        """EKF good and pre-arm passed."""
        return self.ekf_good and self.prearm_failure is None

    @property
    def origin(self) -> bool:
        """The EKF has an origin (half-way to ready, as on the real one)."""
        return time.time() - self.t0 >= 0.5 * self.ekf_delay_s

    def run(self) -> None:
        nxt = {"hb": 0.0, "sys": 0.0, 32: 0.0, 30: 0.0, "rogue": 0.0, "prearm": 0.0}
        said_origin = said_gps = False
        next_step = time.time()
        try:
            while not self._quit.is_set():
                now = time.time()
                if self.booted is None:
                    # SITL waits for its first client on 5760 before it boots: so does this
                    self.conn.recv_msg()
                    if self.conn.port is None:
                        self.t0 = now
                        time.sleep(0.005)
                        continue
                    self.booted = self.t0 = now
                    next_step = now
                if self.link_down.is_set():
                    self._drain()
                    self._physics_due(now)
                    time.sleep(0.002)
                    continue
                self._receive(now)
                if self.kind == ROVER and self.mode == INITIALISING and \
                        now - self.t0 >= self.boot_s:
                    self._set_mode(MANUAL, now)
                if self.kind == ROVER and self.origin and not said_origin:
                    said_origin = True
                    self._text("EKF3 IMU0 origin set", 6)
                if self.prearm_failure and now >= nxt["prearm"] and self.booted:
                    nxt["prearm"] = now + self.prearm_every_s
                    self._text(f"PreArm: {self.prearm_failure}", 2)
                if self.ekf_good and not said_gps:
                    said_gps = True  # a burst: three lines within one poll, as on SITL
                    self._text("EKF3 IMU0 is using GPS", 6)
                    self._text("EKF3 IMU1 is using GPS", 6)
                    self._text("AHRS: EKF3 active", 6)
                if self._heartbeat_now:  # ArduPilot sends one at once on a mode change
                    self._heartbeat_now = False
                    nxt["hb"] = now + 1.0
                    self._heartbeat()
                if now >= next_step:
                    self._physics(now)
                    next_step += self.dt
                    if next_step < now:
                        next_step = now + self.dt
                if now >= nxt["hb"]:
                    nxt["hb"] = now + 1.0
                    self._heartbeat()
                if now >= nxt["sys"]:
                    nxt["sys"] = now + 1.0
                    self._sys_status()
                for mid in (32, 30):
                    if now >= nxt[mid] and self.intervals.get(mid, 0) > 0:
                        nxt[mid] = now + self.intervals[mid]
                        self._telemetry(mid, now)
                if self.rogue_every_s and now >= nxt["rogue"] and self.conn.port is not None:
                    nxt["rogue"] = now + self.rogue_every_s
                    self._rogue()
                time.sleep(0.002)
        except Exception as exc:  # recorded: a test asserts there is none
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def _drain(self) -> None:
        """The link is down: what the ground station sends is lost."""
        while True:
            try:
                if self.conn.recv_msg() is None:
                    return
            except Exception:
                return

    def _physics_due(self, now: float) -> None:
        if not self.track or now - self.track[-1].tw >= self.dt:
            self._physics(now)

    # ------------------------------------------------------------------ sending
    def _text(self, text: str, severity: int = 6) -> None:
        self.texts_sent.append((time.time(), text))
        if not self.link_down.is_set():
            self.conn.mav.statustext_send(severity, text.encode()[:50])

    def _heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if self.armed else (
            mavlink.MAV_STATE_STANDBY if self.ready else mavlink.MAV_STATE_BOOT)
        autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if self.kind == ROVER else \
            mavlink.MAV_AUTOPILOT_PX4
        mode = self.mode  # read once: a test may flip it from another thread meanwhile
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GROUND_ROVER, autopilot, base,
                                     mode, state)
        armed = bool(base & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.heartbeats_sent.append((time.time(), mode, armed))

    def _sys_status(self) -> None:
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        health = prearm if self.ready else 0
        self.conn.mav.sys_status_send(prearm, prearm, health, 0, 12000, -1, -1, 0, 0, 0, 0, 0,
                                      0)
        if self.kind == ROVER:
            flags = (0x01 | 0x02 | 0x04 | 0x08 | 0x10 | 0x20) if self.ekf_good else \
                (0x01 | 0x80)
            self.conn.mav.ekf_status_report_send(flags, 0.1, 0.1, 0.1, 0.1, 0.1)

    def _telemetry(self, mid: int, now: float) -> None:
        ms = int((now - self.t0) * 1000) & 0xFFFFFFFF
        if mid == 32:
            vn, ve = self._velocity_ned()
            self.conn.mav.local_position_ned_send(ms, self.north, self.east, 0.0, vn, ve, 0.0)
        else:
            self.conn.mav.attitude_send(ms, 0.0, 0.0, self.yaw, 0.0, 0.0, self.yaw_rate)

    def _rogue(self) -> None:
        """An unsigned and a wrongly signed STATUSTEXT on the same link."""
        plain = mavlink.MAVLink(self.conn, srcSystem=1, srcComponent=1)
        plain.statustext_send(4, b"ROGUE unsigned")
        wrong = mavlink.MAVLink(self.conn, srcSystem=1, srcComponent=1)
        wrong.signing.secret_key = bytes(32 * [7])
        wrong.signing.sign_outgoing = True
        wrong.signing.timestamp = int((time.time() - 1420070400) * 100000)
        wrong.statustext_send(4, b"ROGUE wrong key")
        self.rogue_sent += 2

    def _ack(self, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(command, result)

    # ------------------------------------------------------------------ receiving
    def _receive(self, now: float) -> None:
        while True:
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:
                self.errors.append(f"recv: {exc}")
                return
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.rejected += 1
                else:
                    self.bad_data += 1
                continue
            if kind == "HEARTBEAT":
                if msg.type == mavlink.MAV_TYPE_GCS:
                    self.gcs_heartbeats.append(now)
            elif kind == "COMMAND_LONG":
                self._command(msg, now)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._setpoint(msg, now)

    def _set_mode(self, mode: int, now: float) -> None:
        if mode != self.mode:
            self.mode = mode
            # stamped as it happens, as its HEARTBEAT is: the loop's ``now`` was taken
            # before the command that asked for it was read, and can precede its sending
            self.modes.append((time.time(), mode))
            self._heartbeat_now = True
            if self.kind == PX4 and mode != PX4_OFFBOARD:
                self.target = _Target()

    def _command(self, msg, now: float) -> None:
        c = msg.command
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 1:
                if self.ready and self.refuse_arming > 0:
                    self.refuse_arming -= 1
                    result = mavlink.MAV_RESULT_FAILED
                    self._text("PreArm: Accels/Gyros inconsistent", 3)  # a burst of two
                    self._text("PreArm: Compass not healthy", 3)
                elif self.ready:
                    self.armed, result = True, mavlink.MAV_RESULT_ACCEPTED
                elif self.prearm_failure is not None:
                    result = mavlink.MAV_RESULT_FAILED
                    self._text(f"PreArm: {self.prearm_failure}", 3)
                else:
                    result = mavlink.MAV_RESULT_FAILED
                    self._text("PreArm: AHRS: not using configured AHRS type", 3)
                    self._text("PreArm: EKF3 waiting for GPS config data", 3)
            else:
                self.armed, result = False, mavlink.MAV_RESULT_ACCEPTED
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._mode_command(params, now)
        elif c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = int(params[0]), params[1]
            self.intervals[mid] = 0.0 if us < 0 else (us / 1e6 if us > 0 else 0.25)
            result = mavlink.MAV_RESULT_ACCEPTED
        self.commands.append(Command(now, c, params, result))
        self._ack(c, result)

    def _mode_command(self, params: tuple[float, ...], now: float) -> int:
        if int(params[0]) & 1 == 0:
            return mavlink.MAV_RESULT_DENIED
        if self.kind == ROVER:
            mode = int(params[1])
            if mode not in (MANUAL, HOLD, GUIDED) or self.mode == INITIALISING:
                return mavlink.MAV_RESULT_FAILED
            self._set_mode(mode, now)
            if mode == GUIDED:
                self.target = _Target()
            return mavlink.MAV_RESULT_ACCEPTED
        main, sub = int(params[1]), int(params[2])
        if main == 6:
            streaming = self.stream_start is not None and now - self.stream_start > 1.0 \
                and now - self.target.tw < 0.5
            if not streaming or not self.ready:
                self._text("Switching to Offboard is currently not available", 4)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_mode(PX4_OFFBOARD, now)
        elif main == 4:
            self._set_mode((4 << 16) | (max(sub, 3) << 24), now)
        elif main == 1:
            self._set_mode(PX4_MANUAL, now)
        else:
            return mavlink.MAV_RESULT_FAILED
        return mavlink.MAV_RESULT_ACCEPTED

    def _setpoint(self, m, now: float) -> None:
        def record(ok: bool, why: str = "") -> None:
            self.setpoints.append(Setpoint(now, m.coordinate_frame, m.type_mask, m.vx, m.vy,
                                           m.vz, m.yaw_rate, ok, why))

        if self.kind == PX4:
            if self.stream_start is None or now - self.target.tw > 0.5:
                self.stream_start = now
            self.target = _Target(*self._body_of(m), frame=m.coordinate_frame, tw=now)
            record(True)
            return
        if self.mode != GUIDED:
            return record(False, "not in GUIDED")
        if not self.origin:
            return record(False, "no EKF origin")
        if m.type_mask & ACC_IGNORE != ACC_IGNORE:
            self._text("Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask", 4)
            return record(False, "acceleration not masked")
        if m.coordinate_frame not in (1, 7, 8, 9):
            return record(False, "frame not supported")
        vel_ok = m.type_mask & 0x18 == 0  # vx, vy used
        rate_ok = m.type_mask & 0x800 == 0
        if not vel_ok:
            return record(False, "no velocity")
        fwd, right = self._body_of(m)[:2]
        speed = math.hypot(fwd, right)
        if not rate_ok:
            # velocity only: speed and the velocity's heading; a Rover never moves sideways
            heading_err = math.atan2(right, fwd) if speed > 1e-6 else 0.0
            rate = 2.0 * heading_err
            signed = speed
        else:
            rate = m.yaw_rate
            signed = math.copysign(speed, fwd) if abs(fwd) > 1e-9 else speed
        self.target = _Target(max(-self.speed_max, min(self.speed_max, signed)), 0.0, rate,
                              m.coordinate_frame, now)
        self.timed_out_said = False
        record(True)

    def _body_of(self, m) -> tuple[float, float, float]:
        """(forward, right, yaw rate) of a setpoint's velocity."""
        if m.coordinate_frame in (8, 9):
            return m.vx, m.vy, m.yaw_rate
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * m.vx + s * m.vy, -s * m.vx + c * m.vy, m.yaw_rate

    # ------------------------------------------------------------------ physics
    def _velocity_ned(self) -> tuple[float, float]:
        if self.kind == PX4:
            return self.v_north, self.v_east
        return self.speed * math.cos(self.yaw), self.speed * math.sin(self.yaw)

    def _physics(self, now: float) -> None:
        # the wall time since the last step (a loaded machine steps late, never slower)
        dt = self.dt if self._last_physics is None else min(0.1, max(1e-4, now -
                                                                     self._last_physics))
        self._last_physics = now
        if self.kind == ROVER:
            self._rover(now, dt)
        else:
            self._px4(now, dt)
        self.yaw = (self.yaw + self.yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
        vn, ve = self._velocity_ned()
        self.north += vn * dt
        self.east += ve * dt
        self.track.append(TrackPoint(now, self.north, self.east, self.yaw,
                                     math.hypot(vn, ve), vn, ve, self.yaw_rate, self.mode,
                                     self.armed))

    def _rover(self, now: float, dt: float) -> None:
        tgt = self.target
        driving = self.armed and self.mode == GUIDED
        timed_out = driving and now - tgt.tw > 3.0
        if timed_out and not self.timed_out_said and tgt.tw > 0:
            self.timed_out_said = True
            self._text("target not received last 3secs, stopping", 6)
        if not driving:
            # HOLD (throttle zero, steering centred), MANUAL without a pilot, disarmed:
            # nothing brakes, the vehicle coasts
            self.speed *= math.exp(-dt / TAU_COAST_S)
            self.accel = 0.0
            self.yaw_rate += (0.0 - self.yaw_rate) * dt / 0.25
            self._delay.append((now, 0.0))  # the controller's dead time holds a zero
            self._trim_delay(now)
            return
        if timed_out:  # Rover's own stop: the speed controller brakes to zero at once
            self.speed *= math.exp(-dt / TAU_TIMEOUT_S)
            self.accel = 0.0
            self.yaw_rate += (0.0 - self.yaw_rate) * dt / 0.25
            self._delay.append((now, 0.0))
            self._trim_delay(now)
            return
        # the measured step response: dead time, then an underdamped second-order lag
        self._delay.append((now, tgt.vx))
        self._trim_delay(now)
        v_cmd = self._delay[0][1]
        if abs(v_cmd) < 1e-6:
            # a zero target: the speed controller brakes, never into reverse
            self.speed *= math.exp(-dt / TAU_BRAKE_S)
            self.accel = 0.0
        else:
            zeta, wn = 0.375, 1.88
            self.accel += (wn * wn * (v_cmd - self.speed) - 2 * zeta * wn * self.accel) * dt
            self.speed += self.accel * dt
        # the yaw rate: ~95 % of the command, saturating (50 % of 1 rad/s), car-like
        want = 0.95 * tgt.yaw_rate
        cap = min(YAW_RATE_MAX, KAPPA_MAX * abs(self.speed))
        want = max(-cap, min(cap, want))
        self.yaw_rate += (want - self.yaw_rate) * dt / 0.25

    def _trim_delay(self, now: float) -> None:
        """Keep the target of 0.2 s ago at the head (the speed controller's dead time)."""
        while len(self._delay) > 1 and self._delay[1][0] <= now - 0.2:
            self._delay.popleft()

    def _px4(self, now: float, dt: float) -> None:
        tgt = self.target
        if self.mode == PX4_OFFBOARD and now - tgt.tw > self.offboard_loss_s:
            self._text("Failsafe: offboard signal lost, holding", 4)
            self._set_mode(PX4_HOLD, now)
        driving = self.armed and self.mode == PX4_OFFBOARD
        fwd, right, r = (tgt.vx, tgt.vy, tgt.yaw_rate) if driving else (0.0, 0.0, 0.0)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        want_n, want_e = c * fwd - s * right, s * fwd + c * right
        k = dt / 0.3
        self.v_north += (want_n - self.v_north) * k
        self.v_east += (want_e - self.v_east) * k
        self.yaw_rate += (r - self.yaw_rate) * dt / 0.2

    # ------------------------------------------------------------------ for the tests
    def accepted(self) -> list[Setpoint]:
        """Setpoints that drove the vehicle."""
        return [s for s in self.setpoints if s.accepted]

    def mode_at(self, tw: float) -> int:
        """The mode the vehicle was in at wall time ``tw``."""
        mode = INITIALISING if self.kind == ROVER else PX4_MANUAL
        for t, m in self.modes:
            if t <= tw:
                mode = m
        return mode

    def first_mode_after(self, mode: int, tw: float) -> float | None:
        """Wall time the vehicle entered ``mode`` at or after ``tw``."""
        for t, m in self.modes:
            if t >= tw and m == mode:
                return t
        return None

