"""The fleet side of a bridge: robot ``I``'s states, the fleet's clock, stop and estop, and
what the bridge puts back (its status and the measured pose), over Zenoh.

Freshness is judged by the state's **own time** against the fleet's clock, not by its
arrival: in realtime, simulated ``t`` is wall ``t0_wall + t / time_scale`` (the ``go``), so a
state is fresh while ``now - (t0_wall + t / time_scale)`` is within the stale limit. A stalled
agent that resumes publishes its catch-up states in a burst: they arrive now but belong to
moments long past, and the bridge never sends a setpoint for them. A bridge started after
the ``go`` estimates ``t0_wall`` as the earliest ``arrival - t / time_scale`` it has seen
(a late state only ever makes that larger).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from typing import Any

import zenoh
from nhfleet.bridge.safety import EstopLatch, Watchdog
from nhfleet.bridge.vehicle import FleetInput
from nhfleet.net.checks import MalformedLog
from nhfleet.net.config.runtime import RuntimeConfig
from nhfleet.net.estop import ask_estop
from nhfleet.net.session import Mail, Mailbox, put_options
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

__all__ = ["FleetClock", "FleetSide", "GO_QUERY_S"]

#: How long a starting bridge waits for the emulator's answer with the fleet's ``go``, s.
GO_QUERY_S = 1.0


class FleetClock:
    """The fleet's realtime clock as a bridge knows it: the ``go``'s, else estimated."""

    def __init__(self, time_scale: float) -> None:
        self.time_scale = float(time_scale)
        self.t0_wall: float | None = None  # from the go
        self.t0_estimate = math.inf  # min(arrival - t / time_scale) over the states

    def observe(self, t: float, arrival: float) -> None:
        """A state of simulated time ``t`` arrived at wall time ``arrival``."""
        self.t0_estimate = min(self.t0_estimate, arrival - t / self.time_scale)

    def wall_of(self, t: float) -> float:
        """The wall time simulated ``t`` belongs to (inf: nothing known yet)."""
        t0 = self.t0_wall if self.t0_wall is not None else self.t0_estimate
        return t0 + t / self.time_scale

    def sim_of(self, wall: float) -> float | None:
        """The simulated time of wall time ``wall`` (None: nothing known yet)."""
        t0 = self.t0_wall if self.t0_wall is not None else self.t0_estimate
        return None if not math.isfinite(t0) else (wall - t0) * self.time_scale


class FleetSide:
    """Robot ``robot``'s side of the fleet for its bridge."""

    def __init__(self, session: zenoh.Session, rc: RuntimeConfig, robot: int, n: int,
                 stale_after_s: float, say: Any) -> None:
        self.session, self.rc, self.robot, self.n, self.say = session, rc, robot, n, say
        self.keys = Keys(rc.prefix)
        self.mail = Mailbox()
        self.malformed = MalformedLog()
        self.watchdog = Watchdog(stale_after_s)
        self.clock = FleetClock(rc.time_scale)
        self.estop = EstopLatch()
        self.state: State | None = None
        self.state_seq = -1
        self.late_states = 0  # states already stale when they arrived (never driven)
        self.end_reason: str | None = None
        self.errors: list[str] = []
        # declared, not session.put: the router caches a declared key's route (see the
        # agent's status publisher); undeclared with the session
        self._pose_pub = session.declare_publisher(self.keys.bridge_pose(robot), **put_options())
        self._status_pub = session.declare_publisher(self.keys.bridge_status(robot),
                                                     **put_options())

    @contextlib.contextmanager
    def joined(self) -> Iterator[None]:
        """Subscribed to the robot's state and clock, stop and estop; answering for the
        latched estop; alive. Asks the fleet for a latched estop on the way in."""
        ks, r = self.keys, self.robot
        with (
            self.session.declare_subscriber(ks.state(r), self.mail),
            self.session.declare_subscriber(ks.clock(r), self.mail),
            self.session.declare_subscriber(ks.control_stop, self.mail),
            self.session.declare_subscriber(ks.control_estop, self.mail),
            # the latch outlives the put that engaged it: every bridge answers for it, so
            # one started (or restarted) later obeys an emergency stop still engaged
            self.session.declare_queryable(ks.control_estop, self._answer_estop),
            self.session.liveliness().declare_token(ks.bridge_alive(r)),
        ):
            self._ask_estop()
            self._ask_go()
            yield

    # ---------------------------------------------------------------- input
    def pump(self, now: float) -> None:
        """Handle every message that has come (none may end the bridge)."""
        for item in self.mail.drain():
            try:
                self._handle(item.key, item.payload, now)
            except Exception as exc:
                self.malformed(f"{item.key}: handling failed: {type(exc).__name__}: {exc}")

    def _handle(self, key: str, payload: bytes, now: float) -> None:
        ks = self.keys
        if key == ks.state(self.robot):
            msg = parse_state(payload, self.robot, self.n)
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            elif isinstance(msg, State) and msg.seq > self.state_seq:
                self.state, self.state_seq = msg, int(msg.seq)
                self.clock.observe(float(msg.t), now)
                due = self.clock.wall_of(float(msg.t))
                if now - due > self.watchdog.stale_after_s:
                    self.late_states += 1
                self.watchdog.feed(due)  # its own time, not its arrival
                if msg.last:
                    self.end_reason = f"the robot's last sample (t = {msg.t:.2f} s)"
        elif key == ks.control_estop:
            msg = parse(payload, ("estop",))
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            elif isinstance(msg, Estop):
                self.take_estop(msg)
        elif key in (ks.control_stop, ks.clock(self.robot)):
            msg = parse(payload, None)
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            elif isinstance(msg, Stop):
                self.end_reason = f"stop: {msg.reason or 'stop'}"
            elif isinstance(msg, Go):
                self._take_go(msg)

    def _ask_go(self) -> None:
        """Ask the emulator for the fleet's ``go`` (a query on the robot's clock key),
        queued as if heard: a bridge started after the go (``nhfleet run`` starts the
        bridges beside the fleet) would otherwise only estimate the clock, and never check
        the fleet's clock kind and time scale. No answer: the go is still to come (it is
        heard then: the subscription was declared before this query went out)."""
        try:
            for reply in self.session.get(self.keys.clock(self.robot), timeout=GO_QUERY_S):
                if reply.ok is not None:
                    self.mail.put(Mail(self.keys.clock(self.robot),
                                       reply.ok.payload.to_bytes(), time.time()))
        except zenoh.ZError as exc:
            self.say(f"could not ask the fleet for its go: {exc}; estimating its clock")

    def _take_go(self, msg: Go) -> None:
        """The fleet's clock: its ``t0_wall``; a lockstep fleet or another time scale is
        refused (every velocity would be off by the ratio)."""
        if self.clock.t0_wall == float(msg.t0_wall):
            return  # the same go, heard and answered
        self.clock.t0_wall = float(msg.t0_wall)
        why = None
        if msg.clock != "realtime":
            why = (f"the fleet runs the {msg.clock} clock: a bridge drives on the wall clock; "
                   "run the fleet with --clock realtime")
        elif abs(float(msg.time_scale) - self.rc.time_scale) > 1e-12:
            why = (f"the fleet runs at time_scale {msg.time_scale:g}, this bridge was started "
                   f"with {self.rc.time_scale:g}: start it with the fleet's config and options")
        else:
            self.say(f"the fleet's go: realtime, time_scale {msg.time_scale:g}, t0 "
                     f"{msg.t0_wall:.3f}")
        if why is not None:
            self.errors.append(why)
            self.end_reason = why

    def input(self, now: float) -> FleetInput:
        """What the vehicle side needs of the fleet now."""
        return FleetInput(state=self.state, fresh=self.state is not None and
                          self.watchdog.fresh(now), age_s=self.watchdog.age(now),
                          estop=self.estop.reason if self.estop.engaged else None)

    # ---------------------------------------------------------------- the estop latch
    def _answer_estop(self, query: zenoh.Query) -> None:
        """Queryable: the emergency stop, if this bridge holds it engaged (else no reply)."""
        self.estop.answer(query, self.keys.control_estop)

    def _ask_estop(self) -> None:
        """At start: take an emergency stop that the fleet (its emulator, its other
        bridges) holds engaged."""
        try:
            held = ask_estop(self.session, self.keys)
        except zenoh.ZError as exc:  # no answer is no estop; say why once
            self.say(f"could not ask for a latched emergency stop: {exc}")
            return
        for msg in held[:1]:
            self.take_estop(msg)

    def take_estop(self, msg: Estop) -> None:
        """Engage or clear the latch as ``msg`` says; say so when it changes."""
        if self.estop.apply(msg):
            self.say(f"EMERGENCY STOP: {self.estop.reason}" if self.estop.engaged
                     else "emergency stop cleared")

    # ---------------------------------------------------------------- output
    def put_pose(self, now: float, pose: tuple[float, float, float],
                 ned: tuple[float, float, float], feedback: bool) -> None:
        """The measured pose in the simulation's frame (``bridge/pose``)."""
        self._pose_pub.put(Pose(
            robot=self.robot, tw=now, pose=pose, ned=ned, t=self.clock.sim_of(now),
            feedback=feedback).to_wire())

    def put_status(self, state: str, detail: str, extra: dict[str, Any]) -> None:
        """The bridge's status (``bridge/status``)."""
        t = None if self.state is None else float(self.state.t)
        self._status_pub.put(Status(
            state=state, detail=detail, robot=self.robot, t=t,
            seq=None if self.state is None else self.state_seq, extra=extra).to_wire())

    def status_extra(self) -> dict[str, Any]:
        """The fleet side's figures of the status."""
        return {"fleet": {"late_states": self.late_states, "t0_wall": self.clock.t0_wall,
                          "t0_estimate": self.clock.t0_estimate
                          if math.isfinite(self.clock.t0_estimate) else None},
                "estop": {"engaged": self.estop.engaged,
                          "engagements": self.estop.engagements},
                "malformed": self.malformed.count, "fleet_errors": self.errors}
