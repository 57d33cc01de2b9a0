"""One robot agent as its own OS process: ``python -m nhfleet.agents.process CONFIG --robot I``.

The agent simulates robot ``I``'s plant (2) and runs its distributed law
(:class:`nhfleet.agents.sampled.SampledAgent`). It hears its neighbours only through the network
emulator's bundles (``<prefix>/robot/<I>/inbox``), which are also its clock, and takes its
run control from ``<prefix>/robot/<I>/clock``; it publishes its state on
``<prefix>/robot/<I>/state`` (realtime once per control period, lockstep once per round;
reliable, blocking congestion control) and its status on ``<prefix>/robot/<I>/status``.
See :mod:`nhfleet.net.wire` and ``docs/wire.md``.

Life cycle: subscribe, declare the liveliness token ``<prefix>/robot/<I>/alive``, wait for
``start``, publish the ``init`` sample (the constant history of the delayed law), wait for
the history of every in-neighbour and ``go``, publish sample 0; then the emulator's
**bundles** on ``<prefix>/robot/<I>/inbox`` are the clock (schema v2): each brings every
delivery usable by the period's start and lets the agent integrate. Realtime: a bundle
``t = t_k`` comes just before the wall time of ``t_k``; the agent integrates the period and
puts sample ``k + 1`` at once (one bundle in, one state out; no timer of its own). Lockstep:
a bundle is a grant; the agent integrates every period starting at or before it (a round
of ``L`` periods under a lookahead ``D >= (L - 1) h``) and puts them in one ``states``.

Lockstep under ``[faults] on_robot_lost = "wait"`` (``--checkpoint DIR``): before each
round's ``states`` goes out the agent replaces ``DIR/robot-<I>.ckpt`` with its whole state
(:meth:`~nhfleet.agents.sampled.SampledAgent.snapshot`, its grant, that ``states``); a
restarted one (``--resume``) takes it back, puts that round again and goes on exactly as
the one that died would have.

A malformed or foreign message is counted and dropped (so is any message whose handling
fails: no handler exception ends the agent); a state on the singular set, or a period that
spends its evaluation budget, is integrated with saturated wheel inputs and flagged; a
non-finite state is never published (the last finite one is held and flagged); none of
these stops the agent. A ``go`` whose ``clock``, ``period``, ``steps`` or ``time_scale``
differ from the agent's own configuration (a hand-run fleet started with different
options) is refused: status ``error`` naming the field and both values, exit code 1.
The agent reports its status every :data:`STATUS_INTERVAL_S` wall seconds while it runs
(longer in a fleet above 100 robots: :func:`~.reporting.status_interval_s`), so a crashed
agent's last counters are known.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import zenoh
from nhfleet.agents.checkpoint import CheckpointFile
from nhfleet.agents.errors import ConfigError, StopRequested
from nhfleet.agents.feedback import PoseFeedback, VehicleFeedback
from nhfleet.agents.periods import PeriodLoop
from nhfleet.agents.rejoin import Rejoining, _MismatchError
from nhfleet.agents.reporting import CPU_PHASES, STATUS_INTERVAL_S, Reporting, _floats
from nhfleet.agents.sampled import SampledAgent
from nhfleet.net.checks import MalformedLog
from nhfleet.net.config import flags
from nhfleet.net.config.bridge import (
    FEEDBACK_HEADING_TAU_MAX_S,
    FEEDBACK_HEADING_TAU_S,
    BridgeConfig,
    bridge_of,
    feedback_filter,
    feedback_heading_filter,
)
from nhfleet.net.config.runtime import RuntimeConfig, add_run_arguments, resolve_run
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.lifecycle import StopFlag, process_main, token_alive, wait_until
from nhfleet.net.lockstep import TIME_EPS, Gate
from nhfleet.net.scheduling import yield_cpu
from nhfleet.net.session import (
    Mail,
    Mailbox,
    declare_state_publisher,
    open_session,
    put_options,
    state_cache,
)
from nhfleet.net.wire import (
    Go,
    Init,
    Keys,
    Lost,
    Resume,
    Start,
    Stop,
    WireError,
    bundle_rows,
    parse,
    parse_robot_key,
    read_bundle,
)

__all__ = ["Agent", "PoseFeedback", "STATUS_INTERVAL_S", "add_arguments", "run", "main"]

_CLOCK_KINDS = ("start", "go", "lost", "resume", "stop")
#: How long a robot whose periods are all done waits for the emulator's stop, s.
END_WAIT_S = 30.0


class Agent(PeriodLoop, Reporting, Rejoining, VehicleFeedback):
    """The agent process of robot ``robot``; :meth:`run` is its main loop.

    Its jobs are mixins of their own modules: :mod:`.periods` (the period loop),
    :mod:`.reporting` (samples, status), :mod:`.rejoin` (restarts, the checkpoint),
    :mod:`.feedback` (a bridged vehicle's measured pose).
    """

    def __init__(self, scenario: Scenario, rc: RuntimeConfig, robot: int,
                 session: zenoh.Session, stop: StopFlag, resume: bool = False,
                 checkpoint: str | None = None) -> None:
        n = scenario.n
        if not 1 <= robot <= n:
            raise ConfigError(f"--robot must be a robot number 1..{n}, got {robot}")
        self.sc, self.rc, self.robot, self.session, self.stop = scenario, rc, robot, session, stop
        self.keys = Keys(rc.prefix)
        i = robot - 1
        law = scenario.law
        self.core = SampledAgent(
            robot, law.adjacency[i], law.p[i], law.q[i], law.k[i], scenario.transform,
            scenario.q0[i], None if scenario.offsets is None else scenario.offsets[i],
            hold=rc.hold, period=rc.period_s, nu_limit=scenario.nu_limit, rtol=rc.rtol,
            atol=rc.atol,
            # a sample is normally superseded within two periods, or four jitters later
            foh_horizon=2.0 * rc.period_s + 2.0 * rc.network.jitter_s,
        )
        self.K = rc.steps(scenario.duration)
        #: this robot's inbox key: a lockstep grant is taken on it before any other reading
        self._inbox = self.keys.inbox(robot)
        self.mail = Mailbox()
        # a stop (SIGTERM, SIGINT) ends a wait for mail at once: the waits need no short
        # timeout to see it (PeriodLoop: a lockstep agent wakes only for its grant)
        stop.on_set(self.mail.wake)
        #: the newest period start a bundle clocked (realtime) or granted (lockstep)
        self.gate = Gate()
        #: lockstep: the last ``states`` put (the last round), put again on a grant again
        self.last_states: bytes | None = None
        self.started = False
        self.go: Go | None = None
        self.stopped_by: str | None = None
        self.malformed = MalformedLog()
        self.foreign_links = 0
        self.overruns = 0
        #: realtime periods integrated without their bundle (see :meth:`_own_clock`)
        self.own_clock_periods = 0
        self.singular_events = 0
        # realtime: a cache of this robot's last states, asked again by a recorder that
        # missed them (its restart, or the router's)
        self.state_pub = declare_state_publisher(session, self.keys.state(robot),
                                                 state_cache(rc))
        # a declared publisher, not session.put: a router caches the route of a declared
        # key, and scans its whole key tree for every put on an undeclared one (1,000
        # robots: a status a second from each kept both of the router's receive threads
        # busy, and the fleet's bundles waited behind them)
        self.status_pub = session.declare_publisher(self.keys.status(robot), **put_options())
        self.wait_s = 0.0
        self.compute_s = 0.0
        #: this agent's main-thread CPU in the periods, s, by phase (status ``cpu_phases_s``):
        #: ``take`` the bundles (decoded, delivered to the links), ``integrate`` the
        #: periods (their samples built), ``put`` the samples (encoded and put)
        self.cpu_phase_s = dict.fromkeys(CPU_PHASES, 0.0)
        self.cpu_at_go: float | None = None  # process CPU time when the periods began
        self._memory_cache: tuple[float, float] = (-1.0, -1.0)
        self._memory_at = -math.inf
        #: a restarted process: it continues from the emulator's resume message
        self.resume = resume
        self.resumed: Resume | None = None
        #: neighbours the emulator declared lost: robot -> time the policy applies from
        self.lost_neighbours: dict[int, float] = {}
        #: "drop" policy: links to remove at the start of the period at or after the time
        self.pending_drops: dict[int, float] = {}
        #: links removed by the "drop" policy: their deliveries still in flight are ignored
        self.dropped_links: set[int] = set()
        self.next_status = 0.0
        self.running = False  # between the first and the final status: periodic reports
        self.handler_errors = 0
        self.unpublishable = 0  # samples whose state was not finite: last finite one sent
        self._last_finite: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._saturated_last = False
        #: measured poses of a bridged vehicle (``--feedback``), None: simulated only
        self.feedback: PoseFeedback | None = None
        #: lockstep, on_robot_lost = "wait": the file this agent's state is checkpointed in
        #: at every round (and a restart resumes from), None: no checkpoint
        self.checkpoint = None if checkpoint is None else \
            Path(checkpoint) / f"robot-{robot}.ckpt"
        self._ckpt_file: CheckpointFile | None = None

    # ---------------------------------------------------------------- messages
    def _handle(self, mail: Mail) -> None:
        """Act on one message; a message whose handling fails is counted as malformed."""
        try:
            self._handle_one(mail.key, mail.payload)
        except Exception as exc:  # no message may end the agent
            self.handler_errors += 1
            self.malformed(f"{mail.key}: handling failed: {type(exc).__name__}: {exc}")

    def _handle_one(self, key: str, payload: bytes) -> None:
        if key == self._inbox and self.running and self.rc.clock == "lockstep" \
                and self._take_grant(payload):
            return  # the usual message of a period, without reading its key's parts
        parsed = parse_robot_key(self.rc.prefix, key)
        if parsed is None or parsed[0] != self.robot:
            self.malformed(f"{key}: not one of this robot's keys")
            return
        _, what, sub = parsed
        if what == "inbox" and sub is None:
            bundle = read_bundle(payload, self.robot)
            if isinstance(bundle, WireError):
                self.malformed(f"{key}: {bundle}")
                return
            t, tick, deliveries = bundle
            if tick and self.rc.clock == "lockstep" and t <= self.gate.t + TIME_EPS:
                # a grant it has taken, again: the emulator has not heard its round (the
                # router died with it in flight), or this agent restarted from its
                # checkpoint: its round again, and nothing else of the bundle (taken)
                if self.last_states is not None:
                    self.state_pub.put(self.last_states)
                return
            # checked whole before any of it is taken: a half-applied bundle (its grant
            # above all) would let the agent integrate without what it should have brought
            self.core.flush_rows()  # the blocks of earlier grants first, in their order
            links = self.core.links
            foreign = [d.sender for d in deliveries
                       if d.sender not in links and d.sender not in self.dropped_links]
            if foreign:
                self.foreign_links += 1
                self.malformed(f"{key}: bundle with deliveries of robots {foreign[:4]}, not "
                               "in-neighbours (a_ij = 0): dropped whole")
                return
            for d in deliveries:
                link = links.get(d.sender)
                if link is not None:
                    # vectors are tuples already (Delivery declares them so)
                    link.add_fields(float(d.td), float(d.t), d.seq, d.z, d.zdot)
            if tick:
                self.gate.grant(float(t))
        elif what == "clock":
            msg = parse(payload, _CLOCK_KINDS)
            if isinstance(msg, WireError) or msg.robot not in (None, self.robot):
                self.malformed(f"{key}: {msg if isinstance(msg, WireError) else 'wrong robot'}")
                return
            if isinstance(msg, Start):
                self.started = True
            elif isinstance(msg, Go):
                self.go = msg
            elif isinstance(msg, Resume):
                self.resumed = msg
            elif isinstance(msg, Lost):
                self.lost_neighbours[msg.lost] = msg.t
                if msg.policy == "drop" and msg.lost in self.core.links:
                    self.pending_drops[msg.lost] = float(msg.t)
            elif isinstance(msg, Stop):
                self.stopped_by = str(msg.reason or "stop")
        else:
            self.malformed(f"{key}: unexpected key")

    def _take_grant(self, payload: bytes) -> bool:
        """A lockstep grant in the emulator's own layout, its deliveries read as one block
        (:func:`nhfleet.net.wire.bundle_rows`) for the round's compiled call, as
        :meth:`_handle_one` takes any other bundle (a grant again: the round again). False:
        not such a grant (a history or catch-up bundle, a sender not a neighbour, another
        layout), left to the general reading and its checks."""
        got = bundle_rows(payload, self.robot, tuple(self.core.links))
        if got is None or not got[1] or got[3]:
            return False
        t = got[0]
        if t <= self.gate.t + TIME_EPS:
            if self.last_states is not None:
                self.state_pub.put(self.last_states)
            return True
        self.core.deliver_rows(got[2], checked=True)  # every sender a link (unknown = 0)
        self.gate.grant(t)
        return True

    def _pump(self, timeout: float) -> None:
        item = self.mail.get(timeout=timeout)
        if item is not None:
            self._handle(item)
            for more in self.mail.drain():
                self._handle(more)

    def _wait(self, cond, timeout: float, what: str,
              alive: Callable[[], bool] | None = None) -> None:
        def pump(dt: float) -> None:
            self._status_if_due(detail=f"waiting for {what}")
            self._pump(dt)

        def stopped() -> str | None:
            return None if self.stopped_by is None else \
                f"stop from the emulator: {self.stopped_by}"

        wait_until(cond, timeout, what, self.stop, pump, who=f"robot {self.robot}",
                   stopped=stopped, alive=alive)

    def _emulator_alive(self) -> bool:
        """Whether the emulator's liveliness token is there (asked when a wait runs out)."""
        return token_alive(self.session, self.keys.emulator_alive)

    def _apply_drops(self, t_k: float) -> None:
        """Remove the links of lost neighbours whose "drop" applies from ``t_k`` on."""
        for j, t_from in list(self.pending_drops.items()):
            if t_from <= t_k + 1e-9:
                self.dropped_links.add(j)
                self.core.drop_link(j)
                del self.pending_drops[j]


    def _check_go(self, go: Go) -> None:
        """Refuse a ``go`` that does not match this agent's configuration."""
        mine = {"clock": self.rc.clock, "period": self.rc.period_s, "steps": self.K,
                "time_scale": self.rc.time_scale}
        for name, want in mine.items():
            got = getattr(go, name)
            if got is None:
                continue
            if isinstance(want, float):
                same = isinstance(got, int | float) and not isinstance(got, bool) and \
                    abs(float(got) - want) <= 1e-12 * max(1.0, abs(want))
            else:
                same = type(got) is type(want) and got == want
            if not same:
                raise _MismatchError(
                    f"robot {self.robot}: the emulator's go has {name} = {got!r}, this "
                    f"agent's configuration has {name} = {want!r}: every process of a fleet "
                    "must be started with the same config and options")

    # ---------------------------------------------------------------- main loop
    def run(self) -> int:
        """Take part in the run until the emulator's ``stop``; return the exit code."""
        ks = self.keys
        with (
            # the bundles are the clock: each one wakes the agent (one per period or
            # round). Integrating in the subscriber's callback instead (no hand-over to
            # this thread) was measured side by side: 20 % more CPU per period, not kept
            self.session.declare_subscriber(ks.inbox(self.robot), self.mail),
            self.session.declare_subscriber(ks.clock(self.robot), self.mail),
            self.session.liveliness().declare_token(ks.alive(self.robot)),
            self._feedback_subscription(),
        ):
            code = self._run()
            time.sleep(0.1)
        if self._ckpt_file is not None:
            self._ckpt_file.close()
        return code


    def _join(self) -> None:
        """The start of a run: ``start``, our ``init``, ``go``, every neighbour's history."""
        core, t_out = self.core, self.rc.start_timeout_s
        self._wait(lambda: self.started, t_out, "start from the emulator")
        self.state_pub.put(Init(robot=self.robot, seq=-1, t=0.0, z=_floats(core.z()),
                                q=_floats(core.q()), tw=time.time()).to_wire())
        self._wait(lambda: self.go is not None, t_out, "go from the emulator")
        assert self.go is not None
        self._check_go(self.go)
        self._wait(lambda: all(ln.received > 0 for ln in core.links.values()),
                   t_out, "the history of every in-neighbour")
        core.advance_links(0.0)
        core.start()

    def _quiet_until_the_end(self) -> None:
        """Hold this robot's closing work (its "done" status, with a walk of its memory
        map) until the run's end, its messages handled meanwhile: realtime, the wall time
        of the end; lockstep, the emulator's stop, which comes once every final sample is
        in (or at most :data:`END_WAIT_S`).

        The robots that get the last bundle first finish first: their closing work (and
        the recorder's and launcher's for each status) delayed the last ones' final
        samples, one after the other (realtime, 48 robots at 50 Hz: the final sample's
        publish lag grew from ~0 to 31 ms in the emulator's bundle order; 17 late, none
        before; lockstep, 100 robots: the last round of 6 periods took 0.28 s against
        0.08-0.12 s for the rounds of 26 before it)."""
        if self.go is None:
            return
        if self.rc.clock == "lockstep":
            end = time.time() + END_WAIT_S
        else:
            end = float(self.go.t0_wall) + self.K * self.rc.period_s / self.rc.time_scale
        while (left := end - time.time()) > 0 and not self.stop.is_set() \
                and self.stopped_by is None:
            self._pump(left)

    def _run(self) -> int:
        code = 0
        core = self.core
        try:
            again = None
            if self.resume and self.rc.clock == "lockstep":
                again = self._rejoin_checkpoint()
            elif self.resume:
                self._rejoin()
            else:
                self._join()
            self.cpu_at_go = time.process_time()
            resumed = f" (resumed at t = {core.t:.2f} s)" if self.resume else ""
            self._status("running", detail=resumed.strip(" ()"))
            self._stagger_statuses()
            self.running = True
            self._run_periods(again)
            self.running = False
            self._quiet_until_the_end()
            self._status("done", detail=f"{self.K} periods{resumed}")
            # lockstep waited for the stop already (above): no second wait of as long
            if self.rc.clock == "realtime" and self.stopped_by is None \
                    and not self.stop.is_set():
                try:  # hold the session (and the last puts) until the emulator ends the run
                    self._wait(lambda: False, END_WAIT_S, "stop")
                except TimeoutError:
                    pass
        except StopRequested as exc:
            if self.core.k < self.K:
                self._status("stopped", detail=str(exc))
        except (TimeoutError, _MismatchError) as exc:
            print(str(exc), file=sys.stderr, flush=True)
            self._status("error", detail=str(exc))
            code = 1
        return code


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet agent`` / ``python -m nhfleet.agents.process``."""
    add_run_arguments(parser)
    parser.add_argument("--robot", type=flags.integer(1), required=True,
                        help="robot number, 1..N")
    parser.add_argument("--resume", action="store_true",
                        help="a restarted robot: realtime, continue from the last state the "
                        "emulator has of it; lockstep, from --checkpoint")
    parser.add_argument("--checkpoint", default=None, metavar="DIR", type=flags.out_dir,
                        help="lockstep, [faults] on_robot_lost = \"wait\": checkpoint the "
                        "agent's whole state at every round in DIR/robot-<I>.ckpt; with "
                        "--resume, continue from it (nhfleet run passes <out>/checkpoints)")
    parser.add_argument("--feedback", nargs="?", const="pose", default=None,
                        choices=("pose", "position"),
                        help="realtime: use the measured pose of this robot's vehicle "
                        "(<prefix>/robot/<i>/bridge/pose, a MAVLink bridge) in place of the "
                        "simulated x, y, theta (pose, the default) or x, y only (position) "
                        "at the start of each period")
    parser.add_argument("--feedback-tau", type=flags.real(0.0, 30.0), default=None, metavar="S",
                        help="--feedback: the measured pose draws the simulated one to it with "
                        "this time constant, wall s (0: at once; default: the [[bridge]] "
                        "table's feedback_tau_s, else 6 for position, 3 for pose)")
    parser.add_argument("--feedback-heading-tau", type=flags.real(0.0, FEEDBACK_HEADING_TAU_MAX_S),
                        default=None, metavar="S",
                        help="--feedback pose: the measured heading draws the simulated one "
                        "with this time constant of its own, wall s (default: the [[bridge]] "
                        f"table's feedback_heading_tau_s, else {FEEDBACK_HEADING_TAU_S:g})")
    parser.add_argument("--feedback-leash", type=flags.positive, default=None, metavar="M",
                        help="--feedback: the farthest the robot may run from its vehicle, "
                        "vehicle m (default: the [[bridge]] table's feedback_leash_m, else 1 "
                        "for position, 0.05 for pose)")


def run(args: argparse.Namespace, scenario: Scenario | None = None) -> int:
    """Run robot ``args.robot`` until its last sample or a stop.

    ``scenario``: ``args.config`` already loaded (a fork server's, shared by its children:
    :mod:`nhfleet.agents.forkserver`).
    """
    # an agent holds nothing that must be flushed: after SIGTERM or its launcher's death it
    # ends within 2 s even if it is inside a long integration
    stop = StopFlag(exit_grace_s=2.0)
    scenario, rc = resolve_run(args, scenario)
    if rc.clock == "realtime":
        yield_cpu()
    # --feedback, or this robot's [[bridge]] table asks for it (nhfleet run starts both)
    table = bridge_of(scenario, args.robot)
    feedback = getattr(args, "feedback", None) or (table.feedback_kind if table else "")
    if feedback and rc.clock != "realtime":
        raise ConfigError("--feedback needs --clock realtime: a measured pose belongs to the "
                          "wall clock")
    with open_session(rc.connect, rc.zenoh_config,
                      timestamping=state_cache(rc) > 0) as session:
        checkpoint = getattr(args, "checkpoint", None)
        if checkpoint is not None and rc.clock == "lockstep":
            Path(checkpoint).mkdir(parents=True, exist_ok=True)
        agent = Agent(scenario, rc, args.robot, session, stop, resume=args.resume,
                      checkpoint=checkpoint if rc.clock == "lockstep" else None)
        if feedback:
            agent.feedback = PoseFeedback(feedback, *_feedback_filter(args, table, feedback),
                                          heading_tau_s=_heading_tau(args, table, feedback))
        return agent.run()


def _feedback_filter(args: argparse.Namespace, table: BridgeConfig | None, kind: str
                     ) -> tuple[float, float]:
    """``--feedback``'s time constant (wall s) and leash (simulated m): the flags, else the
    robot's ``[[bridge]]`` table, else the feedback kind's defaults."""
    tau = getattr(args, "feedback_tau", None)
    if tau is None:
        tau = table.feedback_tau_s if table is not None else None
    leash = getattr(args, "feedback_leash", None)
    if leash is None:
        leash = table.feedback_leash_m if table is not None else None
    tau, leash = feedback_filter(kind, tau, leash)
    scale = table.scale_m_per_m if table is not None else 1.0
    return float(tau), float(leash) / scale


def _heading_tau(args: argparse.Namespace, table: BridgeConfig | None, kind: str
                 ) -> float | None:
    """``pose``: the heading's time constant (wall s): the flag, else the robot's
    ``[[bridge]]`` table, else :data:`FEEDBACK_HEADING_TAU_S`. None for ``position``."""
    tau = getattr(args, "feedback_heading_tau", None)
    if tau is None and table is not None:
        tau = table.feedback_heading_tau_s
    return feedback_heading_filter(kind, None if tau is None else float(tau))


def main(argv: list[str] | None = None, scenario: Scenario | None = None) -> int:
    """Entry point of ``python -m nhfleet.agents.process`` (and of a forked agent, given the
    fork server's loaded ``scenario``)."""
    return process_main("python -m nhfleet.agents.process", "One robot agent of a networked fleet.",
                        add_arguments, lambda args: run(args, scenario), argv, title="agent")


if __name__ == "__main__":
    sys.exit(main())
