"""The network emulator: the only path from one robot to another, and the fleet's clock.

It subscribes to every robot's state (``<prefix>/robot/*/state``) and, for every link
``j -> i`` with ``a_ij > 0`` and only for those, delivers the sample to robot ``i`` after
the link's constant delay ``tau_ij`` (the scenario's ``[delay]``, resolved per link),
optionally dropping it (independent loss, Gilbert-Elliott bursts, scheduled outages) or
adding jitter (``[network]``). Every random draw comes from a generator seeded by
``(seed, i, j)`` and consumed in sequence order, so a lockstep run is reproducible bit for
bit.

Deliveries travel in **bundles** (schema v2): one message per receiver and period on
``<prefix>/robot/<i>/inbox`` holding every delivery usable by the period's start. Sampled
control uses a neighbour's sample only at the receiver's next period start (a sample
usable from ``td`` in ``(t_{k-1}, t_k]`` is used at ``t_k``), so handing it over just before
``t_k`` changes nothing the robot computes, and the bundle is the receiver's clock.

Clocks
------
``lockstep``
    A delivery is stamped with its simulated delivery time ``td = t + tau_ij (+ jitter)``;
    the receiver uses it from ``td`` on. The emulator grants time: with ``D`` the smallest
    delay a message can see (the lookahead) and ``t_min`` the oldest newest-sample time over
    the robots, every delivery with ``td <= t_min + D`` is known, so robot ``i`` may
    integrate every period starting up to there: its bundle carries the grant and those
    deliveries. ``D = 0`` makes this a barrier per period; ``D >= L h`` a **round** of
    ``L + 1`` periods per grant, answered by one ``states`` batch per robot.
``realtime``
    The bundle of period ``k`` goes out :data:`~nhfleet.net.wire.BUNDLE_MARGIN_S` before the
    wall time ``t0_wall + t_k / time_scale`` with every delivery whose ``td <= t_k``; the
    emulator records how late each delivery went out against that schedule.

Start: the emulator waits for the liveliness tokens of robots 1..N and of the recorder,
sends ``start``; each robot publishes its ``init`` sample, which goes to its out-neighbours
at once as the constant history (``hist = true``, never dropped; a bundle with ``tick =
false``); then ``go``. End: once every robot has sent its last sample, the emulator
publishes its final ``netstats`` and sends ``stop``.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import heapq
import itertools
import math
import operator
import sys
import time
from typing import Any

import zenoh
from nhfleet.agents.errors import StopRequested
from nhfleet.net.checks import MalformedLog
from nhfleet.net.config.faults import load_faults
from nhfleet.net.config.runtime import RuntimeConfig, add_run_arguments, min_link_delay, resolve_run
from nhfleet.net.config.scenario import Scenario
from nhfleet.net.emulator_lockstep import AGAIN_FIRST_S, LockstepRounds
from nhfleet.net.emulator_realtime import RealtimeDelivery
from nhfleet.net.emulator_stats import LinkStatistics, LinkStats
from nhfleet.net.estop import EstopHolder, EstopLatch
from nhfleet.net.lifecycle import StopFlag, process_main, wait_until
from nhfleet.net.lockstep import TIME_EPS, GrantLedger, LinkModel, links_of
from nhfleet.net.router_link import RouterLink
from nhfleet.net.scheduling import claim_cpu, settle_gc
from nhfleet.net.session import Mail, Mailbox, open_session, state_publisher_options
from nhfleet.net.wire import (
    BUNDLE_WAIT_PERIODS,
    Bundle,
    DeliveryPacker,
    Go,
    Init,
    Keys,
    Lost,
    Record,
    Resume,
    Start,
    State,
    Status,
    Stop,
    WireError,
    parse_robot_key,
    parse_samples,
)

__all__ = ["LinkStats", "LinkModel", "Emulator", "add_arguments", "run", "main"]

#: Wall seconds of each robot's states the emulator keeps for a restarted recorder (realtime;
#: the recorder is restarted within a second or two of its death).
RECENT_S = 10.0
#: Lockstep: the longest a heard state payload waits before the emulator relays it to the
#: recorder (in a ``record``), wall s.
RECORD_EVERY_S = 0.05
#: At most this many state payloads kept in all (a large fleet keeps fewer seconds each).
RECENT_TOTAL = 200_000
#: Lockstep: each robot's last state payloads kept for a recorder whose ``record`` messages
#: a router's death lost (it asks for those from the time of its first missing sample): at
#: most this many in all, and between :data:`LOCKSTEP_RECENT_MIN` and
#: :data:`LOCKSTEP_RECENT_MAX` per robot. The clock stops within a round of the router's
#: death (its bundles are lost too), so only the last few rounds can be missing.
LOCKSTEP_RECENT_TOTAL = 8_000
LOCKSTEP_RECENT_MIN = 4
LOCKSTEP_RECENT_MAX = 256
#: How a robot's state key ends (``<prefix>/robot/<j>/state``): what the lockstep wake-up
#: gate counts (:meth:`Emulator._wakes`).
_STATE_SUFFIX = "/state"
#: A pending delivery: (td, tie, sender, configured-delay error, the packed delivery).
_Pending = tuple[float, int, int, float, bytes]
_TD = operator.itemgetter(0)  # a pending delivery's td



#: Batches of the emulator's transmit queue at the states' priority (Zenoh's largest).
EMULATOR_DATA_QUEUE = 16


class Emulator(LockstepRounds, RealtimeDelivery, LinkStatistics):
    """The emulator process's state; :meth:`run` is its main loop.

    Its clocks and statistics are mixins of their own modules: :mod:`.emulator_lockstep`,
    :mod:`.emulator_realtime`, :mod:`.emulator_stats`.
    """

    def __init__(self, scenario: Scenario, rc: RuntimeConfig, session: zenoh.Session,
                 stop: StopFlag, resume: bool = False) -> None:
        self.sc, self.rc, self.session, self.stop = scenario, rc, session, stop
        #: a restarted emulator of a realtime run in progress (see :meth:`_resume`)
        self.resume = resume
        #: resumed: robots whose first sample since the restart has come
        self._resumed_robots: set[int] = set()
        self.keys = Keys(rc.prefix)
        self.n = scenario.n
        self.K = rc.steps(scenario.duration)
        self.h = rc.period_s
        #: every link (i, j): receiver i hears sender j
        self.links: dict[tuple[int, int], LinkModel] = links_of(scenario, rc.network)
        self.link_stats: dict[tuple[int, int], LinkStats] = {
            key: LinkStats() for key in self.links}
        self.out_links: dict[int, list[LinkModel]] = {j: [] for j in range(1, self.n + 1)}
        for link in self.links.values():
            self.out_links[link.j].append(link)
        self.lookahead = min_link_delay(scenario, rc.network)
        self.ledger = GrantLedger(self.links, self.n, self.lookahead, scenario.duration)
        #: lockstep: state messages heard (counted on Zenoh's thread) and taken (this
        #: thread), and the count heard at which this thread is woken (see :meth:`_wakes`)
        self._heard = self._taken = self._wake_at = 0
        self.mail = Mailbox(self._wakes if rc.clock == "lockstep" else None)
        opts = state_publisher_options()
        self.inbox_pub = {i: session.declare_publisher(self.keys.inbox(i), **opts)
                          for i in range(1, self.n + 1)}
        #: per receiver, the deliveries not yet bundled, by td (a heap)
        self.pending: dict[int, list[_Pending]] = {i: [] for i in range(1, self.n + 1)}
        #: per sender, each out-link with its statistics and its receiver's heap
        self._routes = {j: [(link, self.link_stats[(link.i, j)], self.pending[link.i])
                            for link in links] for j, links in self.out_links.items()}
        self._init_blocks()
        #: realtime: the next period whose bundles are due
        self.next_tick = 0
        self.clock_pub = {i: session.declare_publisher(self.keys.clock(i), **opts)
                          for i in range(1, self.n + 1)}
        #: lockstep: the payloads heard on the robots' state keys since the last ``record``
        #: (robot, payload), relayed to the recorder in one message (:meth:`_flush_record`)
        #: instead of the router copying each robot's to it too: a Zenoh delivery costs
        #: ~0.1 ms of CPU here whatever it carries
        self.to_record: list[tuple[int, bytes]] | None = None
        self.record_pub: zenoh.Publisher | None = None
        self.recorded_at = 0.0
        if rc.clock == "lockstep":
            self.to_record = []
            self.record_pub = session.declare_publisher(self.keys.emulator_record, **opts)
        self.malformed = MalformedLog()
        self.sequence_gaps: dict[int, int] = {}
        self.last_seq = {i: -1 for i in range(1, self.n + 1)}
        self.latest_t = {i: -math.inf for i in range(1, self.n + 1)}
        self.inits: set[int] = set()
        self.finished: set[int] = set()
        self.faults = load_faults(scenario)
        #: robots whose liveliness token went away: wall time it did (not yet declared lost)
        self.gone: dict[int, float] = {}
        #: robots whose token went while this session had no router (not a restart)
        self.unlinked_gone: set[int] = set()
        #: this session's router, and how many it had lost when each robot's token went:
        #: one lost since then means the router took the token, not the robot's death
        self.link = RouterLink(session)
        self.losses_when_gone: dict[int, int] = {}
        #: each robot's last state payloads with the time of their last sample (realtime:
        #: about RECENT_S of wall time; lockstep: its last rounds): what a restarted
        #: recorder missed while it was down, or a recorder whose ``record`` messages a
        #: router's death lost, sent again on its query (:meth:`_answer_states`)
        if rc.clock == "realtime":
            keep = min(math.ceil(RECENT_S * rc.time_scale / rc.period_s),
                       max(16, RECENT_TOTAL // scenario.n))
        else:
            keep = max(LOCKSTEP_RECENT_MIN,
                       min(LOCKSTEP_RECENT_MAX, LOCKSTEP_RECENT_TOTAL // scenario.n))
        self.recent: list[collections.deque[tuple[float, bytes]]] = [
            collections.deque(maxlen=keep) for _ in range(scenario.n)]
        #: lockstep, after the router came back: (the grant then, the wall time of the next
        #: put-again of the last grant) until the clock moves (:meth:`_ask_again`)
        self._again: tuple[float, float] | None = None
        #: lockstep: how many times the last grant was put again (:meth:`_ask_again`)
        self.grants_again = 0
        #: robots declared lost: their record in the statistics
        self.lost: dict[int, dict[str, Any]] = {}
        #: each robot's newest state (a State, or a ``states`` batch's checked structure
        #: with the same attributes: parse_samples(structs=True)), and each link's newest
        #: delivery bundled: what a restarted robot resumes from (realtime)
        self.last_state: dict[int, Any] = {}
        self.last_put: dict[tuple[int, int], bytes] = {}  # packed deliveries
        self.rejoins: list[dict[str, Any]] = []
        #: lockstep: each robot's last grant bundle, put again to a robot restarted under
        #: on_robot_lost = "wait" (it may have died before taking it)
        self.last_grant: dict[int, bytes] = {}
        #: "wait": a robot did not come back in time and the run was stopped
        self.waited_out = False
        self.alive: set[str] = set()
        self.t0_wall = 0.0
        #: the ``go`` went out (or a restarted emulator knows the fleet's t0_wall): a query
        #: on a robot's clock key is answered with it from then on (:meth:`_answer_go`)
        self.go_given = False
        self._tie = itertools.count()
        self.started_wall = time.time()
        self.messages_in = 0
        self.status_note = ""
        self.scheduling = "normal"

    # ---------------------------------------------------------------- helpers
    def _clock(self, i: int, msg: Start | Go | Lost | Resume | Stop) -> None:
        self.clock_pub[i].put(msg.to_wire())

    def _pump(self, timeout: float) -> None:
        item = self.mail.get(timeout=timeout)
        if item is not None:
            self._handle(item)

    def _wait_until(self, cond, timeout: float, what: str) -> None:
        wait_until(cond, timeout, what, self.stop, self._pump, who="emulator")

    # ---------------------------------------------------------------- messages
    def _handle(self, mail: Mail) -> None:
        """Act on one message; one whose handling fails is counted as malformed."""
        try:
            self._handle_one(mail)
        except Exception as exc:  # no message may end the emulator (and so the run)
            self.malformed(f"{mail.key}: handling failed: {type(exc).__name__}: {exc}")

    def _wakes(self, key: str) -> bool:
        """Lockstep, on Zenoh's thread: wake the emulator for this item?

        A grant needs a message from every robot it waits for, so a robot's state wakes
        this thread only once the count the thread asked for has come (it sets
        :attr:`_wake_at` before each wait; any other key wakes it at once). Each wake-up
        costs ~0.1 ms of CPU here: Case 1 woke it four times a period for one grant. A
        count that never comes (a robot gone) costs only the loop's timeout.
        """
        if not key.endswith(_STATE_SUFFIX):
            return True
        self._heard += 1
        return self._heard >= self._wake_at

    def _handle_one(self, mail: Mail) -> None:
        key = mail.key
        if mail.alive:
            if mail.alive > 0:
                self.alive.add(key)
                parsed = parse_robot_key(self.rc.prefix, key)
                if parsed is not None and parsed[0] not in self.lost:
                    self._returned(parsed[0])
            else:
                self._vanished(key)
            return
        if key == self.keys.control_stop:
            self.stop.set("stop message")
            return
        if key.endswith(_STATE_SUFFIX):
            self._taken += 1  # as _wakes counted it heard
        parsed = parse_robot_key(self.rc.prefix, key)
        if parsed is None or parsed[1] != "state" or parsed[2] is not None:
            return
        robot, payload = parsed[0], bytes(mail.payload)  # kept: one copy for all below
        if self.to_record is not None:  # as heard: the recorder checks it as it would
            self.to_record.append((robot, payload))
        if robot in self._block_routes and self._on_rows(robot, payload):
            return
        # parse_samples refuses a non-finite vector: inf/nan is never forwarded to a law.
        samples = parse_samples(payload, robot, self.n, structs=True)
        if isinstance(samples, WireError):
            self.malformed(f"{key}: {samples}")
            return
        # what a recorder asks for again (restarted, or its records lost with a router)
        self.recent[robot - 1].append((float(samples[-1].t), payload))
        self.messages_in += 1
        self._on_samples(samples, mail.arrival)

    def _vanished(self, token: str) -> None:
        """A liveliness token went away: a robot is lost once it stays away long enough."""
        self.alive.discard(token)
        if not token.startswith(f"{self.rc.prefix}/robot/"):
            return
        parsed = parse_robot_key(self.rc.prefix, token)
        if parsed and parsed[0] not in self.finished and parsed[0] not in self.lost \
                and self.inits:
            self.gone.setdefault(parsed[0], time.time())
            if not self._linked():  # the router went, not the robot: it comes back with it
                self.unlinked_gone.add(parsed[0])
            self.losses_when_gone.setdefault(parsed[0], self.link.losses)
            self.status_note = f"robot {parsed[0]} vanished before its last sample"

    def _linked(self) -> bool:
        """This session has a router now (every token vanishes when the router does)."""
        return self.link.look()

    def _with_router(self, j: int) -> bool:
        """Robot ``j``'s token went with this session's router, not with the robot, as of
        the last :meth:`_linked`: it went while the session had none, or the session has
        lost one since (a router started again can be back before this loop looks: its
        new id tells)."""
        return j in self.unlinked_gone or not self.link.zids \
            or self.link.losses > self.losses_when_gone.get(j, self.link.losses)

    def _returned(self, j: int) -> None:
        """Robot ``j``'s liveliness token is back: a restart, or the router's return."""
        if self.gone.pop(j, None) is None:
            return  # its first token
        self._linked()  # the router's id now: one started again has a new one
        router = self._with_router(j)
        self.unlinked_gone.discard(j)
        self.losses_when_gone.pop(j, None)
        if not router:
            self._rejoin(j)  # back before the timeout: a restart
        if self.rc.clock == "lockstep" and self._again is None:
            # what the router carried when it died (or the robot had in flight) is lost:
            # the last grants again, until the clock moves (LockstepRounds._ask_again)
            self._again = (self.ledger.t, time.time() + AGAIN_FIRST_S)

    def _rejoin(self, j: int) -> None:
        """A restarted robot is back: its clock, its last state, its neighbours' samples."""
        if self.rc.clock == "lockstep" and self.faults.on_robot_lost == "wait":
            self._rejoin_waited(j)
            return
        last = self.last_state.get(j)
        if self.rc.clock != "realtime" or last is None or self.t0_wall == 0.0:
            return
        self._clock(j, self._go(j))
        self._clock(j, Resume(robot=j, seq=last.seq, t=last.t, q=last.q, z=last.z))
        # what it heard last of each neighbour, again (the newer ones are still pending)
        items = [item for (i, _sender), item in self.last_put.items() if i == j]
        self._bundle(j, last.t, False, items)
        self.rejoins.append({"robot": j, "seq": last.seq, "t_s": last.t, "wall": time.time()})
        self.status_note = f"robot {j} restarted: resumes from t = {last.t} s"
        print(f"emulator: {self.status_note}", file=sys.stderr, flush=True)

    def _rejoin_waited(self, j: int) -> None:
        """Lockstep, "wait": a restarted robot is back. It resumes from its own checkpoint
        (its state after its last round, which it puts again); it gets its ``go`` and its
        last grant again (taken already if it died after it: then it ignores it). Nothing
        else: the clock waited for it, so no delivery of the run was missed."""
        self._clock(j, self._go(j))
        if j in self.last_grant:
            self.inbox_pub[j].put(self.last_grant[j])
        t = self.latest_t[j] if math.isfinite(self.latest_t[j]) else None
        self.rejoins.append({"robot": j, "seq": self.last_seq[j], "t_s": t,
                             "wall": time.time(), "from": "checkpoint"})
        self.status_note = f"robot {j} restarted: resumes from its checkpoint (t = {t} s)"
        print(f"emulator: {self.status_note}", file=sys.stderr, flush=True)

    def _declare_lost(self) -> None:
        """Robots gone for ``lost_timeout_s``: the fleet goes on without them, by policy.

        "wait" (lockstep): no loss is declared; a robot gone that long stops the run in
        order (going on without it could not be the undisturbed run)."""
        now = time.time()
        self._linked()
        went = [j for j in self.gone if j not in self.unlinked_gone and self._with_router(j)]
        if went:
            # the router took their tokens (it died, --restart brings it back): the clock of
            # their loss starts once the link is back and they are not
            self.unlinked_gone.update(went)
            self.gone.update(dict.fromkeys(went, now))
        if not self.link.zids:
            self.gone = dict.fromkeys(self.gone, now)
            return
        for j in [j for j, since in self.gone.items()
                  if now - since >= self.faults.lost_timeout_s]:
            del self.gone[j]
            policy = self.faults.on_robot_lost
            if policy == "wait":
                self.status_note = (f"robot {j} did not come back within [faults] "
                                    f"lost_timeout_s = {self.faults.lost_timeout_s:g} s "
                                    "(on_robot_lost = \"wait\"): stopping the run; run with "
                                    "--restart, or raise lost_timeout_s above its restart time")
                print(f"emulator: {self.status_note}", file=sys.stderr, flush=True)
                # a stop in order: the recorder writes the run with this reason
                self.waited_out = True
                self.stop.set(self.status_note)
                return
            # the policy applies from the first period no robot can have started yet:
            # lockstep, after the last grant; realtime, after the wall clock's period
            if self.rc.clock == "lockstep":
                t_now = self.ledger.t if math.isfinite(self.ledger.t) else 0.0
            else:
                t_now = max(0.0, (now - self.t0_wall) * self.rc.time_scale)
            t_from = min((math.floor(t_now / self.h + 1e-9) + 1) * self.h, self.sc.duration)
            self.lost[j] = {"robot": j, "t_last_sample_s": self.latest_t[j]
                            if math.isfinite(self.latest_t[j]) else None,
                            "declared_wall": now, "policy": policy, "t_policy_s": t_from}
            self.ledger.forget(j)
            for link in self.out_links[j]:
                self._clock(link.i, Lost(robot=link.i, lost=j, t=t_from, policy=policy))
            self.status_note = (f"robot {j} lost (last sample t = "
                                f"{self.lost[j]['t_last_sample_s']} s); going on: {policy}")
            print(f"emulator: {self.status_note}", file=sys.stderr, flush=True)

    def _done(self) -> bool:
        """Every robot has sent its last sample or is lost."""
        return len(self.finished | set(self.lost)) >= self.n

    def _bundle(self, i: int, t: float, tick: bool, items: list[bytes],
                count: int | None = None) -> None:
        """Put one bundle on robot ``i``'s inbox (its deliveries packed already: ``count``
        of them if an item holds several)."""
        payload = Bundle.spliced(i, t, tick, items, count)
        if tick and self.rc.clock == "lockstep":
            self.last_grant[i] = payload
        self.inbox_pub[i].put(payload)

    def _flush_record(self, now: float | None = None) -> None:
        """Lockstep: put what :attr:`to_record` holds as one ``record``; with ``now``, only
        once :data:`RECORD_EVERY_S` has passed since the last (small fleets' rounds take
        a few ms each: several go in one)."""
        if not self.to_record or self.record_pub is None:
            return
        if now is not None and now - self.recorded_at < RECORD_EVERY_S:
            return
        robots, payloads = zip(*self.to_record, strict=True)
        self.to_record = []
        self.record_pub.put(Record(robots=list(robots), p=list(payloads)).to_wire())
        self.recorded_at = time.time() if now is None else now

    def _on_init(self, msg: Init) -> None:
        j = msg.robot
        if j in self.inits:
            return
        self.inits.add(j)
        zeros = (0.0,) * 5
        hist = DeliveryPacker(j, -1, 0.0, msg.z, zeros, msg.q, time.time(), hist=True)
        for link in self.out_links[j]:
            self.link_stats[(link.i, j)].history += 1
            item = hist.packed(0.0)
            self._bundle(link.i, 0.0, False, [item])
            self.last_put[(link.i, j)] = item

    def _on_samples(self, samples: list[Init | State], arrival: float) -> None:
        if isinstance(samples[0], Init):
            self._on_init(samples[0])
            return
        for msg in samples:
            self._on_state(msg, arrival)  # type: ignore[arg-type]

    def _on_state(self, msg: State, arrival: float) -> None:
        j, seq, t = msg.robot, msg.seq, float(msg.t)
        if self.resume and j not in self._resumed_robots:
            self._resumed_robots.add(j)
            self.last_seq[j] = seq - 1  # what came before the restart is not a gap here
            if isinstance(msg.tw, float) and seq > 0:
                # with no emulator the agents run on their own clocks: sample k is put once
                # period k - 1 is integrated, BUNDLE_WAIT_PERIODS after the wall time of
                # t_(k-1) or later; the smallest estimate is the closest (the old
                # emulator's go is gone)
                wait = BUNDLE_WAIT_PERIODS * self.h
                est = msg.tw - (t - self.h + wait) / self.rc.time_scale
                self.t0_wall = est if self.t0_wall == 0.0 else min(self.t0_wall, est)
                self.go_given = True  # as estimated: the old emulator's go is gone
        if seq <= self.last_seq[j]:
            if self.rc.clock == "lockstep":
                # a round put again: asked for after the router's return (_ask_again), or
                # a restarted robot's last one (_rejoin_waited); the emulator has it
                return
            self.malformed(f"robot {j}: repeated or old seq {seq}")
            return
        if seq != self.last_seq[j] + 1:
            self.sequence_gaps[j] = self.sequence_gaps.get(j, 0) + seq - self.last_seq[j] - 1
        self.last_seq[j] = seq
        self.latest_t[j] = t
        self.last_state[j] = msg
        if seq >= self.K:
            self.finished.add(j)
        tw = float(msg.tw) if isinstance(msg.tw, float) else arrival
        packer = DeliveryPacker(j, seq, t, msg.z, msg.zdot, msg.q, tw)
        tie = self._tie
        for link, st, heap in self._routes[j]:
            fate = link.decide(t)
            st.sent += 1
            if fate.dropped is not None:
                setattr(st, f"dropped_{fate.dropped}", getattr(st, f"dropped_{fate.dropped}") + 1)
                continue
            td = t + fate.delay
            heapq.heappush(heap, (td, next(tie), j, fate.delay - link.tau, packer.packed(td)))
        if self.rc.clock == "lockstep":
            self.ledger.sample(j, t)

    def _due(self, i: int, t: float) -> list[_Pending]:
        """Take receiver ``i``'s pending deliveries usable by ``t`` (``td <= t``)."""
        heap = self.pending[i]
        out = []
        while heap and heap[0][0] <= t + TIME_EPS:
            out.append(heapq.heappop(heap))
        return out

    def _due_round(self, i: int, t: float) -> list[_Pending]:
        """:meth:`_due` of a lockstep grant, the same list in the same order: most of what
        is pending is due (a round's ~100 deliveries of each receiver), so the heap is
        sorted once (a sorted list is a heap) and cut where ``td`` passes ``t``, not popped
        once per delivery (75 us per receiver of a 100-robot round, timed in the fleet;
        with the grouping of :meth:`_count_delivered`, ~3 % of the emulator's CPU saved,
        side by side). Realtime keeps :meth:`_due`: a period takes a few of many."""
        heap = self.pending[i]
        if not heap or heap[0][0] > t + TIME_EPS:
            return []
        heap.sort()  # (td, tie, ...): ties are unique, so heappop's order exactly
        k = bisect.bisect_right(heap, t + TIME_EPS, key=_TD)
        out = heap[:k]
        del heap[:k]  # what stays is sorted: still a heap
        return out


    def _answer_states(self, query: zenoh.Query) -> None:
        """Reply to a recorder with the state payloads kept (:attr:`recent`), each on
        ``emulator/states/<i>`` (the recorder files them as heard on the robot's state key;
        what it has already is a duplicate it drops): all of them (a restarted recorder),
        or with the selector parameter ``since=T`` those whose last sample is at ``t >= T``
        (a lockstep recorder whose ``record`` messages a router's death lost)."""
        try:
            since = float(query.parameters.get("since") or "-inf")
        except ValueError:
            since = -math.inf
        try:
            for i, kept in enumerate(self.recent):
                key = self.keys.emulator_states(i + 1)
                for t, payload in list(kept):  # a copy: the main thread appends meanwhile
                    if t >= since:
                        query.reply(key, payload)
        except Exception as exc:  # a recorder that went away meanwhile: no reason to fail
            self.malformed(f"{self.keys.emulator_states()}: answering failed: {exc}")

    def _go(self, i: int) -> Go:
        """Robot ``i``'s ``go``: the fleet's clock."""
        return Go(robot=i, clock=self.rc.clock, t0_wall=self.t0_wall,
                  time_scale=self.rc.time_scale, steps=self.K, period=self.h)

    def _answer_go(self, query: zenoh.Query) -> None:
        """Answer a query on ``robot/<i>/clock`` with robot i's ``go``, once given: a bridge
        started after it (``nhfleet run`` starts them beside the fleet) learns the fleet's
        clock and time scale instead of estimating them from the states."""
        try:
            parsed = parse_robot_key(self.rc.prefix, str(query.key_expr))
            if parsed is None or parsed[1] != "clock" or parsed[2] is not None \
                    or not 1 <= parsed[0] <= self.n or not self.go_given:
                return
            query.reply(self.keys.clock(parsed[0]), self._go(parsed[0]).to_wire())
        except Exception as exc:  # an asker that went away meanwhile: no reason to fail
            self.malformed(f"{self.keys.all_clocks}: answering failed: {exc}")

    # ---------------------------------------------------------------- main loop
    def run(self) -> int:
        """Start the fleet, carry its messages until the last sample or a stop, then stop it."""
        ks = self.keys
        live = self.session.liveliness()
        with (
            self.session.declare_subscriber(ks.all_states, self.mail),
            self.session.declare_subscriber(ks.control_stop, self.mail),
            live.declare_subscriber(ks.all_robot_alive, self.mail.liveliness, history=True),
            live.declare_subscriber(ks.recorder_alive, self.mail.liveliness, history=True),
            live.declare_token(ks.emulator_alive),
            # the fleet's emergency stop outlives its put here too: a bridge started later
            # learns of it even when no other bridge ran to hold it
            EstopHolder(self.session, ks, self._estop_changed),
            self.session.declare_queryable(ks.emulator_states(), self._answer_states),
            self.session.declare_queryable(ks.all_clocks, self._answer_go),
        ):
            code = self._run()
            time.sleep(0.2)  # let the last puts leave before the session closes
        return code

    @staticmethod
    def _estop_changed(latch: EstopLatch) -> None:
        said = f"engaged: {latch.reason}" if latch.engaged else "cleared"
        print(f"emulator: emergency stop {said}", file=sys.stderr, flush=True)

    def _resume(self) -> None:
        """Carry on a realtime run whose emulator died: no start, no go; the fleet runs on.

        The agents kept their clock and held their neighbours' last values meanwhile; the
        deliveries that were in flight are lost with the old process. From each robot's
        next sample on, everything goes on as before; a robot with no liveliness token
        now is treated as gone (the fleet's ``[faults]`` policy applies after
        ``lost_timeout_s``), and every robot counts as started.
        """
        settle = time.time() + 0.2  # the liveliness history: the tokens there are now
        while time.time() < settle:
            self._pump(settle - time.time())
        self.inits = set(range(1, self.n + 1))
        now = time.time()
        for i in range(1, self.n + 1):
            if self.keys.alive(i) not in self.alive:
                self.gone.setdefault(i, now)
        self.status_note = ("restarted: carries on the running fleet (deliveries in flight "
                            "at the crash were lost)")
        print(f"emulator: {self.status_note}", file=sys.stderr, flush=True)
        sys.setswitchinterval(2e-4)
        self.scheduling = claim_cpu()
        self._status("running", detail=self.status_note)
        self._realtime_loop()

    def _run(self) -> int:
        ks = self.keys
        code = 0
        robots = range(1, self.n + 1)
        try:
            if self.resume:
                if self.rc.clock != "realtime":
                    raise TimeoutError("emulator: --resume needs the realtime clock (a "
                                       "lockstep run cannot go on without its clock)")
                self._resume()
                return self._finish(len(self.finished) == self.n, 0)
            need = {ks.alive(i) for i in robots} | {ks.recorder_alive}
            self._status("waiting", detail="for robots and recorder")
            self._wait_until(lambda: need <= self.alive, self.rc.start_timeout_s,
                             f"liveliness of {sorted(need - self.alive)}")
            for i in robots:
                self._clock(i, Start(robot=i, clock=self.rc.clock))
            self._wait_until(lambda: len(self.inits) == self.n, self.rc.start_timeout_s,
                             "the init samples of every robot")
            realtime = self.rc.clock == "realtime"
            self.t0_wall = time.time() + (0.3 if realtime else 0.0)
            if realtime:
                sys.setswitchinterval(2e-4)  # Zenoh callbacks hand over the GIL quickly
                self.scheduling = claim_cpu()
            for i in robots:
                self._clock(i, self._go(i))
            self.go_given = True
            self._status("running")
            if realtime:
                settle_gc(young_threshold=None)
                self._realtime_loop()
            else:
                settle_gc()
                self._lockstep_loop()
            complete = len(self.finished) == self.n
            if not complete and not self.lost and not self.waited_out:
                code = 1 if self.status_note else 0
        except StopRequested:
            complete = False
        except TimeoutError as exc:
            print(str(exc), file=sys.stderr, flush=True)
            self.status_note = str(exc)
            complete, code = False, 1
        return self._finish(complete, code)

    def _finish(self, complete: bool, code: int) -> int:
        """Final statistics and everyone's stop; return the exit code."""
        robots = range(1, self.n + 1)
        self._publish_stats(final=True)
        reason = "end of run" if complete else (self.status_note or self.stop.reason
                                                or "stopped")
        for i in robots:
            self._clock(i, Stop(robot=i, reason=reason))
        self._status("done" if complete else "stopped", detail=self.status_note)
        return code

    def _status(self, state: str, detail: str = "") -> None:
        t = self.grant if math.isfinite(self.grant) else 0.0
        self.session.put(self.keys.emulator_status,
                         Status(state=state, detail=detail, t=t).to_wire())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet emulator`` / ``python -m nhfleet.net.emulator``."""
    add_run_arguments(parser)
    parser.add_argument("--resume", action="store_true",
                        help="a restarted emulator: carry on a running realtime fleet "
                        "(no start, no go)")


def run(args: argparse.Namespace) -> int:
    """Run the emulator until the fleet's last sample or a stop."""
    stop = StopFlag()
    scenario, rc = resolve_run(args)
    # a lockstep grant puts every robot's bundle at once (N = 100, rounds of 25 periods:
    # ~20 KB each): with Zenoh's 2 batches the puts waited for this process's one Zenoh
    # thread to be given a core; 16 ran 4-5 % faster (3 runs each, side by side)
    with open_session(rc.connect, rc.zenoh_config, data_queue=EMULATOR_DATA_QUEUE) as session:
        return Emulator(scenario, rc, session, stop,
                        resume=bool(getattr(args, "resume", False))).run()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.net.emulator``."""
    return process_main("python -m nhfleet.net.emulator",
                        "The network emulator and lockstep clock.",
                        add_arguments, run, argv, title="emulator")


if __name__ == "__main__":
    sys.exit(main())
