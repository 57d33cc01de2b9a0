"""What differs between autopilots: modes, setpoint frame and mask, readiness, PX4's rules.

Two profiles, both from the notes of ``../shared/notes/mavlink.md`` (ArduPilot Rover measured
on a real SITL, PX4 from its offboard rules):

* ``ardupilot-rover``: GUIDED is custom mode 15, set with ``MAV_CMD_DO_SET_MODE`` (param1 =
  1, custom mode enabled; param2 = 15); HOLD is 4; setpoints are
  ``SET_POSITION_TARGET_LOCAL_NED`` in ``MAV_FRAME_BODY_NED`` (8) with type_mask 1511
  (velocity + yaw rate; position, acceleration and yaw ignored: an unmasked acceleration is
  refused with "Ignoring ..."), ``vy = 0`` because a Rover in GUIDED never moves sideways.
  Ready when the EKF has an absolute horizontal position (EKF_STATUS_REPORT flag 0x10) and
  is not in constant-position mode (0x80 clear), and SYS_STATUS reports the pre-arm checks
  good. Custom mode 16 is "initialising".
* ``px4``: OFFBOARD is main mode 6 (param2 = 6), HOLD is AUTO (4) / LOITER (3); setpoints in
  ``MAV_FRAME_LOCAL_NED`` (1) with type_mask 1479 (vx, vy, vz + yaw rate; vz = 0), the body
  velocity rotated into NED by the vehicle's measured yaw (so ATTITUDE is required), lateral
  velocity honoured (holonomic bases); setpoints must stream for more than 1 s before the
  switch and always at more than 2 Hz. Ready when SYS_STATUS reports pre-arm good and the
  vehicle reports a local position.
"""

from __future__ import annotations

from dataclasses import dataclass

from nhfleet.net.config.bridge import LATERAL

__all__ = ["Profile", "PROFILES", "ARDUPILOT_ROVER", "PX4", "profile",
           "MAV_FRAME_LOCAL_NED", "MAV_FRAME_BODY_NED", "MASK_VELOCITY_YAW_RATE",
           "MASK_VELOCITY3_YAW_RATE", "EKF_POS_HORIZ_ABS", "EKF_CONST_POS_MODE",
           "SYS_STATUS_PREARM_CHECK"]

#: MAVLink frames used.
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
#: Velocity (vx, vy) + yaw rate; position, vz, acceleration and yaw ignored (ArduPilot).
MASK_VELOCITY_YAW_RATE = 1511
#: Velocity (vx, vy, vz) + yaw rate (PX4 takes a velocity setpoint only with all three).
MASK_VELOCITY3_YAW_RATE = 1479
#: EKF_STATUS_REPORT flags: absolute horizontal position; constant-position (no GPS) mode.
EKF_POS_HORIZ_ABS = 0x10
EKF_CONST_POS_MODE = 0x80
#: MAV_SYS_STATUS_PREARM_CHECK: SYS_STATUS "pre-arm checks good" bit.
SYS_STATUS_PREARM_CHECK = 0x10000000


@dataclass(frozen=True)
class Profile:
    """One autopilot's conventions.

    Attributes
    ----------
    name : str
        ``ardupilot-rover`` or ``px4``.
    frame, type_mask : int
        Of every ``SET_POSITION_TARGET_LOCAL_NED``.
    lateral : bool
        Whether the vehicle follows a lateral velocity.
    drive_mode, hold_mode : tuple of float
        ``MAV_CMD_DO_SET_MODE`` params 1..3 of the driving mode and of HOLD.
    prestream_s : float
        Setpoints to stream before asking for the driving mode (PX4: > 1 s).
    min_rate_hz : float
        The stream rate below which the vehicle drops out (PX4: 2 Hz); refused below it.
    needs_attitude : bool
        The setpoint needs the vehicle's yaw (a LOCAL_NED frame).
    uses_ekf_report : bool
        Readiness includes EKF_STATUS_REPORT's flags (ArduPilot).
    initialising_mode : int or None
        The custom mode a booting vehicle reports.
    """

    name: str
    frame: int
    type_mask: int
    lateral: bool
    drive_mode: tuple[float, float, float]
    hold_mode: tuple[float, float, float]
    prestream_s: float
    min_rate_hz: float
    needs_attitude: bool
    uses_ekf_report: bool
    initialising_mode: int | None

    def mode_of(self, custom_mode: int) -> tuple[int, int]:
        """``(main, sub)`` of a HEARTBEAT custom mode (ArduPilot: ``(mode, 0)``)."""
        if self.name == "px4":
            return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return int(custom_mode), 0

    def is_mode(self, custom_mode: int, wanted: tuple[float, float, float]) -> bool:
        """Whether a HEARTBEAT's custom mode is the mode that ``wanted`` asks for."""
        main, sub = self.mode_of(custom_mode)
        if self.name == "px4":
            return main == int(wanted[1]) and (int(wanted[2]) == 0 or sub == int(wanted[2]))
        return main == int(wanted[1])

    def mode_name(self, custom_mode: int) -> str:
        """A readable name of a custom mode."""
        main, sub = self.mode_of(custom_mode)
        if self.name == "px4":
            names = {(6, 0): "OFFBOARD", (4, 3): "HOLD", (1, 0): "MANUAL"}
            return names.get((main, sub), names.get((main, 0), f"main {main} sub {sub}"))
        return {0: "MANUAL", 4: "HOLD", 15: "GUIDED", 16: "INITIALISING"}.get(
            main, f"mode {main}")


ARDUPILOT_ROVER = Profile(
    name="ardupilot-rover", frame=MAV_FRAME_BODY_NED, type_mask=MASK_VELOCITY_YAW_RATE,
    lateral=LATERAL["ardupilot-rover"], drive_mode=(1.0, 15.0, 0.0), hold_mode=(1.0, 4.0, 0.0),
    prestream_s=0.0, min_rate_hz=0.0, needs_attitude=False, uses_ekf_report=True,
    initialising_mode=16)
PX4 = Profile(
    name="px4", frame=MAV_FRAME_LOCAL_NED, type_mask=MASK_VELOCITY3_YAW_RATE,
    lateral=LATERAL["px4"],
    drive_mode=(1.0, 6.0, 0.0), hold_mode=(1.0, 4.0, 3.0), prestream_s=1.5, min_rate_hz=2.0,
    needs_attitude=True, uses_ekf_report=False, initialising_mode=None)
#: Every profile by name.
PROFILES: dict[str, Profile] = {p.name: p for p in (ARDUPILOT_ROVER, PX4)}


def profile(name: str) -> Profile:
    """The profile called ``name`` (KeyError naming the known ones)."""
    try:
        return PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown profile {name!r}; known: {sorted(PROFILES)}") from None
