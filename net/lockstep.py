"""The lockstep clock without a network: link model, grant ledger, agent gate, simulator.

Everything the emulator and the agents agree on to make a lockstep run reproducible bit
for bit lives here, free of Zenoh, so that it is unit-tested directly and the networked
fleet, the in-process simulator and the tests share one implementation.

Links are indexed as the paper's ``a_ij``: **receiver** ``i`` hears **sender** ``j``; a link
is the pair ``(i, j)`` everywhere (``tau[i - 1, j - 1]``; the bundles on ``robot/<i>/inbox``).

* :class:`LinkModel`: loss, Gilbert-Elliott bursts, outages and jitter of one link, with its
  own random stream seeded by ``(seed, i, j)`` and consumed once per sample in ``seq`` order.
* :class:`GrantLedger` (emulator side): with ``D`` the smallest delay a message can see
  (the lookahead) and ``t_min`` the oldest newest-sample time over the robots, every
  delivery with ``td <= t_min + D`` is known; the grant is that time, and each receiver's
  bundle carries it with those deliveries (one message: no count to check).
* :class:`Gate` (agent side): a period starting at ``t_k`` may be integrated once a grant
  ``>= t_k`` has come (its bundle brought the deliveries with it).
* :func:`simulate_lockstep`: the whole fleet in one process under exactly these rules.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from nhfleet.net.config.runtime import NetworkConfig, RuntimeConfig, link_arrays
from nhfleet.net.config.scenario import Scenario
from numpy.typing import NDArray

__all__ = ["TIME_EPS", "LinkModel", "GrantLedger", "Gate", "Fate", "LockstepRun",
           "links_of", "lockstep_start", "simulate_lockstep"]

#: Tolerance of simulated-time comparisons (a delivery time <= a grant), s.
TIME_EPS = 1e-9


@dataclass(frozen=True)
class Fate:
    """What the network does to one sample on one link: dropped (and why) or delayed."""

    dropped: str | None
    delay: float


class LinkModel:
    """Loss, bursts, outages and jitter of the link ``j -> i`` (receiver ``i``, sender ``j``).

    Parameters
    ----------
    i, j : int
        Receiver and sender, robots 1..N.
    tau : float
        The link's constant delay ``tau_ij``, s.
    net : NetworkConfig
        Loss, bursts, jitter and outages of the scenario.
    seed : int
        The scenario's seed; the stream is ``default_rng([seed, i, j])``.
    """

    def __init__(self, i: int, j: int, tau: float, net: NetworkConfig, seed: int) -> None:
        self.i, self.j, self.tau = int(i), int(j), float(tau)
        self.net = net
        self.rng = np.random.default_rng([seed, self.i, self.j])
        self.bad = False  # Gilbert-Elliott state
        self.outages = [(o.start_s, o.end_s) for o in net.outages
                        if o.sender == self.j and o.receiver == self.i]
        #: draws taken from the stream ahead, a block at a time (the same numbers in the
        #: same order as four at a time: one call to numpy per block, not per sample)
        self._draws: list[list[float]] = []
        self._next = 0
        #: a link that neither loses nor jitters nor goes down: every fate is this one (its
        #: draws are still taken, so that its stream stays where the others' are)
        self._fixed = Fate(None, self.tau) if (
            net.gilbert_elliott is None and net.loss_probability == 0.0
            and net.jitter_s == 0.0 and not self.outages) else None

    @property
    def fixed(self) -> bool:
        """Whether every sample's fate is delivery after ``tau``: no loss, no jitter, no
        outage (its draws, taken all the same, decide nothing)."""
        return self._fixed is not None

    #: Samples whose draws are taken from the stream at once.
    BLOCK = 256

    def decide(self, t: float) -> Fate:
        """Fate of the sample taken at ``t``.

        Four draws per sample whatever the configuration, so streams stay aligned between
        configurations that differ only in their loss or jitter.
        """
        if self._next >= len(self._draws):
            self._draws, self._next = self.rng.random((self.BLOCK, 4)).tolist(), 0
        if self._fixed is not None:
            self._next += 1
            return self._fixed
        r_ge, r_ge_loss, r_loss, r_jit = self._draws[self._next]
        self._next += 1
        ge = self.net.gilbert_elliott
        reason = None
        if ge is not None:
            self.bad = (r_ge >= ge.p_bad_to_good) if self.bad else (r_ge < ge.p_good_to_bad)
            if r_ge_loss < (ge.loss_bad if self.bad else ge.loss_good):
                reason = "burst"
        if reason is None and r_loss < self.net.loss_probability:
            reason = "loss"
        if self.outages and any(a <= t < b for a, b in self.outages):
            reason = "outage"
        delay = self.tau
        if self.net.jitter_s > 0:
            delay = max(0.0, self.tau + (2 * r_jit - 1) * self.net.jitter_s)
        return Fate(reason, delay)


def links_of(scenario: Scenario, net: NetworkConfig) -> dict[tuple[int, int], LinkModel]:
    """Every link ``(i, j)`` with ``a_ij > 0``, in row-major order of the adjacency matrix."""
    li, lj, tau = link_arrays(scenario.law)
    return {(i + 1, j + 1): LinkModel(i + 1, j + 1, t, net, scenario.seed)
            for i, j, t in zip(li.tolist(), lj.tolist(), tau.tolist(), strict=True)}


class GrantLedger:
    """The emulator's account of how far every receiver may integrate (lockstep).

    Parameters
    ----------
    links : iterable of (i, j)
        The links, receiver first.
    robots : int
        N; robots are 1..N.
    lookahead : float
        ``D``, the smallest delay a message can see, s (``inf`` without links).
    end : float
        The run's duration: no grant goes past it.

    With ``t_min`` the oldest newest-sample time over the robots, every delivery with
    ``td <= t_min + D`` is known (a sample not yet in has ``t > t_min``, so ``td >= t + D
    > t_min + D``): the grant. A robot whose samples come in batches of a round (``states``)
    moves ``t_min`` once per round, so a grant opens the next round.
    """

    def __init__(self, links: Iterable[tuple[int, int]], robots: int, lookahead: float,
                 end: float) -> None:
        self.links = list(links)
        self.lookahead, self.end = float(lookahead), float(end)
        self.latest = {r: -math.inf for r in range(1, robots + 1)}
        self.t = -math.inf  # the last grant

    def sample(self, j: int, t: float) -> None:
        """Robot ``j``'s newest sample is at ``t`` (its deliveries already taken)."""
        self.latest[j] = t

    def forget(self, j: int) -> None:
        """Robot ``j`` is lost: the clock no longer waits for its samples."""
        self.latest.pop(j, None)

    def advance(self) -> float | None:
        """The new grant time if it moved forward, else None."""
        if not self.latest:  # every robot lost: nothing left to grant
            return None
        t_min = min(self.latest.values())
        if t_min == -math.inf:
            return None
        grant = min(t_min + self.lookahead, self.end)
        if grant <= self.t + TIME_EPS:
            return None
        self.t = grant
        return grant


class Gate:
    """The agent's side of the lockstep clock: the newest grant."""

    def __init__(self) -> None:
        self.t = -math.inf

    def grant(self, t: float) -> None:
        """Take a grant; an older or equal one changes nothing."""
        if t > self.t:
            self.t = float(t)

    def open(self, t: float) -> bool:
        """May the period starting at ``t`` be integrated?"""
        return self.t >= t - TIME_EPS

    def opens(self, k: int, period: float, end: int) -> int:
        """How many periods from ``k`` on (``t_m = m period``, ``m < end``) the gate opens:
        as many as :meth:`open` is true for one after the other, found from the grant's
        time instead of asking each (a round of 26 periods asked 27 times)."""
        if k >= end or not self.open(k * period):
            return 0
        m = min(end - 1, max(k, math.floor((self.t + TIME_EPS) / period)))
        while m + 1 < end and self.open((m + 1) * period):  # the floor's rounding, either way
            m += 1
        while not self.open(m * period):
            m -= 1
        return m - k + 1


@dataclass
class LockstepRun:
    """What :func:`simulate_lockstep` returns: states at ``t_k = k h`` and link counts."""

    t: NDArray[np.float64]
    z: NDArray[np.float64]  # (K + 1, N, 5)
    q: NDArray[np.float64]  # (K + 1, N, 5)
    delivered: dict[tuple[int, int], int] = field(default_factory=dict)
    dropped: dict[tuple[int, int], int] = field(default_factory=dict)
    saturated_periods: int = 0
    #: CPU seconds of every ``SampledAgent.step`` call, and the right-hand-side evaluations
    step_cpu_s: list[float] = field(default_factory=list)
    nfev: int = 0


def lockstep_start(scenario: Scenario, rc: RuntimeConfig, *, step: str | None = None
                   ) -> tuple[list[Any], dict[tuple[int, int], LinkModel],
                              dict[int, list[LinkModel]]]:
    """A fleet of :class:`~nhfleet.agents.sampled.SampledAgent` at ``t = 0`` under the
    lockstep rules: the constant history delivered on every link (at once, never
    dropped), each agent started. Returns the agents, every link's model (as
    :func:`links_of`) and each sender's out-links, in that order.

    ``step`` as :func:`simulate_lockstep`'s.
    """
    from nhfleet.agents.sampled import Sample, SampledAgent

    law, n, h = scenario.law, scenario.n, rc.period_s
    horizon = 2.0 * h + 2.0 * rc.network.jitter_s
    kw = {} if step is None else {"step": step}
    agents = [SampledAgent(i + 1, law.adjacency[i], law.p[i], law.q[i], law.k[i],
                           scenario.transform, scenario.q0[i],
                           None if scenario.offsets is None else scenario.offsets[i],
                           hold=rc.hold, period=h, nu_limit=scenario.nu_limit, rtol=rc.rtol,
                           atol=rc.atol, foh_horizon=horizon, **kw) for i in range(n)]
    links = links_of(scenario, rc.network)
    out: dict[int, list[LinkModel]] = {j: [] for j in range(1, n + 1)}
    for link in links.values():
        out[link.j].append(link)
    zeros = (0.0,) * 5
    for a in agents:  # the constant history, delivered at once and never dropped
        z0 = tuple(float(x) for x in a.z())
        for link in out[a.robot]:
            agents[link.i - 1].deliver(a.robot, Sample(0.0, 0.0, z0, zeros, -1))
    for a in agents:
        a.advance_links(0.0)
        a.start()
    return agents, links, out


def simulate_lockstep(scenario: Scenario, rc: RuntimeConfig, *, step: str | None = None,
                      on_period: Callable[[int, list[Any]], None] | None = None
                      ) -> LockstepRun:
    """Run the fleet in one process under the lockstep rules of the networked run.

    Every robot is a :class:`~nhfleet.agents.sampled.SampledAgent`; every message goes through the
    same :class:`LinkModel` (loss, bursts, outages, jitter) in the same order as in the
    emulator, and a robot uses a delivery from ``td = t + delay`` on. The result equals a
    networked ``nhfleet run --clock lockstep`` bit for bit (the floats cross the wire
    unchanged).

    Parameters
    ----------
    scenario, rc : Scenario, RuntimeConfig
        The fleet and its runtime options (``hold``, ``period_s``, ``network``, tolerances).
    step : {"c", "python"}, optional
        The agents' period implementation (default: as an agent process chooses).
    on_period : callable, optional
        ``on_period(k, agents)`` after every period ``k`` (the agents are
        :class:`~nhfleet.agents.sampled.SampledAgent`), e.g. to record their counters.
    """
    from nhfleet.agents.sampled import Sample

    n, h = scenario.n, rc.period_s
    K = rc.steps(scenario.duration)
    agents, links, out = lockstep_start(scenario, rc, step=step)
    run = LockstepRun(np.arange(K + 1) * h, np.empty((K + 1, n, 5)), np.empty((K + 1, n, 5)),
                      dict.fromkeys(links, 0), dict.fromkeys(links, 0))
    for k in range(K + 1):
        for a in agents:
            z = tuple(float(x) for x in a.z())
            run.z[k, a.robot - 1], run.q[k, a.robot - 1] = z, a.q()
            zdot = tuple(float(x) for x in a.zdot)
            for link in out[a.robot]:
                fate = link.decide(a.t)
                if fate.dropped is not None:
                    run.dropped[(link.i, link.j)] += 1
                    continue
                run.delivered[(link.i, link.j)] += 1
                agents[link.i - 1].deliver(a.robot, Sample(a.t + fate.delay, a.t, z, zdot, k))
        if k < K:
            for a in agents:
                a.advance_links(a.t)
                c0 = time.process_time()
                ok = a.step()
                run.step_cpu_s.append(time.process_time() - c0)
                if not ok:
                    run.saturated_periods += 1
            if on_period is not None:
                on_period(k, agents)
    run.nfev = sum(a.nfev for a in agents)
    return run
