"""What an agent puts about itself: its samples (every vector finite) and its status.

:class:`Reporting` is a mixin of :class:`nhfleet.agents.process.Agent` (its state lives
there).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from nhfleet.net.wire import State, Status, pack_samples

if TYPE_CHECKING:
    from nhfleet.agents.sampled import RoundSamples

__all__ = ["STATUS_INTERVAL_S", "CPU_PHASES", "STATUS_FLEET_RATE_HZ", "MEMORY_INTERVAL_S",
           "MEMORY_FLEET_RATE_HZ", "Reporting", "status_interval_s", "memory_interval_s"]

#: Wall seconds between two status reports of a running agent (in a fleet of up to
#: :data:`STATUS_FLEET_RATE_HZ` robots; see :func:`status_interval_s`).
STATUS_INTERVAL_S = 1.0
#: The phases of an agent's periods whose main-thread CPU a status reports
#: (``cpu_phases_s``); the rest of ``cpu_s`` is its Zenoh threads, statuses and collector.
CPU_PHASES = ("take", "integrate", "put")
#: The statuses a second of a whole fleet, at most: each costs the recorder ~0.3 ms of CPU
#: and the agent ~0.1 ms (1,000 robots at one a second each kept a third of a core
#: busy in the recorder alone).
STATUS_FLEET_RATE_HZ = 100.0
#: Wall seconds between two readings of the agent's memory for its status (in a fleet of
#: up to 10 x :data:`MEMORY_FLEET_RATE_HZ` robots; see :func:`memory_interval_s`).
MEMORY_INTERVAL_S = 10.0
#: The memory readings a second of a whole fleet, at most: each is ~2 ms of the agent's
#: CPU (the kernel walks every mapping), so 1,000 robots reading every 10 s kept 0.2-0.4
#: of a core busy.
MEMORY_FLEET_RATE_HZ = 10.0
#: Floats of a sample's vectors: z, q, zdot (5 each), u, nu (3 each), both margins (2 each).
_SAMPLE_VALUES = 25

Vec = tuple[float, ...]


def _fleet_interval(n: int, interval_s: float, fleet_rate_hz: float) -> float:
    """Each agent's ``interval_s``, longer where ``n`` agents at that interval would
    exceed ``fleet_rate_hz`` for the whole fleet."""
    return max(interval_s, n / fleet_rate_hz)


def status_interval_s(n: int) -> float:
    """Wall seconds between two status reports of each agent of an ``n``-robot fleet:
    :data:`STATUS_INTERVAL_S`, longer above :data:`STATUS_FLEET_RATE_HZ` robots (10 s at
    1,000) so that the fleet's statuses stay at that rate."""
    return _fleet_interval(n, STATUS_INTERVAL_S, STATUS_FLEET_RATE_HZ)


def memory_interval_s(n: int) -> float:
    """Wall seconds between two memory readings of each agent of an ``n``-robot fleet:
    :data:`MEMORY_INTERVAL_S`, longer above 10 x :data:`MEMORY_FLEET_RATE_HZ` robots (100 s
    at 1,000), so that the fleet's readings stay at that rate (the last status reads it
    whatever the interval)."""
    return _fleet_interval(n, MEMORY_INTERVAL_S, MEMORY_FLEET_RATE_HZ)


def _floats(a: Any) -> tuple[float, ...]:
    # tolist() gives Python floats in one call (a loop of float() over numpy is ~5x slower)
    return tuple(np.asarray(a, dtype=float).reshape(-1).tolist())


def _all_finite(values: Sequence[float]) -> bool:
    # a finite sum has no inf or nan among its terms (either makes the sum inf or nan):
    # one C loop, ~0.8 us for a sample's 25 floats where the test of each took ~1.9; only
    # a sum that is not finite (a term that is not, or finite ones overflowing) needs it
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def _finite_or_zero(a: Any) -> tuple[float, ...]:
    """The values as floats, a non-finite one replaced by 0 (never put inf/nan on the wire)."""
    values = _floats(a)
    return values if _all_finite(values) else tuple(
        x if math.isfinite(x) else 0.0 for x in values)

def _memory_mb() -> tuple[float, float]:
    """This process's proportional and resident memory (PSS, RSS), MB (Linux; else -1).

    PSS counts a page shared by k processes as 1/k: the memory a fleet of agents really
    costs per agent, where RSS counts the shared interpreter and libraries in full.
    """
    found = {"Pss": -1.0, "Rss": -1.0}
    try:
        with open("/proc/self/smaps_rollup") as fh:
            for line in fh:
                key = line.split(":", 1)[0]
                if key in found:
                    found[key] = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return found["Pss"], found["Rss"]


class Reporting:
    """The agent's samples and status reports."""

    # ---------------------------------------------------------------- publishing
    def _publish_state(self, final: bool) -> None:
        """Put the current sample as one ``state`` (realtime)."""
        self.state_pub.put(self._sample(final).to_wire())

    def _sample_map(self, final: bool) -> dict[str, Any]:
        """The current sample as the map of its fields, an element of a lockstep round's
        ``states``: ``self._sample(final).fields_map()`` (the same keys in the same order,
        the same floats), built at once in the usual case of a compiled period's finite
        output (~2 us where the message and its map took ~9; a round builds one per
        period)."""
        core = self.core
        flat = core.sample_values()
        if flat is None or len(flat) != _SAMPLE_VALUES or not _all_finite(flat):
            return self._sample(final).fields_map()
        return self._map_of(core.k, flat, core.stale, int(core.state.chart[0]),
                            bool(self._saturated_last), final)

    def _map_of(self, k: int, flat: list[float], stale: list[int], chart: int,
                saturated: bool, final: bool) -> dict[str, Any]:
        """Sample ``k`` as the map of its fields, from its floats in the wire's order
        (every one finite): what :meth:`_sample_map` builds, for a period of a round
        integrated in one call too (:meth:`SampledAgent.step_round`)."""
        z, q = self._last_finite = (tuple(flat[0:5]), tuple(flat[5:10]))
        return {"robot": self.robot, "seq": k, "t": k * self.core.period, "z": z, "q": q,
                "zdot": tuple(flat[10:15]), "u": tuple(flat[15:18]), "nu": tuple(flat[18:21]),
                "margins": tuple(flat[21:23]), "margins_min": tuple(flat[23:25]),
                "saturated": saturated, "stale": [int(j) for j in stale],
                "chart": chart, "last": final, "tw": time.time()}

    def _round_samples(self, got: RoundSamples) -> list[dict[str, Any] | tuple[int, bytes]]:
        """A round's samples as elements of its ``states``: packed from the round's floats
        at once (:func:`nhfleet.net.wire.pack_samples`: the bytes of :meth:`_map_of`'s
        maps, without making them: ~2 us of Python a period, on cold caches ~5), or its
        maps without the compiled packer. One ``tw`` for the round: its samples go out in
        one put."""
        packed = pack_samples(self.robot, got.k0, self.core.period, self.K, got.wire,
                              got.chart, got.stale, got.senders, time.time())
        if packed is None:
            return [self._map_of(k, flat, stale, chart, False, k == self.K)
                    for k, flat, stale, chart in got.periods()]
        last = got.wire[-1].tolist()
        self._last_finite = (tuple(last[0:5]), tuple(last[5:10]))
        return [(len(got.wire), packed)]

    def _sample(self, final: bool) -> State:
        """The current sample, every vector finite."""
        core = self.core
        # every vector's floats in one list, checked at once: the usual case (each value
        # finite) in ~4 us where one conversion and check per vector took ~30 (a lockstep
        # round builds a sample per period); the same floats either way, and anything else
        # takes the vector-by-vector path below. After a compiled period the list is its
        # output already (no numpy call at all)
        flat = core.sample_values()
        fast = flat is not None and len(flat) == _SAMPLE_VALUES and _all_finite(flat)
        if not fast:
            with np.errstate(all="ignore"):
                z_a, q_a = core.z(), core.q()
                margins = core.margins()
                nu = core.nu()
            try:
                flat = (z_a.tolist() + q_a.tolist() + core.zdot.tolist() + core.u.tolist()
                        + nu.tolist() + [*map(float, margins), *map(float, core.margins_min)])
                fast = len(flat) == _SAMPLE_VALUES and _all_finite(flat)
            except (AttributeError, TypeError):
                fast = False
        if fast:
            assert flat is not None
            self._last_finite = (tuple(flat[0:5]), tuple(flat[5:10]))
            return self._state_msg(final, *self._last_finite, tuple(flat[10:15]),
                                   tuple(flat[15:18]), tuple(flat[18:21]),
                                   tuple(flat[21:23]), tuple(flat[23:25]), held=False)
        z, q = _floats(z_a), _floats(q_a)
        held = False
        if _all_finite(z) and _all_finite(q):
            self._last_finite = (z, q)
        elif self._last_finite is not None:
            # the core never keeps a non-finite state; this is the last line of defence:
            # a neighbour must never receive inf/nan
            self.unpublishable += 1
            z, q = self._last_finite
            held = True
        zdot = _finite_or_zero(core.zdot) if not held else (0.0,) * 5
        return self._state_msg(final, z, q, zdot, _finite_or_zero(core.u),
                               _finite_or_zero(nu), _finite_or_zero(margins),
                               _finite_or_zero(core.margins_min), held=held)

    def _state_msg(self, final: bool, z: Vec, q: Vec, zdot: Vec, u: Vec, nu: Vec,
                   margins: Vec, margins_min: Vec, *, held: bool) -> State:
        core = self.core
        return State.made(
            robot=self.robot, seq=core.k, t=core.t, z=z, q=q, zdot=zdot, u=u, nu=nu,
            margins=margins, margins_min=margins_min,
            saturated=bool(self._saturated_last) or held, chart=int(core.state.chart[0]),
            stale=[int(j) for j in core.stale], last=final, tw=time.time(),
        )

    def _memory(self, final: bool) -> tuple[float, float]:
        """PSS and RSS, MB, read at most every :func:`memory_interval_s` by the periodic
        statuses (and at the end): the kernel walks every mapping to answer, ~2 ms of
        CPU for an agent here, too much for every status. Not for the status at ``go``
        (``running`` is not set yet): read by every robot at once, 32 robots' readings
        made the first samples of a realtime run 12-15 ms late."""
        now = time.time()
        if final or (self.running and now - self._memory_at >= memory_interval_s(self.sc.n)):
            self._memory_cache, self._memory_at = _memory_mb(), now
        return self._memory_cache

    def _status_if_due(self, detail: str = "") -> None:
        """The "running" status, once its interval has passed since the last status."""
        if self.running and time.time() >= self.next_status:
            self._status("running", detail=detail)

    def _stagger_statuses(self) -> None:
        """At ``go``: the first periodic status of robot ``i`` a share ``(i - 1) / N`` of
        the interval later, so that the fleet's statuses and memory readings spread over
        the interval. Taken all at once, every 10 s, the readings cost 32 agents ~60 ms
        of CPU within a period, and a realtime fleet's samples of that moment came
        20-40 ms late (measured, N = 32 at 50 Hz: 9-74 of 32,032 samples a period late
        per 20 s run, none once spread)."""
        n = self.sc.n  # robots are 1..n
        self.next_status = time.time() + status_interval_s(n) * (self.robot - 1) / n
        # the first reading a memory interval after go, not at the first periodic status:
        # a short lockstep run (100 robots, 2 s of wall) spent ~0.3 s of CPU on a reading
        # per robot within its first second; the last status reads it whatever the length
        self._memory_at = time.time()

    def _status(self, state: str, detail: str = "") -> None:
        core = self.core
        pss, rss = self._memory(final=state != "running")
        self.status_pub.put(Status(
            robot=self.robot, state=state, detail=detail, t=core.t, seq=core.k, extra=dict(
            hold=self.rc.hold, clock=self.rc.clock, saturated_periods=core.saturated_periods,
            last_error=core.last_error, malformed=self.malformed.count,
            malformed_examples=self.malformed.examples, overruns=self.overruns,
            nfev=core.nfev, wait_s=self.wait_s, compute_s=self.compute_s,
            cpu_s=0.0 if self.cpu_at_go is None else time.process_time() - self.cpu_at_go,
            cpu_phases_s=dict(self.cpu_phase_s),
            periods=core.k, pss_mb=pss, rss_mb=rss,
            budget_periods=core.budget_periods, held_periods=core.held_periods,
            nonfinite_periods=core.nonfinite_periods + self.unpublishable,
            stale_periods=core.stale_periods, stale=[int(j) for j in core.stale],
            handler_errors=self.handler_errors, deferred_periods=core.deferred_periods,
            noncausal_periods=core.noncausal_periods,
            own_clock_periods=self.own_clock_periods,
            lost_neighbours={str(j): t for j, t in self.lost_neighbours.items()},
            dropped_links=sorted(self.dropped_links),
            **self._feedback_status(),
        )).to_wire())
        self.next_status = time.time() + status_interval_s(self.sc.n)
