"""The vehicle side of a bridge: its phases against one MAVLink vehicle (no Zenoh here).

:class:`Driver` owns the :class:`nhfleet.bridge.mav.Link` and walks the phases

``connecting`` / ``waiting`` (what the vehicle does not report yet) -> ``waiting-fleet``
(ready; no fresh command) -> ``engaging`` (taking GUIDED; PX4: streaming 1.5 s first, then
OFFBOARD) -> ``driving`` (a setpoint per stream tick) and, off that path, ``stale``,
``estop``, ``geofence`` (a stop: :mod:`nhfleet.bridge.stopping`), ``released`` (the pilot
took the vehicle: left alone), ``link-lost`` (no HEARTBEAT: the vehicle's own failsafes act).

What it needs of the fleet comes in as a :class:`FleetInput` each pass (the newest
command, whether it is fresh, the emergency stop); what it measures goes out through the
``publish_pose`` callback. Every stop, whatever its cause, goes through :meth:`Driver.halt`:
zero setpoints until the vehicle reports standing still, then HOLD.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from nhfleet.bridge.frames import (
    BodyVelocity,
    Clamped,
    ClampStats,
    PoseAnchor,
    flu_to_frd,
    frd_to_ned,
)
from nhfleet.bridge.mav import Link, mavlink
from nhfleet.bridge.options import BridgeOptions
from nhfleet.bridge.profiles import EKF_CONST_POS_MODE, EKF_POS_HORIZ_ABS
from nhfleet.bridge.stopping import StopRecord, brake_step
from nhfleet.net.wire import State

__all__ = ["Driver", "FleetInput", "TELEMETRY_HZ", "LINK_LOST_S", "RETRY_S",
           "ENGAGE_TIMEOUT_S", "MAX_STOPS_KEPT"]

#: Rate of LOCAL_POSITION_NED and ATTITUDE asked for, Hz.
TELEMETRY_HZ = 20.0
#: A vehicle silent this long is a lost link, s (its own failsafes act: GUIDED stops 3 s
#: after the last setpoint, PX4 after COM_OF_LOSS_T).
LINK_LOST_S = 3.0
#: How often a mode request is repeated until a HEARTBEAT confirms it, s.
RETRY_S = 1.5
#: How long the bridge tries to get the driving mode before it gives up, s.
ENGAGE_TIMEOUT_S = 15.0
#: Stops kept for the status and the summary (the newest ones).
MAX_STOPS_KEPT = 10


@dataclass(frozen=True)
class FleetInput:
    """What the fleet side tells the vehicle side on one pass.

    Attributes
    ----------
    state : State or None
        The robot's newest state.
    fresh : bool
        Its own time is within the stale limit of the fleet's clock now.
    age_s : float
        How far behind the fleet's clock it is, s (inf: none).
    estop : str or None
        The emergency stop's reason while it is latched.
    """

    state: State | None
    fresh: bool
    age_s: float
    estop: str | None


class Driver:
    """One vehicle's phases; :meth:`step` once per pass of the bridge's loop.

    Parameters
    ----------
    opts : BridgeOptions
    link : Link
    command : callable
        ``command(state, age_s) -> (commanded, Clamped)``: the velocity to send for a state
        ``age_s`` wall seconds behind the fleet's clock.
    publish_pose : callable
        ``publish_pose(now, (x, y, theta), (north, east, yaw))``: a measured pose in the
        simulation's frame, once driving has anchored it.
    """

    def __init__(self, opts: BridgeOptions, link: Link,
                 command: Callable[[State, float], tuple[BodyVelocity, Clamped]],
                 publish_pose: Callable[[float, tuple[float, float, float],
                                         tuple[float, float, float]], None]) -> None:
        self.opts, self.link = opts, link
        self.cfg, self.prof = opts.config, opts.profile
        self.robot = self.cfg.robot
        self._command, self._publish_pose = command, publish_pose
        self.stats = ClampStats()
        self.phase = "connecting"
        self.detail = ""
        self.geofence_reason: str | None = None
        self.stopping: StopRecord | None = None  # the stop under way (or held)
        self.stops: list[StopRecord] = []
        self.engage_at: float | None = None
        self.stream_since: float | None = None
        self.anchor: PoseAnchor | None = None
        self.theta_last: float | None = None
        #: the vehicle's newest measured pose in the simulation's frame (once anchored)
        self.sim_pose: tuple[float, float, float] | None = None
        self.last_pose_tw: float | None = None
        self.poses = 0
        self.watchdog_ages: list[float] = []  # age of the newest command at each stale stop
        self.geofence_stops = 0
        self.overrides = 0
        self.arm_requests = 0
        self.armed_seen = False  # once armed, a disarm is the pilot's: never re-armed
        self._arm_sent_at = math.inf
        self._armed_at = -math.inf  # when the bridge learnt it was armed (ACK or HEARTBEAT)
        self.arm_refusals: list[str] = []
        self.link_losses = 0
        self.stale_ticks = 0  # stream ticks with nothing fresh to send (nothing was sent)
        self.zero_setpoints = 0
        self.waiting_for: list[str] = []
        self.errors: list[str] = []
        self._last_request: dict[str, float] = {}
        self._texts_relayed = 0

    # ---------------------------------------------------------------- helpers
    def say(self, text: str) -> None:
        """One line of the bridge's log."""
        print(f"bridge {self.robot}: {text}", file=sys.stderr, flush=True)

    def _every(self, what: str, period: float, now: float) -> bool:
        """True at most once per ``period`` s for ``what`` (request retries)."""
        if now - self._last_request.get(what, -math.inf) >= period:
            self._last_request[what] = now
            return True
        return False

    def set_phase(self, phase: str, detail: str = "") -> None:
        """Enter ``phase`` (said in the log when it or its detail changes)."""
        if phase != self.phase or detail != self.detail:
            self.say(f"{phase}{': ' + detail if detail else ''}")
        self.phase, self.detail = phase, detail

    def mode_name(self) -> str:
        """The vehicle's mode, by name."""
        v = self.link.view
        return "none" if v.custom_mode < 0 else self.prof.mode_name(v.custom_mode)

    def _heard_since_request(self) -> bool:
        """A HEARTBEAT came after the last mode request (an older one shows the old mode)."""
        tw = self.link.view.heartbeat_tw
        return tw is not None and tw > self.link.mode_sent_at

    def _in(self, wanted: tuple[float, float, float]) -> bool:
        """The vehicle reports the mode ``wanted`` asks for, in a HEARTBEAT sent after the
        last request (so a HOLD asked for is never taken for a pilot's)."""
        v = self.link.view
        return v.custom_mode >= 0 and self._heard_since_request() and \
            self.prof.is_mode(v.custom_mode, wanted)

    @staticmethod
    def _mode_value(params: tuple[float, float, float]) -> int:
        """The HEARTBEAT custom mode that DO_SET_MODE ``params`` ask for (for names)."""
        main, sub = int(params[1]), int(params[2])
        return main if sub == 0 and main != 6 else (main << 16) | (sub << 24)

    # ---------------------------------------------------------------- the vehicle's reports
    def pump(self, now: float) -> None:
        """Read what the vehicle sent; relay its STATUSTEXTs (every one of a burst)."""
        self.link.poll(now)
        v = self.link.view
        new = v.text_count - self._texts_relayed
        if new > 0:
            kept = list(v.texts)
            if new > len(kept):
                self.say(f"vehicle says: ({new - len(kept)} earlier lines lost in a burst)")
            for _tw, text in kept[-new:] if new <= len(kept) else kept:
                self.say(f"vehicle says: {text}")
            self._texts_relayed = v.text_count
        self._on_telemetry(now)

    def _readiness(self) -> list[str]:
        """What the vehicle does not report yet (empty: ready)."""
        v, missing = self.link.view, []
        if v.heartbeat_tw is None:
            return [f"a HEARTBEAT from the vehicle on {self.link.device}"]
        if self.prof.initialising_mode is not None and \
                v.custom_mode == self.prof.initialising_mode:
            missing.append(f"the vehicle to finish initialising (custom mode {v.custom_mode})")
        if self.prof.uses_ekf_report:
            f = v.ekf_flags
            if f is None:
                missing.append("an EKF_STATUS_REPORT")
            else:
                if not f & EKF_POS_HORIZ_ABS:
                    missing.append("the EKF's absolute horizontal position "
                                   "(EKF_STATUS_REPORT flag 0x10)")
                if f & EKF_CONST_POS_MODE:
                    missing.append("the EKF out of constant-position mode (flag 0x80 set)")
        if v.prearm_ok is not True:
            # what fails, in the vehicle's words: a check that never passes (an
            # uncalibrated accelerometer, say) is then plain from the bridge's log and status
            says = f'; the vehicle says "{v.prearm_text}"' if v.prearm_text else ""
            missing.append(f"the pre-arm checks to pass (SYS_STATUS pre-arm bit{says})"
                           if v.prearm_ok is False else
                           f"a SYS_STATUS with the pre-arm bit{says}")
        if v.position_tw is None:
            missing.append("LOCAL_POSITION_NED")
        if v.attitude_tw is None:
            missing.append("ATTITUDE")
        return missing

    def _request_streams(self, now: float) -> None:
        """Ask for the messages the bridge reads at its rates: once (a vehicle streams
        them at its own default rate already, a few Hz), then every 5 s while one is
        missing."""
        v = self.link.view
        wanted = {mavlink.MAVLINK_MSG_ID_SYS_STATUS: (1.0, v.prearm_ok is None)}
        if self.prof.uses_ekf_report:
            wanted[mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT] = (1.0, v.ekf_flags is None)
        dt = 1.0 / TELEMETRY_HZ
        wanted[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = (
            dt, v.position_tw is None or now - v.position_tw > 1.0)
        wanted[mavlink.MAVLINK_MSG_ID_ATTITUDE] = (
            dt, v.attitude_tw is None or now - v.attitude_tw > 1.0)
        for mid, (interval, missing) in wanted.items():
            key = f"interval-{mid}"
            if (missing or key not in self._last_request) and self._every(key, 5.0, now):
                self.link.message_interval(mid, interval)

    def _on_telemetry(self, now: float) -> None:
        """The geofence check and the measured pose, once per new LOCAL_POSITION_NED."""
        v = self.link.view
        if v.position is None or v.yaw is None or v.position_tw == self.last_pose_tw:
            return
        self.last_pose_tw = v.position_tw
        north, east, vn, ve = v.position
        fence = self.opts.geofence
        if fence is not None and self.geofence_reason is None:
            why = fence.violation(north, east, vn, ve)
            if why is not None:
                self.geofence_reason = why
                self.geofence_stops += 1
        if self.anchor is not None:
            pose = self.anchor.to_sim(north, east, v.yaw, self.theta_last)
            self.theta_last = pose[2]
            self.sim_pose = pose
            self._publish_pose(now, pose, (north, east, v.yaw))
            self.poses += 1

    def _set_anchor(self, state: State) -> None:
        """Pair the robot's simulated pose with the vehicle's, once, as driving begins."""
        v = self.link.view
        if self.anchor is not None or v.position is None or v.yaw is None:
            return
        q = state.q
        self.anchor = PoseAnchor(float(q[0]), float(q[1]), float(q[2]), v.position[0],
                                 v.position[1], v.yaw, self.cfg.scale_m_per_m)
        self.theta_last = float(q[2])
        self.sim_pose = (float(q[0]), float(q[1]), float(q[2]))
        self.say(f"anchor: simulated ({q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f}) = vehicle NED "
                 f"({v.position[0]:.3f}, {v.position[1]:.3f}), yaw {v.yaw:.3f}")

    # ---------------------------------------------------------------- sending
    def _send(self, v: BodyVelocity) -> bool:
        """One setpoint of body velocity ``v`` in the profile's frame; False if the profile
        needs the vehicle's yaw and there is none yet."""
        vx, vy, r = flu_to_frd(v)
        if self.prof.needs_attitude:
            yaw = self.link.view.yaw
            if yaw is None:
                return False
            vx, vy = frd_to_ned(vx, vy, yaw)
        elif not self.prof.lateral:
            vy = 0.0  # a Rover in GUIDED never moves sideways: never ask it to
        self.link.setpoint(self.prof.frame, self.prof.type_mask, vx, vy, r)
        return True

    def _zero(self) -> None:
        self._send(BodyVelocity(0.0, 0.0, 0.0))
        self.zero_setpoints += 1

    def _stream_tick(self, now: float, fleet: FleetInput) -> None:
        """One setpoint from the newest state, if it is fresh; never a stale one."""
        if fleet.state is None or not fleet.fresh:
            self.stale_ticks += 1
            return
        cmd, out = self._command(fleet.state, fleet.age_s)
        if self._send(out.sent):
            self.stats.add(cmd, out, 1.0 / self.cfg.rate_hz)
            if self.stream_since is None:
                self.stream_since = now

    def streaming(self) -> bool:
        """Whether a stream tick sends a command now."""
        if self.stopping is not None:
            return False
        if self.phase == "driving":
            return True
        return self.phase == "engaging" and (self.prof.prestream_s > 0 or
                                             self._in(self.prof.drive_mode))

    # ---------------------------------------------------------------- stopping
    def halt(self, cause: str, reason: str, now: float) -> None:
        """Begin a stop (one at a time): a zero setpoint at once, then zeros on every tick
        until the vehicle stands still (or the bound), then HOLD (:mod:`.stopping`)."""
        self.stream_since = None
        self.engage_at = None
        if self.stopping is not None:
            return
        v = self.link.view
        speed = v.speed() if v.position_tw is not None and now - v.position_tw < 0.5 else None
        self.stopping = StopRecord(cause=cause, reason=reason, at=now,
                                   speed_at_start_m_s=speed)
        self.stops.append(self.stopping)
        del self.stops[:-MAX_STOPS_KEPT]
        self.say(f"stopping the vehicle: {reason} (zero velocity until it stands still, "
                 "then HOLD)")
        self._zero()
        self.stopping.zero_setpoints += 1

    def stop_pass(self, now: float, tick: bool, keep_zeros: bool) -> None:
        """Advance the stop under way: zeros, standstill, HOLD, its confirmation."""
        stop = self.stopping
        if stop is None:
            return
        v = self.link.view
        retry = stop.phase == "holding" and self._every("hold", RETRY_S, now)
        act = brake_step(stop, now, v.speed(), v.position_tw, self._in(self.prof.hold_mode),
                         tick and now > stop.at, retry, keep_zeros)
        if act.changed:
            self.say(act.changed)
        if act.zero:
            self._zero()
        if act.ask_hold:
            self._last_request["hold"] = now
            self.link.set_mode(self.prof.hold_mode)

    def resume(self) -> None:
        """Leave a stop whose cause is gone (the vehicle stays where the stop left it until
        re-engaged)."""
        self.stopping = None

    @property
    def hold_confirmed(self) -> bool:
        """The stop under way has HOLD confirmed."""
        return self.stopping is not None and self.stopping.phase == "held"

    # ---------------------------------------------------------------- the phases
    def step(self, now: float, tick: bool, fleet: FleetInput) -> None:
        """One pass: the phase's work, then a setpoint if ``tick`` and streaming."""
        self._step(now, fleet)
        if tick and self.streaming():
            self._stream_tick(now, fleet)
        if self.stopping is not None and self.phase != "released":
            self.stop_pass(now, tick, keep_zeros=fleet.estop is not None)

    def _step(self, now: float, fleet: FleetInput) -> None:
        v = self.link.view
        if v.heartbeat_tw is not None and v.heartbeat_age(now) > LINK_LOST_S and \
                self.phase not in ("link-lost", "waiting"):
            self.link_losses += 1
            self.set_phase("link-lost", f"no HEARTBEAT for {LINK_LOST_S:g} s: the "
                           "vehicle's own failsafes act; waiting for the link")
            self.stream_since = self.engage_at = None
        if self.phase == "link-lost":
            if v.heartbeat_age(now) < 1.0:
                self.set_phase("waiting", "the link is back")
            return
        if self.phase == "released":
            return
        if fleet.estop is not None or self.geofence_reason:
            cause = "estop" if fleet.estop is not None else "geofence"
            reason = (f"emergency stop: {fleet.estop}" if fleet.estop is not None else
                      f"geofence: {self.geofence_reason}")
            self.halt(cause, reason, now)
            self.set_phase(cause, reason)
            return
        if self.phase == "estop":  # cleared
            self.resume()
            self.set_phase("waiting-fleet", "emergency stop cleared")
        if self.phase in ("connecting", "waiting"):
            self._request_streams(now)
            missing = self._readiness()
            if missing:
                self.waiting_for = missing
                self.set_phase("waiting", "waiting for " + "; ".join(missing))
                return
            self.waiting_for = []
            self.set_phase("waiting-fleet", "vehicle ready (" + self.mode_name() + ", " +
                           ("armed" if v.armed else "disarmed") + "); waiting for "
                           f"robot {self.robot}'s states")
        if self.phase == "waiting-fleet":
            if fleet.state is not None and fleet.fresh:
                self.set_phase("engaging", "taking " + self.prof.mode_name(
                    self._mode_value(self.prof.drive_mode)))
                self.resume()
                self.engage_at = now
            return
        if self.phase == "stale":
            if fleet.fresh:
                self.resume()
                self.engage_at = now
                self.set_phase("engaging", "fresh commands again")
            return
        if self.phase in ("engaging", "driving") and not fleet.fresh:
            self.watchdog_ages.append(fleet.age_s)
            self.halt("stale", f"commands stale (the newest state is {fleet.age_s:.2f} s "
                      "behind the fleet's clock)", now)
            self.set_phase("stale", "braking, then HOLD; waiting for fresh commands")
            return
        if self.phase == "engaging":
            self._engage(now, fleet)
        elif self.phase == "driving":
            self._drive(now)

    def _drive(self, now: float) -> None:
        v = self.link.view
        if self._heard_since_request() and not self._in(self.prof.drive_mode):
            self.overrides += 1
            drive = self.prof.mode_name(self._mode_value(self.prof.drive_mode))
            self.set_phase("released", f"the vehicle left {drive} for {self.mode_name()} "
                           "without the bridge asking: not taking it back")
            self.stream_since = None
            return
        if self.armed_seen and not v.armed and (v.heartbeat_tw or 0.0) > self._armed_at:
            # disarmed by its pilot or its own failsafe: never re-armed by the bridge
            self.overrides += 1
            self.set_phase("released", "the vehicle was disarmed without the bridge asking: "
                           "not arming it again")
            self.stream_since = None
            return
        if v.armed:
            self.armed_seen, self._armed_at = True, v.heartbeat_tw or now
        elif self.cfg.arm and not self.armed_seen:
            self._arm(now)
        self.set_phase("driving", self._driving_detail())

    def _driving_detail(self) -> str:
        """What the vehicle is doing now (the status says what happened last)."""
        v = self.link.view
        if v.armed:
            armed = "armed"
        elif self.armed_seen:
            armed = "arm accepted, waiting for a HEARTBEAT to show it"
        elif self.cfg.arm:
            armed = "disarmed: arming (--arm)"
        else:
            armed = "disarmed: waiting for the vehicle to be armed by its operator (or pass --arm)"
        return f"{self.mode_name()}, {armed}"

    def _engage(self, now: float, fleet: FleetInput) -> None:
        assert self.engage_at is not None and fleet.state is not None
        v = self.link.view
        if now - self.engage_at > ENGAGE_TIMEOUT_S:
            self.errors.append("the vehicle did not take the driving mode")
            self.halt("error", "the vehicle did not take the driving mode in "
                      f"{ENGAGE_TIMEOUT_S:g} s", now)
            self.set_phase("stale", "the driving mode was refused; see the vehicle's "
                           "STATUSTEXTs")
            return
        if self.prof.prestream_s > 0 and (self.stream_since is None or
                                          now - self.stream_since < self.prof.prestream_s):
            return  # PX4: setpoints stream (the tick does it) before the switch
        if not self._in(self.prof.drive_mode):
            if self._every("mode", RETRY_S, now):
                self.link.set_mode(self.prof.drive_mode)
            return
        if v.armed:
            self.armed_seen, self._armed_at = True, v.heartbeat_tw or now
        elif self.cfg.arm and not self.armed_seen:
            self._arm(now)
        self._set_anchor(fleet.state)
        self.set_phase("driving", self._driving_detail())

    def _arm(self, now: float) -> None:
        """Ask to arm every 2 s until it is accepted; once the vehicle accepted (its ACK
        comes before the HEARTBEAT that shows it armed), never again."""
        ack = self.link.view.acks.get(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        if ack is not None and ack[0] == mavlink.MAV_RESULT_ACCEPTED and \
                ack[1] >= self._arm_sent_at:
            self.armed_seen, self._armed_at = True, ack[1]
            return
        if self._every("arm", 2.0, now):
            self._arm_sent_at = now
            if ack is not None and ack[0] != mavlink.MAV_RESULT_ACCEPTED and \
                    ack[1] > now - 2.5:
                texts = [t for tw, t in self.link.view.texts if tw > now - 3.0]
                self.arm_refusals.append(f"result {ack[0]}: {'; '.join(texts) or '-'}")
            self.arm_requests += 1
            self.link.arm(True)

    # ---------------------------------------------------------------- status
    def status_extra(self, now: float) -> dict[str, Any]:
        """The vehicle side's figures of the status (and of the run summary)."""
        v, link = self.link.view, self.link
        ages = self.watchdog_ages
        last = self.stops[-1] if self.stops else None
        return {
            "phase": self.phase, "profile": self.prof.name, "mavlink": link.device,
            "waiting_for": self.waiting_for,
            "vehicle": {"mode": v.custom_mode, "mode_name": self.mode_name(),
                        "armed": v.armed, "type": v.mav_type, "autopilot": v.autopilot,
                        "ekf_flags": v.ekf_flags, "prearm_ok": v.prearm_ok,
                        "speed_m_s": v.speed(),
                        "heartbeat_age_s": None if v.heartbeat_tw is None
                        else now - v.heartbeat_tw,
                        "statustexts": [t for _tw, t in list(v.texts)[-8:]]},
            "stream": {"rate_hz": self.cfg.rate_hz, "stale_ticks": self.stale_ticks,
                       "zero_setpoints": self.zero_setpoints, **self.stats.to_json()},
            "limits": {"scale_m_per_m": self.cfg.scale_m_per_m,
                       "max_speed_m_s": self.cfg.max_speed_m_s,
                       "max_yaw_rate_rad_s": self.cfg.max_yaw_rate_rad_s},
            "safety": {"stale_after_s": self.cfg.stale_after_s,
                       "watchdog_stops": len(ages),
                       "watchdog_age_at_stop_max_s": max(ages) if ages else None,
                       "geofence": None if self.opts.geofence is None else
                       self.geofence_reason or "inside",
                       "geofence_stops": self.geofence_stops,
                       "pilot_overrides": self.overrides,
                       "halt": None if self.stopping is None else self.stopping.reason,
                       "hold_confirmed": self.hold_confirmed,
                       "link_losses": self.link_losses},
            "stop": None if last is None else last.to_json(),
            "stops": [s.to_json() for s in self.stops],
            "arming": {"arm": self.cfg.arm, "requests": self.arm_requests,
                       "refusals": self.arm_refusals[-5:]},
            "signing": {"enabled": link.signed, "rejected_incoming": link.rejected,
                        "bad_data": link.bad_data},
            "mavlink_messages": {"sent": link.sent, "received": link.received},
            "feedback": {"enabled": bool(self.cfg.feedback_kind),
                         "kind": self.cfg.feedback_kind or None, "poses": self.poses,
                         "anchor": None if self.anchor is None else self.anchor.__dict__},
            "tlog": None if link.tlog_path is None else str(link.tlog_path),
        }
