"""The emulator's realtime clock: each period's bundles on the wall-clock schedule.

A mixin of :class:`nhfleet.net.emulator.Emulator` (its state lives there): the bundle of
period ``k`` goes out :data:`~nhfleet.net.wire.BUNDLE_MARGIN_S` before the wall time
``t0_wall + t_k / time_scale`` with every delivery whose ``td <= t_k``, and how late each
delivery went out against that schedule is recorded.
"""

from __future__ import annotations

import math
import time

from nhfleet.net.wire import BUNDLE_MARGIN_S

__all__ = ["RealtimeDelivery"]

#: Realtime: no incoming sample is handled when a bundle is due within this, s.
_EARLY_S = 0.001
#: Realtime: the loop sleeps in steps of at most this close to a due time, s.
_POLL_S = 0.0002


class RealtimeDelivery:
    """The realtime clock of the emulator: a tick's bundles first, samples between ticks."""

    # ---------------------------------------------------------------- realtime bundles
    def _tick_wall(self, k: int) -> float:
        """Wall time at which the bundles of period ``k`` are due."""
        return self.t0_wall + k * self.h / self.rc.time_scale - BUNDLE_MARGIN_S

    def _send_tick(self, k: int) -> None:
        """Every robot's bundle of period ``k``: the deliveries usable by ``t_k``."""
        t_k = k * self.h
        scale = self.rc.time_scale
        for i in range(1, self.n + 1):
            if i in self.lost:
                continue
            due = self._due(i, t_k)
            items = [p[4] for p in due]
            self._bundle(i, t_k, True, items)
            now = time.time()
            for td, _tie, j, err, item in due:
                # late: against the bundle it belonged in (the first period start >= td)
                m = math.ceil(td / self.h - 1e-9)
                late = max(0.0, (now - self._tick_wall(m)) * scale)
                st = self.link_stats[(i, j)]
                st.delivered += 1
                st.lateness.append(late)
                st.delay_minus_configured.append(err + late)
                self.last_put[(i, j)] = item

    def _realtime_loop(self) -> None:
        """One thread: a tick's bundles first, incoming samples between ticks.

        An incoming sample is handled only when no tick is due within ``_EARLY_S``;
        handling one takes ~0.1 ms, so a tick waits for at most that.
        """
        interval = self.rc.network.stats_interval_s
        next_stats = time.time() + interval
        while not self._done() and not self.stop.is_set():
            if self.gone:
                self._declare_lost()
            next_due = math.inf
            if self.resume and self.t0_wall == 0.0:
                pass  # resumed: no schedule until the first sample tells it
            elif self.next_tick < self.K:
                if self.resume and self.next_tick == 0:  # resumed: from the present on
                    self.next_tick = min(self.K, max(0, math.ceil(
                        (time.time() - self.t0_wall) * self.rc.time_scale / self.h)))
                next_due = self._tick_wall(self.next_tick)
                left = next_due - time.time()
                if left <= _POLL_S:
                    while left > 0:  # close in on the due time with short sleeps
                        time.sleep(left)
                        left = next_due - time.time()
                    self._send_tick(self.next_tick)
                    self.next_tick += 1
                    continue
            now = time.time()
            # statistics go out in an idle moment if there is one, but at the latest a
            # quarter interval late: under load there may be none, and they must not go stale
            if now >= next_stats and (next_due - now > 10 * _EARLY_S
                                      or now >= next_stats + 0.25 * interval):
                self._publish_stats(final=False)
                next_stats = now + interval
                continue  # ticks first again
            wait = min(next_due - time.time() - _EARLY_S, 0.05)
            if wait <= 0:  # a tick is due within _EARLY_S: incoming samples wait
                time.sleep(max(0.0, min(next_due - time.time() - _POLL_S, _EARLY_S)))
                continue
            item = self.mail.get(timeout=wait)
            if item is not None:
                self._handle(item)
        # deliveries still pending come after every robot's last sample: count them
        self._count_undelivered()

    def _count_undelivered(self) -> None:
        for i, heap in self.pending.items():
            for _td, _tie, j, _err, _item in heap:
                self.link_stats[(i, j)].undelivered_at_end += 1
            heap.clear()
