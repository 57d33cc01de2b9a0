"""The network emulator: the only path from one robot to another, and the fleet's clock.

It subscribes to every robot's state (``<prefix>/robot/*/state``) and, for every link
``j -> i`` with ``a_ij > 0`` and only for those, delivers the sample to
``<prefix>/robot/<i>/inbox/<j>`` after the link's constant delay ``tau_ij`` (the scenario's
``[delay]``, resolved per link), optionally dropping it (independent loss, Gilbert-Elliott
bursts, scheduled outages) or adding jitter (``[network]``). Every random draw comes from a
generator seeded by ``(seed, i, j)`` and consumed in sequence order, so a lockstep run is
reproducible bit for bit.

Clocks
------
``lockstep``
    A delivery is put at once, stamped with its simulated delivery time
    ``td = t + tau_ij (+ jitter)``; the receiver uses it from ``td`` on. The emulator grants
    time: with ``D`` the smallest delay a message can see (the lookahead) and ``t_min`` the
    oldest newest-sample time over the robots, every delivery with ``td <= t_min + D`` has
    been sent, so robot ``i`` may integrate up to there. A ``grant`` tells it that time and
    how many deliveries per link it must hold first. ``D = 0`` makes this a barrier per
    period; ``D >= h`` lets agents run ahead by ``D``, as conservative parallel simulation.
``realtime``
    The emulator's one thread puts each delivery at the wall time ``tw + (tau_ij + jitter) /
    time_scale`` (``tw``: the sender's publish time) and records how late it was.

Start: the emulator waits for the liveliness tokens of robots 1..N and of the recorder,
sends ``start``; each robot publishes its ``init`` sample, which goes to its out-neighbours
at once as the constant history (``hist = true``, never dropped); then ``go``.
End: once every robot has sent its last sample, the emulator publishes its final
``netstats`` and sends ``stop``.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import math
import sys
import time
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from net.session import (
    MessageQueue,
    StopFlag,
    claim_cpu,
    process_main,
    put_options,
    state_publisher_options,
    zenoh_config,
)
from net.wire import Keys, WireError, decode_state, encode, parse_robot_key
from nhfleet.runtime_config import (
    NetworkConfig,
    RuntimeConfig,
    add_run_arguments,
    min_link_delay,
    resolve_run,
)
from nhfleet.scenario import Scenario

__all__ = ["LinkStats", "LinkModel", "Emulator", "add_arguments", "run", "main"]

_EPS = 1e-9
#: Realtime: no incoming sample is handled when a delivery is due within this, s.
_EARLY_S = 0.001
#: Realtime: the loop sleeps in steps of at most this close to a due time, s.
_POLL_S = 0.0002


@dataclass
class LinkStats:
    """Counts and delay samples of one link ``sender -> receiver``."""

    sent: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_burst: int = 0
    dropped_outage: int = 0
    history: int = 0
    undelivered_at_end: int = 0
    delay_minus_configured: array = field(default_factory=lambda: array("d"))
    lateness: array = field(default_factory=lambda: array("d"))

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_burst + self.dropped_outage


def _dist(values: array) -> dict[str, Any] | None:
    if not len(values):
        return None
    a = np.asarray(values)
    return {"count": int(a.size), "mean": float(a.mean()), "min": float(a.min()),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "abs_p99": float(np.percentile(np.abs(a), 99))}


class LinkModel:
    """Loss, bursts, outages and jitter of one link, with its own random stream."""

    def __init__(self, sender: int, receiver: int, tau: float, net: NetworkConfig, seed: int
                 ) -> None:
        self.sender, self.receiver, self.tau = sender, receiver, float(tau)
        self.net = net
        self.rng = np.random.default_rng([seed, receiver, sender])
        self.bad = False
        self.outages = [(o.start_s, o.end_s) for o in net.outages
                        if o.sender == sender and o.receiver == receiver]
        self.stats = LinkStats()

    def decide(self, t: float) -> tuple[str | None, float]:
        """Fate of the sample taken at ``t``: ``(drop reason or None, delay in s)``.

        Four draws per message whatever the configuration, so streams stay aligned.
        """
        r_ge, r_ge_loss, r_loss, r_jit = self.rng.random(4)
        ge = self.net.gilbert_elliott
        reason = None
        if ge is not None:
            self.bad = (r_ge >= ge.p_bad_to_good) if self.bad else (r_ge < ge.p_good_to_bad)
            if r_ge_loss < (ge.loss_bad if self.bad else ge.loss_good):
                reason = "burst"
        if reason is None and r_loss < self.net.loss_probability:
            reason = "loss"
        if any(a <= t < b for a, b in self.outages):
            reason = "outage"
        delay = self.tau
        if self.net.jitter_s > 0:
            delay = max(0.0, self.tau + (2 * r_jit - 1) * self.net.jitter_s)
        return reason, delay


class Emulator:
    """The emulator process's state; :meth:`run` is its main loop."""

    def __init__(self, scenario: Scenario, rc: RuntimeConfig, session: zenoh.Session,
                 stop: StopFlag) -> None:
        self.sc, self.rc, self.session, self.stop = scenario, rc, session, stop
        self.keys = Keys(rc.prefix)
        self.n = scenario.n
        self.K = rc.steps(scenario.duration)
        self.h = rc.period_s
        A, tau = scenario.law.adjacency, scenario.law.tau
        self.links: dict[tuple[int, int], LinkModel] = {}
        self.out_links: dict[int, list[LinkModel]] = {j: [] for j in range(1, self.n + 1)}
        self.in_links: dict[int, list[LinkModel]] = {i: [] for i in range(1, self.n + 1)}
        for i, j in zip(*np.nonzero(A > 0), strict=True):
            link = LinkModel(int(j) + 1, int(i) + 1, tau[i, j], rc.network, scenario.seed)
            self.links[(link.sender, link.receiver)] = link
            self.out_links[link.sender].append(link)
            self.in_links[link.receiver].append(link)
        self.lookahead = min_link_delay(scenario, rc.network)
        self.q = MessageQueue()
        opts = state_publisher_options()
        self.inbox_pub = {(ln.sender, ln.receiver): session.declare_publisher(
            self.keys.inbox(ln.receiver, ln.sender), **opts) for ln in self.links.values()}
        self.clock_pub = {i: session.declare_publisher(self.keys.clock(i), **opts)
                          for i in range(1, self.n + 1)}
        self.malformed = 0
        self.malformed_examples: list[str] = []
        self.sequence_gaps: dict[int, int] = {}
        self.last_seq = {i: -1 for i in range(1, self.n + 1)}
        self.latest_t = {i: -math.inf for i in range(1, self.n + 1)}
        self.inits: set[int] = set()
        self.finished: set[int] = set()
        self.alive: set[str] = set()
        # lockstep: per link, heap of delivery times sent, and how many are <= the grant
        self.pending_td: dict[tuple[int, int], list[float]] = {k: [] for k in self.links}
        self.count_le: dict[tuple[int, int], int] = dict.fromkeys(self.links, 0)
        self.grant = -math.inf
        # realtime scheduler
        self.t0_wall = 0.0
        self._heap: list[tuple[float, int, tuple[int, int], bytes, float]] = []
        self._tie = itertools.count()
        self.started_wall = time.time()
        self.messages_in = 0
        self.status_note = ""
        self.scheduling = "normal"

    # ---------------------------------------------------------------- helpers
    def _bad(self, what: str) -> None:
        self.malformed += 1
        if len(self.malformed_examples) < 10:
            self.malformed_examples.append(what)

    def _clock(self, i: int, kind: str, **fields: Any) -> None:
        self.clock_pub[i].put(encode(kind, robot=i, **fields))

    def _wait_until(self, cond, timeout: float, what: str) -> None:
        deadline = time.time() + timeout
        while not cond():
            if self.stop.is_set():
                raise _StopRequestedError(self.stop.reason)
            if time.time() > deadline:
                raise TimeoutError(f"emulator: timed out after {timeout:.0f} s waiting for {what}")
            item = self.q.get(timeout=0.05)
            if item is not None:
                self._handle(*item)

    # ---------------------------------------------------------------- messages
    def _handle(self, key: str, payload: bytes, arrival: float) -> None:
        """Act on one message; one whose handling fails is counted as malformed."""
        try:
            self._handle_one(key, payload, arrival)
        except Exception as exc:  # no message may end the emulator (and so the run)
            self._bad(f"{key}: handling failed: {type(exc).__name__}: {exc}"[:200])

    def _handle_one(self, key: str, payload: bytes, arrival: float) -> None:
        if key.startswith("@liveliness:"):
            token = key.split(":", 1)[1]
            if payload == b"+":
                self.alive.add(token)
            else:
                self._lost(token)
            return
        if key == self.keys.control_stop:
            self.stop.set("stop message")
            return
        parsed = parse_robot_key(self.rc.prefix, key)
        if parsed is None or parsed[1] != "state" or parsed[2] is not None:
            return
        robot = parsed[0]
        # decode_state refuses a non-finite vector: inf/nan is never forwarded to a law.
        msg = decode_state(payload, robot, self.n)
        if isinstance(msg, WireError):
            self._bad(f"{key}: {msg}")
            return
        self.messages_in += 1
        if msg["kind"] == "init":
            self._on_init(robot, msg)
        else:
            self._on_state(robot, msg, arrival)

    def _lost(self, token: str) -> None:
        self.alive.discard(token)
        if token.startswith(f"{self.rc.prefix}/robot/"):
            parsed = parse_robot_key(self.rc.prefix, token)
            if parsed and parsed[0] not in self.finished and self.inits:
                self.status_note = f"robot {parsed[0]} vanished before its last sample"
                self.stop.set(self.status_note)

    def _on_init(self, j: int, msg: dict[str, Any]) -> None:
        if j in self.inits:
            return
        self.inits.add(j)
        for link in self.out_links[j]:
            link.stats.history += 1
            payload = encode("delivery", robot=j, to=link.receiver, seq=-1, t=0.0, td=0.0,
                             z=msg["z"], zdot=[0.0] * 5, q=msg["q"], hist=True, tw=time.time())
            self.inbox_pub[(j, link.receiver)].put(payload)
            heapq.heappush(self.pending_td[(j, link.receiver)], 0.0)

    def _on_state(self, j: int, msg: dict[str, Any], arrival: float) -> None:
        seq, t = msg["seq"], float(msg["t"])
        if seq <= self.last_seq[j]:
            self._bad(f"robot {j}: repeated or old seq {seq}")
            return
        if seq != self.last_seq[j] + 1:
            self.sequence_gaps[j] = self.sequence_gaps.get(j, 0) + seq - self.last_seq[j] - 1
        self.last_seq[j] = seq
        self.latest_t[j] = t
        if seq >= self.K:
            self.finished.add(j)
        tw = float(msg.get("tw", arrival)) if isinstance(msg.get("tw"), float) else arrival
        for link in self.out_links[j]:
            reason, delay = link.decide(t)
            st = link.stats
            st.sent += 1
            if reason is not None:
                setattr(st, f"dropped_{reason}", getattr(st, f"dropped_{reason}") + 1)
                continue
            fields = dict(robot=j, to=link.receiver, seq=seq, t=t, z=msg["z"], zdot=msg["zdot"],
                          q=msg["q"], hist=False, tw=tw)
            key = (j, link.receiver)
            if self.rc.clock == "lockstep":
                td = t + delay
                self.inbox_pub[key].put(encode("delivery", td=td, **fields))
                heapq.heappush(self.pending_td[key], td)
                st.delivered += 1
                st.delay_minus_configured.append(delay - link.tau)
                st.lateness.append(0.0)
            else:
                due = tw + delay / self.rc.time_scale
                td = t + delay
                heapq.heappush(self._heap, (due, next(self._tie), key,
                                            encode("delivery", td=td, **fields), delay))

    # ---------------------------------------------------------------- lockstep grants
    def _update_grant(self) -> None:
        t_min = min(self.latest_t.values())
        if t_min == -math.inf:
            return
        grant = min(t_min + self.lookahead, self.sc.duration)
        if grant <= self.grant + _EPS:
            return
        self.grant = grant
        for key, heap in self.pending_td.items():
            while heap and heap[0] <= grant + _EPS:
                heapq.heappop(heap)
                self.count_le[key] += 1
        for i in range(1, self.n + 1):
            expect = {str(ln.sender): self.count_le[(ln.sender, i)] for ln in self.in_links[i]}
            self._clock(i, "grant", t=grant, expect=expect)

    def _lockstep_loop(self) -> None:
        next_stats = time.time() + self.rc.network.stats_interval_s
        while len(self.finished) < self.n and not self.stop.is_set():
            item = self.q.get(timeout=0.05)
            if item is not None:
                self._handle(*item)
                for more in self.q.drain():
                    self._handle(*more)
            self._update_grant()
            if time.time() >= next_stats:
                self._publish_stats(final=False)
                next_stats = time.time() + self.rc.network.stats_interval_s

    # ---------------------------------------------------------------- realtime deliveries
    def _deliver_due(self) -> float:
        """Put every delivery that is due; return the wall time of the next one (inf)."""
        heap = self._heap
        while heap:
            due = heap[0][0]
            left = due - time.time()
            if left > _POLL_S:
                return due
            while left > 0:  # close in on the due time with short sleeps
                time.sleep(left)
                left = due - time.time()
            _, _, key, payload, delay = heapq.heappop(heap)
            self.inbox_pub[key].put(payload)
            late = (time.time() - due) * self.rc.time_scale
            st = self.links[key].stats
            st.delivered += 1
            st.lateness.append(late)
            st.delay_minus_configured.append(delay + late - self.links[key].tau)
        return math.inf

    def _realtime_loop(self) -> None:
        """One thread for incoming samples and deliveries, deliveries first.

        An incoming sample is handled only when no delivery is due within ``_EARLY_S``;
        handling one takes ~0.1 ms, so a delivery waits for at most that. (A separate
        delivery thread competes for the GIL and is woken 1-2 ms late on a loaded machine.)
        """
        interval = self.rc.network.stats_interval_s
        next_stats = time.time() + interval
        while len(self.finished) < self.n and not self.stop.is_set():
            next_due = self._deliver_due()
            now = time.time()
            # statistics go out in an idle moment if there is one, but at the latest a
            # quarter interval late: under load there may be none, and they must not go stale
            if now >= next_stats and (next_due - now > 10 * _EARLY_S
                                      or now >= next_stats + 0.25 * interval):
                self._publish_stats(final=False)
                next_stats = now + interval
                continue  # deliveries first again
            wait = min(next_due - time.time() - _EARLY_S, 0.05)
            if wait <= 0:  # a delivery is due within _EARLY_S: incoming samples wait
                time.sleep(max(0.0, min(next_due - time.time() - _POLL_S, _EARLY_S)))
                continue
            item = self.q.get(timeout=wait)
            if item is not None:
                self._handle(*item)
        # deliveries still queued come after every robot's last sample: count them
        for _, _, key, _, _ in self._heap:
            self.links[key].stats.undelivered_at_end += 1
        self._heap.clear()

    # ---------------------------------------------------------------- statistics
    def stats(self, final: bool) -> dict[str, Any]:
        links = []
        tot = LinkStats()
        all_err, all_late = array("d"), array("d")
        for (j, i), link in sorted(self.links.items()):
            s = link.stats
            links.append({
                "sender": j, "receiver": i, "tau_s": link.tau, "sent": s.sent,
                "delivered": s.delivered, "dropped": s.dropped,
                "dropped_loss": s.dropped_loss, "dropped_burst": s.dropped_burst,
                "dropped_outage": s.dropped_outage, "history": s.history,
                "undelivered_at_end": s.undelivered_at_end,
                "delay_minus_configured_s": _dist(s.delay_minus_configured) if final else None,
                "lateness_s": _dist(s.lateness) if final else None,
            })
            for name in ("sent", "delivered", "dropped_loss", "dropped_burst", "dropped_outage",
                         "history", "undelivered_at_end"):
                setattr(tot, name, getattr(tot, name) + getattr(s, name))
            if final:
                all_err += s.delay_minus_configured
                all_late += s.lateness
        return {
            "final": final, "clock": self.rc.clock, "t": max(self.latest_t.values()),
            "wall_s": time.time() - self.started_wall, "lookahead_s": self.lookahead,
            "totals": {"sent": tot.sent, "delivered": tot.delivered, "dropped": tot.dropped,
                       "dropped_loss": tot.dropped_loss, "dropped_burst": tot.dropped_burst,
                       "dropped_outage": tot.dropped_outage, "history": tot.history,
                       "undelivered_at_end": tot.undelivered_at_end,
                       "messages_in": self.messages_in},
            "delay_minus_configured_s": _dist(all_err) if final else None,
            "lateness_s": _dist(all_late) if final else None,
            "malformed": self.malformed, "malformed_examples": self.malformed_examples,
            "sequence_gaps": {str(k): v for k, v in self.sequence_gaps.items()},
            "links": links, "network": self.rc.network.to_json(), "note": self.status_note,
            "scheduling": self.scheduling,
        }

    def _publish_stats(self, final: bool) -> None:
        self.session.put(self.keys.emulator_stats, encode("netstats", **self.stats(final)),
                         **put_options())

    # ---------------------------------------------------------------- main loop
    def run(self) -> int:
        ks = self.keys
        subs = [
            self.session.declare_subscriber(ks.all_states, self.q),
            self.session.declare_subscriber(ks.control_stop, self.q),
        ]
        live = self.session.liveliness()
        live_cb = _LivelinessToQueue(self.q)
        subs.append(live.declare_subscriber(ks.all_robot_alive, live_cb, history=True))
        subs.append(live.declare_subscriber(ks.recorder_alive, live_cb, history=True))
        token = live.declare_token(ks.emulator_alive)
        code = 0
        try:
            need = {ks.alive(i) for i in range(1, self.n + 1)} | {ks.recorder_alive}
            self._status("waiting", detail="for robots and recorder")
            self._wait_until(lambda: need <= self.alive, self.rc.start_timeout_s,
                             f"liveliness of {sorted(need - self.alive)}")
            for i in range(1, self.n + 1):
                self._clock(i, "start", clock=self.rc.clock)
            self._wait_until(lambda: len(self.inits) == self.n, self.rc.start_timeout_s,
                             "the init samples of every robot")
            self.t0_wall = time.time() + (0.3 if self.rc.clock == "realtime" else 0.0)
            if self.rc.clock == "realtime":
                sys.setswitchinterval(2e-4)  # Zenoh callbacks hand over the GIL quickly
                self.scheduling = claim_cpu()
            for i in range(1, self.n + 1):
                self._clock(i, "go", clock=self.rc.clock, t0_wall=self.t0_wall,
                            time_scale=self.rc.time_scale, steps=self.K, period=self.h)
            self._status("running")
            if self.rc.clock == "realtime":
                self._realtime_loop()
            else:
                self._lockstep_loop()
            complete = len(self.finished) == self.n
            if not complete:
                code = 1 if self.status_note else 0
        except _StopRequestedError:
            complete = False
        except TimeoutError as exc:
            print(str(exc), file=sys.stderr, flush=True)
            self.status_note = str(exc)
            complete, code = False, 1
        self._publish_stats(final=True)
        for i in range(1, self.n + 1):
            self._clock(i, "stop", reason="end of run" if complete else (
                self.status_note or self.stop.reason or "stopped"))
        self._status("done" if complete else "stopped", detail=self.status_note)
        time.sleep(0.2)  # let the last puts leave before the session closes
        token.undeclare()
        for s in subs:
            s.undeclare()
        return code

    def _status(self, state: str, detail: str = "") -> None:
        self.session.put(self.keys.emulator_status,
                         encode("status", state=state, detail=detail, t=self.grant
                                if math.isfinite(self.grant) else 0.0))


class _StopRequestedError(Exception):
    pass


class _LivelinessToQueue:
    """Liveliness samples into the message queue as ``@liveliness:<key>`` with ``+``/``-``."""

    def __init__(self, q: MessageQueue) -> None:
        self.q = q

    def __call__(self, sample: zenoh.Sample) -> None:
        mark = b"+" if sample.kind == zenoh.SampleKind.PUT else b"-"
        self.q._q.put((f"@liveliness:{sample.key_expr}", mark, time.time()))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet emulator`` / ``python -m net.emulator``."""
    add_run_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the emulator until the fleet's last sample or a stop."""
    stop = StopFlag()
    scenario, rc = resolve_run(args)
    conf = zenoh_config("client", rc.connect, config_file=rc.zenoh_config)
    with zenoh.open(conf) as session:
        return Emulator(scenario, rc, session, stop).run()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m net.emulator``."""
    return process_main("python -m net.emulator", "The network emulator and lockstep clock.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
