"""The MAVLink bridge of one robot: ``nhfleet bridge CONFIG --robot I --mavlink CONN``.

It joins a running realtime fleet, listens to robot ``I``'s states
(``<prefix>/robot/<I>/state``) and streams the robot's velocity to one autopilot
(ArduPilot Rover or PX4) over pymavlink. What it does, in order:

1. open the MAVLink connection (signed with ``--signing-key``; every message to the
   ``.tlog``) and send a GCS HEARTBEAT at 1 Hz from then on;
2. wait until the vehicle is ready **as it tells it**, saying what it waits for (status
   ``waiting`` with the list in ``detail``): its HEARTBEAT, the end of initialising (custom
   mode 16), EKF_STATUS_REPORT with flag 0x10 set and 0x80 clear (ArduPilot), SYS_STATUS
   pre-arm good, and LOCAL_POSITION_NED / ATTITUDE where needed (requested with
   ``MAV_CMD_SET_MESSAGE_INTERVAL``). Arming checks are never disabled;
3. wait for the robot's first fresh state, then take the driving mode (Rover: GUIDED via
   ``MAV_CMD_DO_SET_MODE``; PX4: stream setpoints for 1.5 s first, then OFFBOARD), and arm
   only with ``--arm`` (a refusal is logged with the vehicle's STATUSTEXT, and retried);
4. stream at ``--rate`` Hz (default 10) the body velocity of the plant (2) under the newest
   state's ``nu``, scaled and clamped (:mod:`nhfleet.bridge.frames`), as
   ``SET_POSITION_TARGET_LOCAL_NED`` in the profile's frame and mask
   (:mod:`nhfleet.bridge.profiles`).

Safety (:mod:`nhfleet.bridge.safety`), whatever the vehicle does:

* **watchdog**: once no new state has come for ``stale_after_s`` (0.2 s), a zero velocity at
  once, then HOLD; a stale setpoint is never re-sent. Fresh states again: it re-engages;
* **emergency stop**: an ``estop`` on ``<prefix>/control/estop`` stops it the same way and
  latches until an ``estop`` with ``engaged = false``;
* **geofence**: leaving (or about to leave) the circle/polygon stops it; latched;
* **pilot override**: if the vehicle leaves the driving mode without the bridge asking,
  the bridge stops streaming and does not take the mode back;
* **end of the run** (the robot's last sample, the emulator's ``stop``, ``control/stop``,
  SIGTERM): zero velocity, HOLD, exit 0.

Status (``<prefix>/robot/<I>/bridge/status``, 1 Hz): the phase, what it waits for, the
vehicle's mode and arming, clamping figures (time clamped, lateral velocity not followed,
commanded-vs-sent difference), the safety counters and the signing rejections. With
The measured pose goes to ``<prefix>/robot/<I>/bridge/pose`` in the simulation's frame
(:class:`nhfleet.bridge.frames.PoseAnchor`) once driving begins, for the summary's measured-versus-
simulated path; with ``--feedback`` it is marked for the agent, which (with its own
``--feedback``, or ``feedback = true`` in the ``[[bridge]]`` table) uses it in place of its
simulated ``(x, y, theta)``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import zenoh
from nhfleet.agents.errors import ConfigError
from nhfleet.bridge.frames import (
    BodyVelocity,
    ClampStats,
    PoseAnchor,
    body_velocity,
    clamp,
    flu_to_frd,
    frd_to_ned,
    scaled,
)
from nhfleet.bridge.mav import Link, mavlink, read_signing_key
from nhfleet.bridge.profiles import (
    EKF_CONST_POS_MODE,
    EKF_POS_HORIZ_ABS,
    PROFILES,
    Profile,
)
from nhfleet.bridge.safety import EstopLatch, Geofence, Watchdog
from nhfleet.net.checks import MalformedLog
from nhfleet.net.config.bridge import BridgeConfig, bridge_of
from nhfleet.net.config.runtime import RuntimeConfig, add_run_arguments, resolve_run
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.estop import ask_estop
from nhfleet.net.lifecycle import StopFlag, process_main
from nhfleet.net.session import Mailbox, open_session, put_options
from nhfleet.net.wire import (
    Estop,
    Go,
    Keys,
    Pose,
    State,
    Status,
    Stop,
    WireError,
    parse,
    parse_state,
)

__all__ = ["BridgeOptions", "Bridge", "add_arguments", "run", "main", "options_of"]

#: Wall seconds between two status reports.
STATUS_INTERVAL_S = 1.0
#: Rate of LOCAL_POSITION_NED and ATTITUDE asked for when the bridge needs them, Hz.
TELEMETRY_HZ = 20.0
#: A vehicle silent this long is a lost link, s (its own failsafes act: GUIDED stops 3 s
#: after the last setpoint, PX4 after COM_OF_LOSS_T).
LINK_LOST_S = 3.0
#: How often a mode request is repeated until a HEARTBEAT (1 Hz) confirms it, s.
RETRY_S = 1.5
#: How long the bridge tries to get the driving mode before it gives up, s.
ENGAGE_TIMEOUT_S = 15.0


@dataclass(frozen=True)
class BridgeOptions:
    """Everything one bridge runs with: its ``[[bridge]]`` table under the CLI flags."""

    config: BridgeConfig
    profile: Profile
    tlog: Path | None
    signing_key: bytes | None
    geofence: Geofence | None

    @property
    def needs_telemetry(self) -> bool:
        """Whether the bridge reads LOCAL_POSITION_NED and ATTITUDE: always, for the
        measured pose (published for the summary's measured-vs-simulated path; the agent
        uses it only with ``--feedback``), the geofence and PX4's NED frame."""
        return True


class Bridge:
    """One robot's bridge; :meth:`run` is its main loop."""

    def __init__(self, scenario: Scenario, rc: RuntimeConfig, opts: BridgeOptions,
                 session: zenoh.Session, link: Link, stop: StopFlag) -> None:
        self.sc, self.rc, self.opts, self.session, self.link, self.stop = \
            scenario, rc, opts, session, link, stop
        self.cfg = opts.config
        self.robot = self.cfg.robot
        self.prof = opts.profile
        self.keys = Keys(rc.prefix)
        self.mail = Mailbox()
        self.malformed = MalformedLog()
        self.watchdog = Watchdog(self.cfg.stale_after_s)
        self.estop = EstopLatch()
        self.geofence_reason: str | None = None
        self.stats = ClampStats()
        self.phase = "connecting"
        self.detail = ""
        self.state: State | None = None
        self.state_seq = -1
        self.t0_wall: float | None = None
        self.end_reason: str | None = None
        self.halt_reason: str | None = None
        self.halt_at: float | None = None
        self.hold_confirmed = False
        self.engage_at: float | None = None
        self.stream_since: float | None = None
        self.anchor: PoseAnchor | None = None
        self.theta_last: float | None = None
        self.last_pose_tw: float | None = None
        self.poses = 0
        self.watchdog_stops: list[float] = []  # age of the newest command at each stop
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
        self._text_tw = -math.inf

    # ---------------------------------------------------------------- helpers
    def _say(self, text: str) -> None:
        print(f"bridge {self.robot}: {text}", file=sys.stderr, flush=True)

    def _every(self, what: str, period: float, now: float) -> bool:
        """True at most once per ``period`` s for ``what`` (request retries)."""
        if now - self._last_request.get(what, -math.inf) >= period:
            self._last_request[what] = now
            return True
        return False

    def _set_phase(self, phase: str, detail: str = "") -> None:
        if phase != self.phase or detail != self.detail:
            self._say(f"{phase}{': ' + detail if detail else ''}")
        self.phase, self.detail = phase, detail

    def _mode_name(self) -> str:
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

    # ---------------------------------------------------------------- fleet messages
    def _pump_fleet(self, now: float) -> None:
        for item in self.mail.drain():
            try:
                self._handle(item.key, item.payload, now)
            except Exception as exc:  # no message may end the bridge
                self.malformed(f"{item.key}: handling failed: {type(exc).__name__}: {exc}")

    def _handle(self, key: str, payload: bytes, now: float) -> None:
        ks = self.keys
        if key == ks.state(self.robot):
            msg = parse_state(payload, self.robot, self.sc.n)
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            elif isinstance(msg, State) and msg.seq > self.state_seq:
                self.state, self.state_seq = msg, int(msg.seq)
                self.watchdog.feed(now)
                if msg.last:
                    self.end_reason = f"the robot's last sample (t = {msg.t:.2f} s)"
        elif key == ks.control_estop:
            msg = parse(payload, ("estop",))
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            elif isinstance(msg, Estop):
                self._take_estop(msg)
        elif key in (ks.control_stop, ks.clock(self.robot)):
            msg = parse(payload, None)
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            elif isinstance(msg, Stop):
                self.end_reason = f"stop: {msg.reason or 'stop'}"
            elif isinstance(msg, Go):
                self.t0_wall = float(msg.t0_wall)
                if abs(float(msg.time_scale) - self.rc.time_scale) > 1e-12:
                    # every velocity sent would be off by the ratio: refuse to drive
                    why = (f"the fleet runs at time_scale {msg.time_scale:g}, this bridge "
                           f"was started with {self.rc.time_scale:g}: start it with the "
                           "fleet's config and options")
                    self.errors.append(why)
                    self.end_reason = why

    # ---------------------------------------------------------------- vehicle
    def _pump_vehicle(self, now: float) -> None:
        self.link.poll(now)
        for tw, text in list(self.link.view.texts):
            if tw > self._text_tw:  # relay each STATUSTEXT to the log once
                self._text_tw = tw
                self._say(f"vehicle says: {text}")
        if self.opts.needs_telemetry:
            self._on_telemetry(now)

    def _readiness(self, now: float) -> list[str]:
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
            missing.append("the pre-arm checks to pass (SYS_STATUS pre-arm bit)"
                           if v.prearm_ok is False else "a SYS_STATUS with the pre-arm bit")
        if self.opts.needs_telemetry:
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
        if self.opts.needs_telemetry:
            dt = 1.0 / TELEMETRY_HZ
            wanted[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = (
                dt, v.position_tw is None or now - v.position_tw > 1.0)
            wanted[mavlink.MAVLINK_MSG_ID_ATTITUDE] = (
                dt, v.attitude_tw is None or now - v.attitude_tw > 1.0)
        for mid, (interval, missing) in wanted.items():
            key = f"interval-{mid}"
            if (missing or key not in self._last_request) and self._every(key, 5.0, now):
                self.link.message_interval(mid, interval)

    # ---------------------------------------------------------------- commands
    def _command(self) -> tuple[BodyVelocity, Any]:
        """The newest state's velocity on the vehicle: commanded, and as clamped."""
        assert self.state is not None
        body = body_velocity(self.state.q, self.state.nu, self.sc.transform.l_r)
        cmd = scaled(body, self.cfg.scale_m_per_m, self.rc.time_scale)
        return cmd, clamp(cmd, self.cfg.max_speed_m_s, self.cfg.max_yaw_rate_rad_s,
                          self.prof.lateral)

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

    def _stream_tick(self, now: float) -> None:
        """One setpoint from the newest state, if it is fresh; never a stale one."""
        if self.state is None or not self.watchdog.fresh(now):
            self.stale_ticks += 1
            return
        cmd, out = self._command()
        if self._send(out.sent):
            self.stats.add(cmd, out, 1.0 / self.cfg.rate_hz)
            if self.stream_since is None:
                self.stream_since = now

    def _zero(self) -> None:
        self._send(BodyVelocity(0.0, 0.0, 0.0))
        self.zero_setpoints += 1

    # ---------------------------------------------------------------- stopping
    def _halt(self, reason: str, now: float) -> None:
        """Zero velocity at once, then HOLD (repeated by :meth:`_holding` until confirmed)."""
        if self.halt_reason is None:
            self._say(f"stopping the vehicle: {reason}")
            self.halt_reason, self.halt_at, self.hold_confirmed = reason, now, False
            self._zero()
            self.link.set_mode(self.prof.hold_mode)
            self._last_request["hold"] = now
        self.stream_since = None
        self.engage_at = None

    def _holding(self, now: float, tick: bool = False) -> None:
        """While stopped: on each stream tick a zero setpoint until HOLD is confirmed (for
        2 s at most), HOLD asked again every :data:`RETRY_S` (a lost packet must not leave
        the vehicle driving)."""
        if self.hold_confirmed:
            return
        if self._in(self.prof.hold_mode):
            self.hold_confirmed = True
            assert self.halt_at is not None
            self._say(f"vehicle in HOLD {now - self.halt_at:.2f} s after the stop")
            return
        if tick and self.halt_at is not None and now - self.halt_at < 2.0:
            self._zero()
        if self._every("hold", RETRY_S, now):
            self.link.set_mode(self.prof.hold_mode)

    def _resume(self) -> None:
        """Leave a stop whose cause is gone (the vehicle stays in HOLD until re-engaged)."""
        self.halt_reason = self.halt_at = None
        self.hold_confirmed = False

    # ---------------------------------------------------------------- feedback, geofence
    def _on_telemetry(self, now: float) -> None:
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
            x, y, theta = self.anchor.to_sim(north, east, v.yaw, self.theta_last)
            self.theta_last = theta
            t = None if self.t0_wall is None else (now - self.t0_wall) * self.rc.time_scale
            self.session.put(self.keys.bridge_pose(self.robot), Pose(
                robot=self.robot, tw=now, pose=(x, y, theta), ned=(north, east, v.yaw),
                t=t, feedback=self.cfg.feedback).to_wire(), **put_options())
            self.poses += 1

    def _set_anchor(self) -> None:
        """Pair the robot's simulated pose with the vehicle's, once, as driving begins."""
        v = self.link.view
        if self.anchor is not None or self.state is None or v.position is None or v.yaw is None:
            return
        q = self.state.q
        self.anchor = PoseAnchor(float(q[0]), float(q[1]), float(q[2]), v.position[0],
                                 v.position[1], v.yaw, self.cfg.scale_m_per_m)
        self.theta_last = float(q[2])
        self._say(f"anchor: simulated ({q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f}) = vehicle NED "
                  f"({v.position[0]:.3f}, {v.position[1]:.3f}), yaw {v.yaw:.3f}")

    # ---------------------------------------------------------------- the phases
    def _step(self, now: float) -> None:
        v = self.link.view
        if v.heartbeat_tw is not None and v.heartbeat_age(now) > LINK_LOST_S and \
                self.phase not in ("link-lost", "waiting"):
            self.link_losses += 1
            self._set_phase("link-lost", f"no HEARTBEAT for {LINK_LOST_S:g} s: the "
                            "vehicle's own failsafes act; waiting for the link")
            self.stream_since = self.engage_at = None
        if self.phase == "link-lost":
            if v.heartbeat_age(now) < 1.0:
                self._set_phase("waiting", "the link is back")
            return
        stop_cause = (f"emergency stop: {self.estop.reason}" if self.estop.engaged else
                      f"geofence: {self.geofence_reason}" if self.geofence_reason else None)
        if stop_cause is not None:
            if self.phase in ("engaging", "driving") or self.halt_reason is None:
                self._halt(stop_cause, now)
            self._set_phase("estop" if self.estop.engaged else "geofence", stop_cause)
            self._holding(now)
            return
        if self.phase in ("estop",):  # cleared
            self._resume()
            self._set_phase("waiting-fleet", "emergency stop cleared")
        if self.phase in ("connecting", "waiting"):
            self._request_streams(now)
            missing = self._readiness(now)
            if missing:
                self.waiting_for = missing
                self._set_phase("waiting", "waiting for " + "; ".join(missing))
                return
            self.waiting_for = []
            self._set_phase("waiting-fleet", "vehicle ready (" + self._mode_name() +
                            ", " + ("armed" if v.armed else "disarmed") + "); waiting for "
                            f"robot {self.robot}'s states")
        if self.phase == "waiting-fleet":
            if self.state is not None and self.watchdog.fresh(now):
                self._set_phase("engaging", "taking " + self.prof.mode_name(
                    self._mode_value(self.prof.drive_mode)))
                self._resume()
                self.engage_at = now
            return
        if self.phase == "stale":
            self._holding(now)
            if self.watchdog.fresh(now):
                self._resume()
                self.engage_at = now
                self._set_phase("engaging", "fresh commands again")
            return
        if self.phase in ("engaging", "driving") and not self.watchdog.fresh(now):
            self.watchdog_stops.append(self.watchdog.age(now))
            self._halt(f"commands stale ({self.watchdog.age(now):.2f} s without a new "
                       "state)", now)
            self._set_phase("stale", "zero velocity and HOLD; waiting for fresh commands")
            return
        if self.phase == "engaging":
            self._engage(now)
        elif self.phase == "driving":
            if self._heard_since_request() and not self._in(self.prof.drive_mode):
                self.overrides += 1
                drive = self.prof.mode_name(self._mode_value(self.prof.drive_mode))
                self._set_phase("released", f"the vehicle left {drive} for "
                                f"{self._mode_name()} without the bridge asking: not taking "
                                "it back")
                self.stream_since = None
            elif self.armed_seen and not v.armed and (v.heartbeat_tw or 0.0) > self._armed_at:
                # disarmed by its pilot or its own failsafe: never re-armed by the bridge
                self.overrides += 1
                self._set_phase("released", "the vehicle was disarmed without the bridge "
                                "asking: not arming it again")
                self.stream_since = None
            elif v.armed:
                self.armed_seen, self._armed_at = True, v.heartbeat_tw or now
            elif self.cfg.arm and not self.armed_seen:
                self._arm(now)

    @staticmethod
    def _mode_value(params: tuple[float, float, float]) -> int:
        """The HEARTBEAT custom mode that DO_SET_MODE ``params`` ask for (for names)."""
        main, sub = int(params[1]), int(params[2])
        return main if sub == 0 and main != 6 else (main << 16) | (sub << 24)

    def _engage(self, now: float) -> None:
        assert self.engage_at is not None
        v = self.link.view
        if now - self.engage_at > ENGAGE_TIMEOUT_S:
            self.errors.append("the vehicle did not take the driving mode")
            self._halt("the vehicle did not take the driving mode in "
                       f"{ENGAGE_TIMEOUT_S:g} s", now)
            self._set_phase("stale", "the driving mode was refused; see the vehicle's "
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
        self._set_anchor()
        armed = "armed" if v.armed else "disarmed: arming (--arm)" if self.cfg.arm else (
            "disarmed: waiting for the vehicle to be armed by its operator (or pass --arm)")
        self._set_phase("driving", f"{self._mode_name()}, {armed}")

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

    def _streaming(self) -> bool:
        """Whether a stream tick sends a setpoint now."""
        if self.phase == "driving":
            return True
        return self.phase == "engaging" and (self.prof.prestream_s > 0 or
                                             self._in(self.prof.drive_mode))

    # ---------------------------------------------------------------- status
    def status_extra(self, now: float) -> dict[str, Any]:
        """The figures of the status (and of the run summary)."""
        v, link = self.link.view, self.link
        ages = self.watchdog_stops
        return {
            "phase": self.phase, "profile": self.prof.name, "mavlink": link.device,
            "waiting_for": self.waiting_for,
            "vehicle": {"mode": v.custom_mode, "mode_name": self._mode_name(),
                        "armed": v.armed, "type": v.mav_type, "autopilot": v.autopilot,
                        "ekf_flags": v.ekf_flags, "prearm_ok": v.prearm_ok,
                        "heartbeat_age_s": None if v.heartbeat_tw is None
                        else now - v.heartbeat_tw,
                        "statustexts": [t for _tw, t in list(v.texts)[-8:]]},
            "stream": {"rate_hz": self.cfg.rate_hz, "stale_ticks": self.stale_ticks,
                       "zero_setpoints": self.zero_setpoints, **self.stats.to_json()},
            "limits": {"scale_m_per_m": self.cfg.scale_m_per_m,
                       "max_speed_m_s": self.cfg.max_speed_m_s,
                       "max_yaw_rate_rad_s": self.cfg.max_yaw_rate_rad_s,
                       "time_scale": self.rc.time_scale},
            "safety": {"stale_after_s": self.cfg.stale_after_s,
                       "watchdog_stops": len(ages),
                       "watchdog_age_at_stop_max_s": max(ages) if ages else None,
                       "estop_engaged": self.estop.engaged,
                       "estop_engagements": self.estop.engagements,
                       "geofence": None if self.opts.geofence is None else
                       self.geofence_reason or "inside",
                       "geofence_stops": self.geofence_stops,
                       "pilot_overrides": self.overrides, "halt": self.halt_reason,
                       "hold_confirmed": self.hold_confirmed,
                       "link_losses": self.link_losses},
            "arming": {"arm": self.cfg.arm, "requests": self.arm_requests,
                       "refusals": self.arm_refusals[-5:]},
            "signing": {"enabled": link.signed, "rejected_incoming": link.rejected,
                        "bad_data": link.bad_data},
            "mavlink_messages": {"sent": link.sent, "received": link.received},
            "feedback": {"enabled": self.cfg.feedback, "poses": self.poses,
                         "anchor": None if self.anchor is None else self.anchor.__dict__},
            "tlog": None if link.tlog_path is None else str(link.tlog_path),
            "malformed": self.malformed.count, "errors": self.errors,
        }

    def _status(self, state: str, now: float) -> None:
        t = None if self.state is None else float(self.state.t)
        self.session.put(self.keys.bridge_status(self.robot), Status(
            state=state, detail=self.detail, robot=self.robot, t=t,
            seq=None if self.state is None else self.state_seq,
            extra=self.status_extra(now)).to_wire(), **put_options())

    # ---------------------------------------------------------------- main loop
    def run(self) -> int:
        """Bridge until the run ends or a stop; return the exit code."""
        ks = self.keys
        with (
            self.session.declare_subscriber(ks.state(self.robot), self.mail),
            self.session.declare_subscriber(ks.clock(self.robot), self.mail),
            self.session.declare_subscriber(ks.control_stop, self.mail),
            self.session.declare_subscriber(ks.control_estop, self.mail),
            # the latch outlives the put that engaged it: every bridge answers for it, so
            # one started (or restarted) later obeys an emergency stop still engaged
            self.session.declare_queryable(ks.control_estop, self._answer_estop),
            self.session.liveliness().declare_token(ks.bridge_alive(self.robot)),
        ):
            self._ask_estop()
            code = self._loop()
            time.sleep(0.1)
        return code

    def _answer_estop(self, query: zenoh.Query) -> None:
        """Queryable: the emergency stop, if this bridge holds it engaged (else no reply)."""
        self.estop.answer(query, self.keys.control_estop)

    def _ask_estop(self) -> None:
        """At start: take an emergency stop that the fleet (its emulator, its other
        bridges) holds engaged."""
        try:
            held = ask_estop(self.session, self.keys)
        except zenoh.ZError as exc:  # no answer is no estop; say why once
            self._say(f"could not ask for a latched emergency stop: {exc}")
            return
        for msg in held[:1]:
            self._take_estop(msg)

    def _take_estop(self, msg: Estop) -> None:
        """Engage or clear the latch as ``msg`` says; say so when it changes."""
        if self.estop.apply(msg):
            self._say(f"EMERGENCY STOP: {self.estop.reason}" if self.estop.engaged
                      else "emergency stop cleared")

    def _loop(self) -> int:
        now = time.time()
        next_hb = next_status = next_flush = now
        next_tick = now
        started = now
        self._say(f"{self.prof.name} on {self.link.device}, rate {self.cfg.rate_hz:g} Hz, "
                  f"scale {self.cfg.scale_m_per_m:g}, limits {self.cfg.max_speed_m_s:g} m/s "
                  f"{self.cfg.max_yaw_rate_rad_s:g} rad/s, signing "
                  f"{'on' if self.link.signed else 'off'}, arm {self.cfg.arm}")
        while True:
            now = time.time()
            self._pump_fleet(now)
            self._pump_vehicle(now)
            if now >= next_hb:
                self.link.heartbeat()
                next_hb = now + 1.0
            ending = self.end_reason or (f"signal: {self.stop.reason}" if self.stop.is_set()
                                         else None)
            if ending is not None:
                return self._finish(ending, now)
            if self.phase == "waiting" and now - started > self.cfg.ready_timeout_s:
                self._status("error", now)
                self._say(f"gave up after {self.cfg.ready_timeout_s:g} s: {self.detail}")
                return 1
            self._step(now)
            if now >= next_tick:
                if self._streaming():
                    self._stream_tick(now)
                elif self.halt_reason is not None:
                    self._holding(now, tick=True)
                next_tick += 1.0 / self.cfg.rate_hz
                if next_tick < now:
                    next_tick = now + 1.0 / self.cfg.rate_hz
            if now >= next_status:
                self._status("running" if self.phase == "driving" else "waiting", now)
                next_status = now + STATUS_INTERVAL_S
            if now >= next_flush:
                self.link.flush()
                next_flush = now + 1.0
            time.sleep(0.005)

    def _finish(self, reason: str, now: float) -> int:
        """The run is over for this robot: stop the vehicle, report, return 0."""
        if self.phase in ("engaging", "driving", "stale", "released") or \
                self.halt_reason is not None:
            if self.phase == "released":
                self._say(f"{reason}; the vehicle is under its pilot's control: left alone")
            else:
                self._halt(f"end of the run: {reason}", now)
                deadline, tick = now + 1.5, now + 1.0 / self.cfg.rate_hz
                while not self.hold_confirmed and time.time() < deadline:
                    self._pump_vehicle(time.time())
                    self._holding(time.time(), tick=time.time() >= tick)
                    if time.time() >= tick:
                        tick += 1.0 / self.cfg.rate_hz
                    time.sleep(0.02)
        self._set_phase("done", reason)
        self._status("error" if self.errors else "done", time.time())
        self.link.flush()
        return 1 if self.errors else 0


# -------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet bridge`` / ``python -m nhfleet.bridge.process``."""
    add_run_arguments(parser)
    parser.add_argument("--robot", type=int, required=True, help="robot number, 1..N")
    parser.add_argument("--mavlink", default=None, metavar="CONN",
                        help="pymavlink connection string: tcp:HOST:PORT, udpin:HOST:PORT, "
                        "udpout:HOST:PORT, /dev/ttyUSB0,57600 (default: [[bridge]] mavlink)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default=None,
                        help="autopilot conventions (default: [[bridge]] profile, else "
                        "ardupilot-rover)")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="setpoint stream rate (default 10)")
    parser.add_argument("--arm", action="store_true",
                        help="arm the vehicle (a normal request: its checks apply); without "
                        "it the bridge waits for the vehicle to be armed")
    parser.add_argument("--signing-key", default=None, metavar="FILE",
                        help="MAVLink 2 signing key (32 bytes or 64 hex digits): outgoing "
                        "signed, incoming unsigned or wrongly signed rejected")
    parser.add_argument("--feedback", action="store_true",
                        help="mark the measured pose for the agent, which uses it with its own "
                        "--feedback (both read feedback = true of the [[bridge]] table)")
    parser.add_argument("--scale", type=float, default=None, metavar="M_PER_M",
                        help="vehicle metres per simulated metre (default 1)")
    parser.add_argument("--max-speed", type=float, default=None, metavar="M_S",
                        help="largest speed sent, m/s (default 1)")
    parser.add_argument("--max-yaw-rate", type=float, default=None, metavar="RAD_S",
                        help="largest yaw rate sent, rad/s (default 1)")
    parser.add_argument("--stale-after", type=float, default=None, metavar="SECONDS",
                        help="commands older than this stop the vehicle (default 0.2, <= 0.5)")
    parser.add_argument("--ready-timeout", type=float, default=None, metavar="SECONDS",
                        help="how long to wait for the vehicle to be ready (default 120)")
    parser.add_argument("--geofence-circle", type=float, nargs=3, default=None,
                        metavar=("NORTH", "EAST", "RADIUS"),
                        help="stop before leaving this circle (vehicle local NED, m)")
    parser.add_argument("--geofence-polygon", default=None, metavar="'N,E N,E N,E ...'",
                        help="stop before leaving this polygon: its vertices in vehicle local "
                        "NED, m, in one argument, e.g. '-5,-5 -5,30 30,30 30,-5'")
    parser.add_argument("--geofence-margin", type=float, default=None, metavar="M",
                        help="keep this far inside the geofence (default 0)")
    parser.add_argument("--tlog", default=None, metavar="FILE",
                        help="the .tlog of all MAVLink traffic (default bridge-<I>.tlog)")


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
                       ("signing_key", "signing_key"), ("geofence_margin", "geofence_margin_m")):
        value = getattr(args, flag, None)
        if value is not None:
            changes[name] = value
    if args.arm:
        changes["arm"] = True
    if args.feedback:
        changes["feedback"] = True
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
    tlog = Path(args.tlog) if args.tlog else Path(f"bridge-{cfg.robot}.tlog")
    return BridgeOptions(cfg, prof, tlog, key, fence)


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
                       ("stale_after_s", "--stale-after"), ("ready_timeout_s", "--ready-timeout")):
        positive(name, flag)
    if cfg.stale_after_s > 0.5:
        raise ConfigError(f"--stale-after must be at most 0.5 s (the watchdog stops the "
                          f"vehicle within 0.5 s of stale commands), got {cfg.stale_after_s}")
    if cfg.profile == "px4" and cfg.rate_hz <= 2.0:
        raise ConfigError(f"--rate: PX4 leaves offboard at 2 Hz or less; give more than 2, got "
                          f"{cfg.rate_hz:g}")
    if cfg.rate_hz > 50.0:
        raise ConfigError(f"--rate must be at most 50 Hz, got {cfg.rate_hz:g}")


def run(args: argparse.Namespace) -> int:
    """Bridge robot ``args.robot`` to its vehicle until the run ends."""
    stop = StopFlag(exit_grace_s=5.0)
    scenario, rc = resolve_run(args)
    if rc.clock != "realtime":
        raise ConfigError("the bridge drives a vehicle on the wall clock: the fleet must run "
                          "with --clock realtime (or [runtime] clock = \"realtime\")")
    opts = options_of(args, scenario)
    with open_session(rc.connect, rc.zenoh_config) as session, \
            Link(opts.config.mavlink, opts.tlog, opts.signing_key) as link:
        return Bridge(scenario, rc, opts, session, link, stop).run()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.bridge.process``."""
    return process_main("python -m nhfleet.bridge.process", "The MAVLink bridge of one robot.",
                        add_arguments, run, argv, title="bridge")


if __name__ == "__main__":
    sys.exit(main())
