"""The MAVLink bridge of one robot: ``nhfleet bridge CONFIG --robot I --mavlink CONN``.

It joins a running realtime fleet, listens to robot ``I``'s states
(``<prefix>/robot/<I>/state``) and drives one autopilot (ArduPilot Rover or PX4) over
pymavlink. What it does, in order:

1. open the MAVLink connection (signed with ``--signing-key``; every message to the
   ``.tlog``, whose path it says) and send a GCS HEARTBEAT at 1 Hz from then on;
2. wait until the vehicle is ready **as it tells it**, saying what it waits for: its
   HEARTBEAT, the end of initialising (custom mode 16), EKF_STATUS_REPORT with flag 0x10 set
   and 0x80 clear (ArduPilot), SYS_STATUS pre-arm good, LOCAL_POSITION_NED and ATTITUDE
   (requested with ``MAV_CMD_SET_MESSAGE_INTERVAL``). Arming checks are never disabled;
3. wait for the robot's first fresh state, then take the driving mode (Rover: GUIDED;
   PX4: stream setpoints for 1.5 s first, then OFFBOARD), and arm only with ``--arm``;
4. stream at ``--rate`` Hz (default 10) ``SET_POSITION_TARGET_LOCAL_NED`` in the profile's
   frame and mask (:mod:`nhfleet.bridge.profiles`): the robot's body velocity, scaled and
   clamped (:mod:`nhfleet.bridge.frames`), or with ``--command track`` a forward speed and
   yaw rate that follow the robot's position (:mod:`nhfleet.bridge.track`).

Every stop, whatever its cause (the end of the run, stale commands, the emergency stop,
the geofence, a signal), **brakes**: zero velocity at the stream rate in the driving mode
until the vehicle reports standing still (or 3 s), then HOLD (:mod:`nhfleet.bridge.stopping`;
Rover's HOLD alone coasts). The rooms: :mod:`nhfleet.bridge.vehicle` (the vehicle's phases),
:mod:`nhfleet.bridge.fleet` (the fleet's states, clock and estop; status and pose out),
:mod:`nhfleet.bridge.options` (the command line); this module joins them in one loop.

Status (``<prefix>/robot/<I>/bridge/status``, 1 Hz, and once more at the end with the final
stop): the phase and what it waits for, the vehicle's mode and arming, clamping figures, the
safety counters, the stops (cause, time to standstill, HOLD asked and confirmed), signing.
The measured pose goes to ``<prefix>/robot/<I>/bridge/pose`` once driving begins.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import zenoh
from nhfleet.bridge.fleet import FleetSide
from nhfleet.bridge.frames import (
    BodyVelocity,
    Clamped,
    body_velocity,
    clamp,
    heading_hold,
    lead,
    position_hold,
    scaled,
)
from nhfleet.bridge.mav import Link
from nhfleet.bridge.options import (
    BridgeOptions,
    add_arguments,
    default_tlog,
    options_of,
    resolve_bridge_run,
)
from nhfleet.bridge.stopping import BRAKE_BOUND_S
from nhfleet.bridge.track import TrackLaw
from nhfleet.bridge.vehicle import RETRY_S, Driver
from nhfleet.net.config.runtime import RuntimeConfig
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.lifecycle import StopFlag, process_main
from nhfleet.net.session import open_session
from nhfleet.net.wire import State

__all__ = ["BridgeOptions", "Bridge", "add_arguments", "run", "main", "options_of",
           "default_tlog", "STATUS_INTERVAL_S", "FINISH_BOUND_S"]

#: Wall seconds between two status reports.
STATUS_INTERVAL_S = 1.0
#: The longest the end of a run waits for the vehicle to brake and HOLD, s (within the
#: 5 s a launcher gives a bridge after SIGTERM).
FINISH_BOUND_S = BRAKE_BOUND_S + RETRY_S
#: The window over which ``lead_s`` takes the command's slope, wall s (the law's input is
#: held per 20 ms period: a shorter slope would be its steps).
LEAD_WINDOW_S = 0.1


class Bridge:
    """One robot's bridge; :meth:`run` is its main loop."""

    def __init__(self, scenario: Scenario, rc: RuntimeConfig, opts: BridgeOptions,
                 session: zenoh.Session, link: Link, stop: StopFlag) -> None:
        self.sc, self.rc, self.opts, self.link, self.stop = scenario, rc, opts, link, stop
        self.cfg = opts.config
        self.track = TrackLaw(scenario.transform.l_r, self.cfg.scale_m_per_m, rc.time_scale,
                              self.cfg.lookahead_s, self.cfg.reverses)
        #: track: the sign of the last speed commanded (reverse's hysteresis)
        self.gear = 1
        self.driver = Driver(opts, link, self._command, self._pose)
        #: (wall time of the state, command) of the last LEAD_WINDOW_S, for lead_s
        self._history: list[tuple[float, BodyVelocity]] = []
        self.fleet = FleetSide(session, rc, self.cfg.robot, scenario.n,
                               self.cfg.stale_after_s, self.driver.say)

    # ---------------------------------------------------------------- glue
    def _command(self, state: State, age_s: float) -> tuple[BodyVelocity, Clamped]:
        """What to send for the newest state, commanded and as clamped: the robot's body
        velocity (``velocity``), or pure pursuit of its predicted position (``track``)."""
        cfg = self.cfg
        if cfg.command_mode == "track":
            pose = self.driver.sim_pose
            if pose is None:  # not anchored yet: nothing to follow from
                cmd = BodyVelocity(0.0, 0.0, 0.0)
            else:
                cmd, _ = self.track.command(state.q, state.nu, age_s, pose, self.gear)
                if cmd.forward != 0.0:
                    self.gear = 1 if cmd.forward > 0.0 else -1
            return cmd, clamp(cmd, cfg.max_speed_m_s, cfg.max_yaw_rate_rad_s, False)
        body = body_velocity(state.q, state.nu, self.sc.transform.l_r)
        cmd = scaled(body, cfg.scale_m_per_m, self.rc.time_scale)
        if cfg.lead_s > 0:  # the slope over the last ~0.1 s of the robot's own time
            t = float(state.t) / self.rc.time_scale
            hist = self._history
            if not hist or t > hist[-1][0]:
                hist.append((t, cmd))
            while len(hist) > 2 and t - hist[1][0] >= LEAD_WINDOW_S:
                hist.pop(0)
            t0, then = hist[0]
            if t - t0 >= 0.5 * LEAD_WINDOW_S:
                cmd = lead(cmd, then, t - t0, cfg.lead_s)
        pose = self.driver.sim_pose  # the vehicle's measured pose, once anchored
        if cfg.heading_gain > 0 and pose is not None:
            cmd = heading_hold(cmd, float(state.q[2]), pose[2], cfg.heading_gain)
        if cfg.position_gain > 0 and pose is not None:
            cmd = position_hold(cmd, (float(state.q[0]), float(state.q[1])), pose,
                                cfg.position_gain, cfg.scale_m_per_m)
        return cmd, clamp(cmd, cfg.max_speed_m_s, cfg.max_yaw_rate_rad_s,
                          self.opts.profile.lateral)

    def _pose(self, now: float, pose: tuple[float, float, float],
              ned: tuple[float, float, float]) -> None:
        self.fleet.put_pose(now, pose, ned, bool(self.cfg.feedback_kind))

    def status_extra(self, now: float) -> dict[str, Any]:
        """The figures of the status (and of the run summary)."""
        out = self.driver.status_extra(now)
        fleet = self.fleet.status_extra()
        out["safety"].update(estop_engaged=fleet["estop"]["engaged"],
                             estop_engagements=fleet["estop"]["engagements"])
        out["limits"]["time_scale"] = self.rc.time_scale
        out["command"] = self.cfg.command_mode
        out["fleet"] = fleet["fleet"]
        out["malformed"] = fleet["malformed"]
        out["errors"] = [*self.driver.errors, *self.fleet.errors]
        return out

    def _status(self, state: str, now: float) -> None:
        self.fleet.put_status(state, self.driver.detail, self.status_extra(now))

    # ---------------------------------------------------------------- main loop
    def run(self) -> int:
        """Bridge until the run ends or a stop; return the exit code."""
        with self.fleet.joined():
            code = self._loop()
            time.sleep(0.1)
        return code

    def _loop(self) -> int:
        d, cfg = self.driver, self.cfg
        now = time.time()
        next_hb = next_status = next_flush = next_tick = now
        started = now
        d.say(f"{self.opts.profile.name} on {self.link.device}, command {cfg.command_mode}, "
              f"rate {cfg.rate_hz:g} Hz, scale {cfg.scale_m_per_m:g}, limits "
              f"{cfg.max_speed_m_s:g} m/s {cfg.max_yaw_rate_rad_s:g} rad/s, signing "
              f"{'on' if self.link.signed else 'off'}, arm {cfg.arm}, feedback "
              f"{cfg.feedback_kind or 'off'}; .tlog {self.link.tlog_path}")
        while True:
            now = time.time()
            self.fleet.pump(now)
            d.pump(now)
            if now >= next_hb:
                self.link.heartbeat()
                next_hb = now + 1.0
            ending = self.fleet.end_reason or (f"signal: {self.stop.reason}"
                                               if self.stop.is_set() else None)
            if ending is not None:
                return self._finish(ending, now)
            if d.phase == "waiting" and now - started > cfg.ready_timeout_s:
                self._status("error", now)
                d.say(f"gave up after {cfg.ready_timeout_s:g} s: {d.detail}")
                return 1
            tick = now >= next_tick
            if tick:
                next_tick += 1.0 / cfg.rate_hz
                if next_tick < now:
                    next_tick = now + 1.0 / cfg.rate_hz
            d.step(now, tick, self.fleet.input(now))
            if now >= next_status:
                self._status("running" if d.phase == "driving" else "waiting", now)
                next_status = now + STATUS_INTERVAL_S
            if now >= next_flush:
                self.link.flush()
                next_flush = now + 1.0
            time.sleep(0.005)

    def _finish(self, reason: str, now: float) -> int:
        """The run is over for this robot: brake the vehicle to a standstill, HOLD, report
        the final stop (a last status), return 0 (1 after an error)."""
        d = self.driver
        cause = "signal" if reason.startswith("signal") else (
            "error" if self.fleet.errors else "end")
        if d.phase == "released":
            d.say(f"{reason}; the vehicle is under its pilot's control: left alone")
        elif d.phase in ("engaging", "driving", "stale") or d.stopping is not None:
            d.halt(cause, f"end of the run: {reason}", now)
            deadline = now + FINISH_BOUND_S
            next_tick = now + 1.0 / self.cfg.rate_hz
            while not d.hold_confirmed and time.time() < deadline:
                t = time.time()
                self.fleet.pump(t)
                d.pump(t)
                tick = t >= next_tick
                if tick:
                    next_tick += 1.0 / self.cfg.rate_hz
                d.stop_pass(t, tick, keep_zeros=False)
                time.sleep(0.005)
            if not d.hold_confirmed:
                d.say(f"HOLD not confirmed {FINISH_BOUND_S:g} s after the stop: the "
                      "vehicle's own failsafes act (Rover: it stops 3 s after the last "
                      "setpoint)")
        elif d.phase in ("connecting", "waiting"):
            # the vehicle never drove: a run must not end "done" over it (a fresh SITL whose
            # pre-arm check failed all along ended so, with 0 setpoints)
            d.errors.append(f"the vehicle was never ready to drive: {d.detail}")
            d.say(f"{reason}; {d.errors[-1]}")
        errors = d.errors or self.fleet.errors
        d.set_phase("done", reason if not errors else f"{reason}; {errors[-1]}")
        self._status("error" if errors else "done", time.time())
        self.link.flush()
        return 1 if errors else 0


def run(args: argparse.Namespace) -> int:
    """Bridge robot ``args.robot`` to its vehicle until the run ends."""
    stop = StopFlag(exit_grace_s=FINISH_BOUND_S + 2.0)
    scenario, rc, clock = resolve_bridge_run(args)
    opts = options_of(args, scenario)
    print(f"bridge {opts.config.robot}: {clock}; every MAVLink message to {opts.tlog}",
          file=sys.stderr, flush=True)
    with open_session(rc.connect, rc.zenoh_config) as session, \
            Link(opts.config.mavlink, opts.tlog, opts.signing_key) as link:
        return Bridge(scenario, rc, opts, session, link, stop).run()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.bridge.process``."""
    return process_main("python -m nhfleet.bridge.process", "The MAVLink bridge of one robot.",
                        add_arguments, run, argv, title="bridge")


if __name__ == "__main__":
    sys.exit(main())
