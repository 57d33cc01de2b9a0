"""The agent's periods: each bundle opens periods, each is integrated, its sample put.

:class:`PeriodLoop` is a mixin of :class:`nhfleet.agents.process.Agent` (its state lives
there). Realtime: a bundle ``t = t_k`` opens period ``k`` and sample ``k + 1`` goes out as
one ``state`` at once (or on the agent's own clock when no bundle comes); lockstep: a
grant opens a round, whose samples go out in one ``states``.
"""

from __future__ import annotations

import time
from typing import Any

from nhfleet.agents.errors import StopRequested
from nhfleet.net.lifecycle import POLL_FIRST_S, POLL_MAX_S
from nhfleet.net.lockstep import TIME_EPS
from nhfleet.net.schema_typed import pack
from nhfleet.net.wire import BUNDLE_WAIT_PERIODS, States

__all__ = ["PeriodLoop"]


class PeriodLoop:
    """The agent's main loop over periods, after the start (or a restart)."""

    def _step(self) -> None:
        t0 = time.perf_counter()
        ok = self.core.step()
        self.compute_s += time.perf_counter() - t0
        self._saturated_last = not ok
        if not ok:
            self.singular_events += 1
            if self.singular_events == 1:
                self._status("running", detail=f"singular set reached, saturating: "
                             f"{self.core.last_error}")

    def _own_clock(self, t_k: float) -> bool:
        """Realtime: no bundle of ``t_k`` by :data:`BUNDLE_WAIT_PERIODS` periods after its
        wall time: integrate on the agent's own clock (the emulator is gone or far
        behind; the fleet runs on, each robot holding what it last heard)."""
        if self.rc.clock != "realtime" or self.go is None:
            return False
        late = time.time() - float(self.go.t0_wall) - t_k / self.rc.time_scale
        return late * self.rc.time_scale >= BUNDLE_WAIT_PERIODS * self.rc.period_s

    def _run_periods(self, again: bytes | None = None) -> None:
        """Sample ``k``, then on each bundle the periods it opens, until sample ``K``.

        Lockstep: the samples of one grant (a round) go out in one ``states``; realtime:
        each as a ``state`` as soon as its period is integrated (a bridge drives by them).
        ``again``: a restarted lockstep agent's last ``states``, put again first.
        """
        core = self.core
        lockstep = self.rc.clock == "lockstep"
        if again is not None:
            self.last_states = again
            self.state_pub.put(again)
        elif lockstep:
            self._put_states([self._sample_map(final=core.k == self.K)])
        else:
            self.state_pub.put(self._sample(final=core.k == self.K).to_wire())
        while core.k < self.K:
            if self.stop.is_set() or self.stopped_by is not None:
                raise StopRequested(self.stop.reason or str(self.stopped_by))
            t_k = core.t
            t0 = time.perf_counter()
            c0 = time.thread_time()  # this thread's CPU: a wait costs it nothing
            if not self.gate.open(t_k) and not self._own_clock(t_k):
                # the first pump of the wait below, without its set-up (a bundle comes
                # every period, and the loop's top has just looked at the stop). Lockstep:
                # as long as the slowest pump of that wait, since a stop wakes it (the
                # mailbox's wake): a round of 100 robots takes ~50-70 ms, and a shorter
                # first wait woke every robot once more a round for nothing (N = 100,
                # tau = 0.5 s: 7.8x -> 8.0-8.6x real time)
                self._pump(POLL_MAX_S if lockstep else POLL_FIRST_S)  # drains too
            else:
                for item in self.mail.drain():
                    self._handle(item)
            if not self.gate.open(t_k):
                # lockstep: however slow the fleet's slowest robot makes a round, the
                # bundle comes while the emulator is there (1,000 robots on two cores: a
                # round took over a minute, and robots gave up on a live fleet)
                self._wait(lambda t=t_k: self.gate.open(t) or self._own_clock(t),
                           self.rc.start_timeout_s, f"the bundle of t = {t_k:.4f} s",
                           alive=self._emulator_alive if lockstep else None)
                for item in self.mail.drain():
                    self._handle(item)
            self.wait_s += time.perf_counter() - t0
            self.cpu_phase_s["take"] += time.thread_time() - c0
            self._integrate_open()

    def _integrate_open(self) -> None:
        """Integrate every period the gate (or, realtime, the agent's own clock) opens;
        put the samples (lockstep: one ``states``)."""
        core = self.core
        lockstep = self.rc.clock == "lockstep"
        phase = self.cpu_phase_s
        c0 = time.thread_time()
        batch = self._integrate_round() if lockstep and not self.pending_drops else []
        while core.k < self.K:  # realtime; a drop to apply; a period the round left
            if not self.gate.open(core.t):
                if not self._own_clock(core.t):
                    break
                self.own_clock_periods += 1
            if not lockstep:
                if core.t < self.gate.t - TIME_EPS:
                    self.overruns += 1  # a period whose bundle came while it was busy
                if self.feedback is not None:
                    self._apply_feedback()
            if self.pending_drops:
                self._apply_drops(core.t)
            # causal: a sample usable only after t_k waits, pending, for its period
            core.advance_links(core.t)
            self._step()
            if lockstep:
                batch.append(self._sample_map(final=core.k == self.K))
            else:
                payload = self._sample(final=core.k == self.K).to_wire()
                c1 = time.thread_time()
                phase["integrate"] += c1 - c0
                self.state_pub.put(payload)
                c0 = time.thread_time()
                phase["put"] += c0 - c1
                # after the put: a status (and its memory reading, ~2 ms) waits for the
                # period's slack, never delays the sample; its CPU is in no phase (other)
                self._status_if_due()
                c0 = time.thread_time()
        c1 = time.thread_time()
        phase["integrate"] += c1 - c0
        if batch:
            self._put_states(batch)
            phase["put"] += time.thread_time() - c1
            self._status_if_due()

    def _integrate_round(self) -> list[dict[str, Any] | tuple[int, bytes]]:
        """Lockstep: the periods the grant opens in one compiled call
        (:meth:`SampledAgent.step_round_block`: the same floats as period by period,
        without ~40 us of Python per period); their samples, packed
        (:meth:`_round_samples`). What it leaves (a period that is not ok, none compiled)
        goes period by period."""
        core = self.core
        k, h = core.k, core.period
        if not self.gate.open((k + 1) * h):
            return []  # one period at most (no delay: every grant), without counting them
        n = self.gate.opens(k, h, self.K)
        if n < 2:  # one period: as cheap on its own (the compiled round's set-up costs more)
            return []
        t0 = time.perf_counter()
        got = core.step_round_block(n)
        self.compute_s += time.perf_counter() - t0
        if got is None:
            return []
        self._saturated_last = False
        return self._round_samples(got)

    def _put_states(self, batch: list[dict[str, Any] | tuple[int, bytes]]) -> None:
        """Put one round's ``states`` (checkpointed first under "wait"): ``batch`` its
        samples in order, each a map or ``(count, bytes)`` of maps packed already."""
        count, parts = 0, []
        for item in batch:
            if isinstance(item, tuple):
                count += item[0]
                parts.append(item[1])
            else:
                count += 1
                parts.append(pack(item))
        payload = States.spliced(self.robot, count, parts)
        if self.checkpoint is not None:
            self._save_checkpoint(payload)
        self.last_states = payload  # put again if the emulator asks (a grant again)
        self.state_pub.put(payload)
