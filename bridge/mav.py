"""The MAVLink side of a bridge: one pymavlink connection, its signing, its .tlog, and what
the vehicle last said.

* :class:`Link` opens a pymavlink connection string (``tcp:HOST:PORT``, ``udpin:``,
  ``udpout:``, a serial device ``/dev/ttyUSB0,57600``), MAVLink 2 (``MAVLINK20=1`` is set
  before pymavlink is imported). With a signing key every outgoing message is signed and
  every incoming unsigned or wrongly signed one is rejected: pymavlink returns those as
  ``BAD_DATA`` ("Invalid signature"), which :meth:`Link.poll` counts and drops, never
  passes on. Every message, in and out, is appended to a ``.tlog`` (pymavlink's own
  ``logfile`` for the incoming ones, the send callback for the outgoing ones; the format
  ``mavlogdump.py`` reads: an 8-byte big-endian microsecond timestamp, then the packet).
* :class:`VehicleView` is what the vehicle last reported: HEARTBEAT (mode, armed),
  EKF_STATUS_REPORT flags, SYS_STATUS pre-arm, LOCAL_POSITION_NED, ATTITUDE, COMMAND_ACKs
  and STATUSTEXTs.
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

os.environ.setdefault("MAVLINK20", "1")  # signing needs MAVLink 2; before the import

from nhfleet.agents.errors import ConfigError
from pymavlink import mavutil

mavutil.set_dialect("ardupilotmega")  # reloads the v2.0 dialect if v1 was loaded first
mavlink: Any = mavutil.mavlink

__all__ = ["Link", "VehicleView", "read_signing_key", "mavlink"]

#: Our system id (a ground station) and component (MAV_COMP_ID_MISSIONPLANNER).
GCS_SYSTEM, GCS_COMPONENT = 255, 190


def read_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 32 raw bytes, or 64 hex digits.

    Raises
    ------
    ConfigError
        The file is missing or holds neither.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"--signing-key {p}: cannot read it ({exc.strerror})") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ConfigError(f"--signing-key {p}: must hold a 32-byte key, as 32 raw bytes or 64 "
                          f"hex digits (e.g. `python -c \"import os; print(os.urandom(32)."
                          f"hex())\" > {p.name}`), got {len(raw)} bytes")
    return key


def _harden_signature_check(mav: Any) -> None:
    """Make a wrongly signed packet unable to block the vehicle's genuine stream.

    pymavlink's ``check_signature`` (2.4.x) records a packet's timestamp for its stream
    *before* it checks the signature, so one forged packet with a future timestamp makes
    every genuine packet after it look like a replay and be rejected: a denial of service
    by anyone who can inject on the link. Here the stream's timestamp is put back when the
    signature is wrong (found by tests/test_bridge.py's forged-packet injection).
    """
    original = mav.check_signature

    def check(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        key = (msgbuf[-13], src_system, src_component)
        stamps = mav.signing.stream_timestamps
        before = stamps.get(key)
        ok = original(msgbuf, src_system, src_component)
        if not ok:
            if before is None:
                stamps.pop(key, None)
            else:
                stamps[key] = before
        return ok

    mav.check_signature = check


@dataclass
class VehicleView:
    """The vehicle's latest reports (wall times of arrival, ``None`` before the first)."""

    system: int | None = None
    component: int = 0
    heartbeat_tw: float | None = None
    custom_mode: int = -1
    armed: bool = False
    mav_type: int | None = None
    autopilot: int | None = None
    system_status: int | None = None
    ekf_flags: int | None = None
    prearm_ok: bool | None = None
    position: tuple[float, float, float, float] | None = None  # north, east, vn, ve
    position_tw: float | None = None
    yaw: float | None = None
    yaw_rate: float | None = None
    attitude_tw: float | None = None
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)
    texts: deque[tuple[float, str]] = field(default_factory=lambda: deque(maxlen=20))
    #: STATUSTEXTs received in all (a burst comes within one poll: count, never compare times)
    text_count: int = 0
    #: the newest "PreArm: ..." line while the pre-arm checks fail (ArduPilot repeats its
    #: first failing check every 30 s while disarmed; None once SYS_STATUS reports good)
    prearm_text: str | None = None
    messages: int = 0

    def update(self, msg: Any, now: float) -> None:
        """Take in one message of the vehicle."""
        kind = msg.get_type()
        self.messages += 1
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                return  # another ground station on the link, not the vehicle
            self.system, self.component = msg.get_srcSystem(), msg.get_srcComponent()
            self.heartbeat_tw = now
            self.custom_mode = int(msg.custom_mode)
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.mav_type, self.autopilot = int(msg.type), int(msg.autopilot)
            self.system_status = int(msg.system_status)
        elif kind == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
        elif kind == "SYS_STATUS":
            bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
            if msg.onboard_control_sensors_present & bit:
                self.prearm_ok = bool(msg.onboard_control_sensors_health & bit)
                if self.prearm_ok:
                    self.prearm_text = None
        elif kind == "LOCAL_POSITION_NED":
            self.position = (float(msg.x), float(msg.y), float(msg.vx), float(msg.vy))
            self.position_tw = now
        elif kind == "ATTITUDE":
            self.yaw, self.yaw_rate = float(msg.yaw), float(msg.yawspeed)
            self.attitude_tw = now
        elif kind == "COMMAND_ACK":
            self.acks[int(msg.command)] = (int(msg.result), now)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(
                errors="replace")
            text = text.rstrip("\x00")
            self.texts.append((now, text))
            self.text_count += 1
            if text.startswith("PreArm:") and self.prearm_ok is not True:
                self.prearm_text = text

    def speed(self) -> float | None:
        """The planar speed of the newest LOCAL_POSITION_NED, m/s (None: none yet)."""
        if self.position is None:
            return None
        return float(math.hypot(self.position[2], self.position[3]))

    def heartbeat_age(self, now: float) -> float:
        """Seconds since the vehicle's last HEARTBEAT (inf: none yet)."""
        return float("inf") if self.heartbeat_tw is None else now - self.heartbeat_tw


class Link:
    """One MAVLink connection to one vehicle (use it in a ``with`` block).

    Parameters
    ----------
    device : str
        A pymavlink connection string.
    tlog : str or Path, optional
        Where to write every message in and out.
    signing_key : bytes, optional
        32-byte key: sign outgoing, reject incoming unsigned or wrongly signed.
    source_system : int
        Our MAVLink system id.
    """

    def __init__(self, device: str, tlog: str | Path | None = None,
                 signing_key: bytes | None = None, source_system: int = GCS_SYSTEM) -> None:
        self.device = device
        self.t0 = time.time()
        try:
            self.conn = mavutil.mavlink_connection(
                device, source_system=source_system, source_component=GCS_COMPONENT,
                autoreconnect=True, retries=5)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--mavlink {device}: cannot open it: {exc}") from None
        self.view = VehicleView()
        self.signed = signing_key is not None
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=None)
            _harden_signature_check(self.conn.mav)
        self.rejected = 0  # incoming refused for their signature
        self.bad_data = 0  # other undecodable bytes
        self.sent = 0
        self.received = 0
        #: wall time of the last mode request: a HEARTBEAT older than it says nothing of it
        self.mode_sent_at = -float("inf")
        self.tlog_path = None if tlog is None else Path(tlog)
        self._tlog: IO[bytes] | None = None
        if self.tlog_path is not None:
            self.tlog_path.parent.mkdir(parents=True, exist_ok=True)
            self.conn.setup_logfile(str(self.tlog_path), mode="wb")
            self._tlog = self.conn.logfile
            self.conn.mav.set_send_callback(self._log_sent)

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Flush the .tlog and close the connection."""
        if self._tlog is not None:
            try:
                self._tlog.flush()
            except (OSError, ValueError):
                pass
        try:
            self.conn.close()
        except Exception:  # a closed serial port or socket: nothing left to do
            pass

    def _log_sent(self, msg: Any) -> None:
        """pymavlink's send callback: the packet as sent (signature included) to the .tlog."""
        self.sent += 1
        if self._tlog is not None:
            usec = int(time.time() * 1.0e6) & ~3
            self._tlog.write(struct.pack(">Q", usec) + bytes(msg.get_msgbuf()))

    def flush(self) -> None:
        """Write the .tlog's buffer out (a crash loses at most the last interval)."""
        if self._tlog is not None:
            self._tlog.flush()

    @property
    def time_boot_ms(self) -> int:
        """Milliseconds since this link was opened (the setpoints' time stamp)."""
        return int((time.time() - self.t0) * 1000) & 0xFFFFFFFF

    def poll(self, now: float, limit: int = 200) -> list[Any]:
        """Every message that has arrived (up to ``limit``), signature failures counted and
        dropped, each taken into :attr:`view` first."""
        out = []
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except (OSError, mavutil.mavlink.MAVError):
                self.bad_data += 1
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.rejected += 1
                else:
                    self.bad_data += 1
                continue
            self.received += 1
            self.view.update(msg, now)
            out.append(msg)
        return out

    # ------------------------------------------------------------------ sending
    @property
    def target(self) -> tuple[int, int]:
        """``(system, component)`` of the vehicle (component 0 works, as on SITL)."""
        return (self.view.system or 1), self.view.component

    def heartbeat(self) -> None:
        """Our 1 Hz GCS heartbeat (the vehicle's GCS failsafe watches it)."""
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                     mavlink.MAV_STATE_ACTIVE)

    def command(self, command: int, *params: float) -> None:
        """A COMMAND_LONG (params padded to 7)."""
        p = list(params) + [0.0] * (7 - len(params))
        sysid, comp = self.target
        self.conn.mav.command_long_send(sysid, comp, command, 0, *p)

    def set_mode(self, params: tuple[float, float, float]) -> None:
        """``MAV_CMD_DO_SET_MODE`` with the profile's params 1..3."""
        self.mode_sent_at = time.time()
        self.command(mavlink.MAV_CMD_DO_SET_MODE, *params)

    def arm(self, arm: bool = True) -> None:
        """``MAV_CMD_COMPONENT_ARM_DISARM`` (a normal request: the vehicle's checks apply)."""
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def message_interval(self, message_id: int, interval_s: float) -> None:
        """``MAV_CMD_SET_MESSAGE_INTERVAL`` (param1 id, param2 interval in us)."""
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id),
                     float(int(interval_s * 1e6)))

    def setpoint(self, frame: int, type_mask: int, vx: float, vy: float, yaw_rate: float
                 ) -> None:
        """``SET_POSITION_TARGET_LOCAL_NED``: velocity ``(vx, vy, 0)`` and ``yaw_rate``."""
        sysid, comp = self.target
        self.conn.mav.set_position_target_local_ned_send(
            self.time_boot_ms, sysid, comp, frame, type_mask, 0.0, 0.0, 0.0,
            float(vx), float(vy), 0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rate))
