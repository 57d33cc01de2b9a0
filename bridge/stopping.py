"""How a bridge stops its vehicle: brake with zero setpoints, then HOLD (pure: no I/O).

One path for every cause (the end of the run, stale commands, the emergency stop, the
geofence, a signal, a refused time scale or driving mode). Measured on a real ArduRover
SITL (``../shared/notes/mavlink.md``): Rover's HOLD only zeroes the throttle and centres the
steering, so the vehicle **coasts** (from 1.00 m/s below 0.1 m/s after 4.25 s), while zero
velocity setpoints streamed in GUIDED make its speed controller **brake** (below 0.1 m/s
after 1.43 s, below 0.05 m/s after 1.77 s). So a stop:

1. ``braking``: a zero velocity setpoint at once and on every stream tick, in the driving
   mode (GUIDED / OFFBOARD), until the vehicle reports standing still (its speed below
   :data:`STANDSTILL_M_S` in a LOCAL_POSITION_NED measured after the stop began) or
   :data:`BRAKE_BOUND_S` has passed;
2. ``holding``: HOLD asked (again every ``retry_s``), zeros still streamed, until a HEARTBEAT
   sent after the request shows HOLD;
3. ``held``: nothing more, except that zeros keep going while the emergency stop is latched
   (``keep_zeros``): should anything put the vehicle back in its driving mode, it stays still.

:class:`StopRecord` is the stop as data (cause, the times to standstill, to HOLD asked and
confirmed, the zero setpoints sent) for the status and ``summary.json``; :func:`brake_step`
advances it and says what to send.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

__all__ = ["STANDSTILL_M_S", "BRAKE_BOUND_S", "StopRecord", "StopAction", "brake_step"]

#: Below this measured speed the vehicle stands still, m/s (SITL in HOLD reports ~0.03).
STANDSTILL_M_S = 0.05
#: The longest the bridge brakes before it asks for HOLD anyway, s (SITL needs 1.77 s
#: from 1 m/s; a faster or heavier vehicle more).
BRAKE_BOUND_S = 3.0
#: A measured speed older than this says nothing of the vehicle now, s.
SPEED_FRESH_S = 0.5


@dataclass
class StopRecord:
    """One stop of the vehicle, from its cause to HOLD confirmed.

    Attributes
    ----------
    cause : str
        ``end``, ``stale``, ``estop``, ``geofence``, ``signal`` or ``error``.
    reason : str
        What happened, in words.
    at : float
        Wall time the stop began (its first zero setpoint), Unix s.
    speed_at_start_m_s : float or None
        The vehicle's measured speed then (None: no fresh telemetry).
    phase : str
        ``braking``, ``holding`` or ``held``.
    standstill_after_s : float or None
        When the vehicle reported standing still, s after ``at`` (None: not yet, or the
        bound ran out first).
    bound_reached : bool
        HOLD was asked because :data:`BRAKE_BOUND_S` passed, not because it stood still.
    hold_asked_after_s, hold_confirmed_after_s : float or None
        When HOLD was asked, and shown by a HEARTBEAT, s after ``at``.
    speed_at_hold_m_s : float or None
        The measured speed when HOLD was asked (None: no fresh telemetry): at the bound,
        how far from standing the vehicle was. A Rover's speed controller takes it for
        stopped below ``ATC_STOP_SPEED`` (0.1 m/s) and zeroes the throttle, as HOLD does:
        a stop begun slowly then coasts the last 0.05 m/s (real SITL: 0.35 m/s in
        reverse, 0.051 m/s at the 3 s bound).
    zero_setpoints : int
        Zero setpoints sent for this stop.
    """

    cause: str
    reason: str
    at: float
    speed_at_start_m_s: float | None = None
    phase: str = "braking"
    standstill_after_s: float | None = None
    bound_reached: bool = False
    hold_asked_after_s: float | None = None
    hold_confirmed_after_s: float | None = None
    speed_at_hold_m_s: float | None = None
    zero_setpoints: int = 0

    def to_json(self) -> dict[str, object]:
        """The stop, JSON-ready (``at`` as Unix s)."""
        return asdict(self)


@dataclass(frozen=True)
class StopAction:
    """What the bridge sends on this pass of a stop."""

    zero: bool = False  # a zero velocity setpoint (only on a stream tick)
    ask_hold: bool = False  # MAV_CMD_DO_SET_MODE to HOLD now
    changed: str = ""  # a transition to say in the log ("" for none)


def brake_step(stop: StopRecord, now: float, speed: float | None, speed_tw: float | None,
               in_hold: bool, tick: bool, hold_due: bool, keep_zeros: bool = False
               ) -> StopAction:
    """Advance ``stop`` (in place) by one pass of the bridge's loop.

    Parameters
    ----------
    stop : StopRecord
        The stop under way.
    now : float
        Wall time, s.
    speed, speed_tw : float or None
        The vehicle's newest measured planar speed (m/s) and when it came.
    in_hold : bool
        A HEARTBEAT sent after the last mode request shows HOLD.
    tick : bool
        A stream tick: the moment for a setpoint.
    hold_due : bool
        The retry period of the HOLD request has passed.
    keep_zeros : bool
        The emergency stop is latched: zeros go on after HOLD too.

    Returns
    -------
    StopAction
    """
    changed = ""
    ask = False
    if stop.phase == "braking":
        measured = (speed is not None and speed_tw is not None and speed_tw >= stop.at
                    and now - speed_tw <= SPEED_FRESH_S and math.isfinite(speed))
        if measured and speed < STANDSTILL_M_S:  # type: ignore[operator]
            stop.standstill_after_s = now - stop.at
            changed = f"standing still {stop.standstill_after_s:.2f} s after the stop"
        elif now - stop.at >= BRAKE_BOUND_S:
            stop.bound_reached = True
            moving = "no speed reported" if speed is None else f"{speed:.2f} m/s"
            changed = f"still moving ({moving}) {BRAKE_BOUND_S:g} s after the stop: HOLD anyway"
        if changed:
            stop.phase = "holding"
            stop.hold_asked_after_s = now - stop.at
            fresh = (speed is not None and speed_tw is not None and math.isfinite(speed)
                     and now - speed_tw <= SPEED_FRESH_S)
            stop.speed_at_hold_m_s = float(speed) if fresh else None  # type: ignore[arg-type]
            ask = True
    elif stop.phase == "holding":
        if in_hold:
            stop.phase = "held"
            stop.hold_confirmed_after_s = now - stop.at
            changed = f"vehicle in HOLD {stop.hold_confirmed_after_s:.2f} s after the stop"
        else:
            ask = hold_due
    zero = tick and (stop.phase != "held" or keep_zeros)
    if zero:
        stop.zero_setpoints += 1
    return StopAction(zero=zero, ask_hold=ask, changed=changed)
