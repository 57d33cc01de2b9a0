"""The emulator's link statistics: counts and delay distributions, the ``netstats`` payload.

:class:`LinkStats` is one link's record; :class:`LinkStatistics`, a mixin of
:class:`nhfleet.net.emulator.Emulator` (its state lives there), sums them into what the
emulator publishes on ``<prefix>/emulator/stats``.
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
import random
import time
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from nhfleet.net.session import put_options
from nhfleet.net.wire import NetStats

__all__ = ["Reservoir", "LinkStats", "LinkStatistics"]


class Reservoir:
    """A distribution's exact count, mean, min and max, and a bounded sample for percentiles.

    Up to ``CAP`` values are kept as they come; past that the kept values stay a uniform
    sample of everything seen (reservoir sampling, Li's "Algorithm L": the number of values
    to skip before the next replacement is drawn, so random numbers are drawn only on a
    replacement, ~``CAP log(count / CAP)`` in all, not one per value; a stream seeded per
    link, so a run's statistics are reproducible). A fleet running for hours keeps a
    fixed memory per link while short runs (the paper's cases) keep every value.
    """

    CAP = 4096

    def __init__(self, seed: int = 0) -> None:
        self.values = array("d")
        self.count = 0
        self.total = 0.0
        self.low = math.inf
        self.high = -math.inf
        self._rng = random.Random(seed)
        self._w = 1.0  # Algorithm L's running weight
        self._replace_at = 0  # the count at which the next value replaces a kept one
        #: past CAP, no replacement drawn: every value so far was the same (extend_same)
        self._lazy = False

    def _skip(self) -> None:
        """Draw the next replacement: W *= U^(1/CAP), skip floor(log U / log(1 - W))."""
        rnd = self._rng.random
        self._w *= math.exp(math.log(1.0 - rnd()) / self.CAP)  # 1 - U: never log(0)
        w = self._w
        gap = math.floor(math.log(1.0 - rnd()) / math.log1p(-w)) if w < 1.0 else 0
        self._replace_at = self.count + gap + 1

    def _wake(self) -> None:
        """After :meth:`extend_same` left the replacements undrawn: draw the next one from
        here. Algorithm L's weight after ``n`` values is distributed as the CAP-th
        smallest of ``n`` uniforms, Beta(CAP, n - CAP + 1); the kept values (all one
        value) do not depend on it, so drawing it now is drawing it then."""
        self._lazy = False
        self._w = self._rng.betavariate(self.CAP, self.count - self.CAP + 1)
        w = self._w
        gap = math.floor(math.log(1.0 - self._rng.random()) / math.log1p(-w)) \
            if w < 1.0 else 0
        self._replace_at = self.count + gap + 1

    def append(self, x: float) -> None:
        if self._lazy:
            self._wake()
        self.count += 1
        self.total += x
        # comparisons, not min()/max(): the same values, without two calls per delivery
        # (a lockstep round at N = 100 appends ~20,000 values)
        if x < self.low:
            self.low = x
        if x > self.high:
            self.high = x
        if len(self.values) < self.CAP:
            self.values.append(x)
            if len(self.values) == self.CAP:
                self._skip()
        elif self.count == self._replace_at:
            self.values[self._rng.randrange(self.CAP)] = x
            self._skip()

    def extend(self, xs: list[float]) -> None:
        """:meth:`append` each of ``xs`` in order, the same state after (the same kept
        values, moments and random draws), in a loop over the replacements only: a lockstep
        grant adds each link's deliveries at once."""
        n = len(xs)
        if n == 0:
            return
        if self._lazy:
            self._wake()
        # in order, as append adds them (sum() could round otherwise): a left fold in C
        self.total = functools.reduce(operator.add, xs, self.total)
        low, high = min(xs), max(xs)
        if low < self.low:
            self.low = low
        if high > self.high:
            self.high = high
        i = 0
        room = self.CAP - len(self.values)
        if room > 0:
            i = min(room, n)
            self.values.extend(xs[:i])
            self.count += i
            if len(self.values) < self.CAP:
                return
            if i == room:
                self._skip()
        base = self.count  # the count before xs[i]: xs[j] comes as count base + j - i + 1
        while (j := self._replace_at - base - 1 + i) < n:
            self.count = self._replace_at
            self.values[self._rng.randrange(self.CAP)] = xs[j]
            self._skip()
        self.count = base + n - i

    def extend_same(self, x: float, k: int) -> None:
        """:meth:`extend` of ``k`` copies of ``x`` (a lockstep link's on-time deliveries at
        their configured delay: 0.0 each): the same count, moments and kept values. While
        every value so far is ``x``, a kept value replaced is ``x`` by ``x``, so past CAP
        no replacement is drawn (a drawn one cost ~3 us, and a 100-robot fleet's 800 such
        samples draw ~CAP log 2 each as their count doubles past CAP); the next other value
        draws them from where the stream then is (:meth:`_wake`)."""
        if k <= 0:
            return
        if self.count and not self.low == x == self.high:
            self.extend([x] * k)
            return
        self.total = functools.reduce(operator.add, itertools.repeat(x, k), self.total)
        self.low = self.high = x
        room = self.CAP - len(self.values)
        if room > 0:
            self.values.extend(itertools.repeat(x, min(room, k)))
        self.count += k
        if len(self.values) == self.CAP:
            self._lazy = True

    def __len__(self) -> int:
        return self.count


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
    delay_minus_configured: Reservoir = field(default_factory=lambda: Reservoir(1))
    lateness: Reservoir = field(default_factory=lambda: Reservoir(2))

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_burst + self.dropped_outage


def _dist(*parts: Reservoir) -> dict[str, Any] | None:
    """count, mean, min, max (exact) and p50, p99, abs_p99 (from the kept samples)."""
    count = sum(p.count for p in parts)
    if not count:
        return None
    a = np.concatenate([np.asarray(p.values) for p in parts])
    return {"count": int(count), "mean": sum(p.total for p in parts) / count,
            "min": min(p.low for p in parts), "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)), "max": max(p.high for p in parts),
            "abs_p99": float(np.percentile(np.abs(a), 99))}


class LinkStatistics:
    """The emulator's statistics over its links, and their ``netstats`` message."""

    # ---------------------------------------------------------------- statistics
    def stats(self, final: bool) -> dict[str, Any]:
        links = []
        tot = LinkStats()
        all_err: list[Reservoir] = []
        all_late: list[Reservoir] = []
        # listed by sender, then receiver, as schema v1 always did
        for (i, j), link in sorted(self.links.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            s = self.link_stats[(i, j)]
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
                all_err.append(s.delay_minus_configured)
                all_late.append(s.lateness)
        return {
            "final": final, "clock": self.rc.clock, "t": max(self.latest_t.values()),
            "wall_s": time.time() - self.started_wall, "lookahead_s": self.lookahead,
            "totals": {"sent": tot.sent, "delivered": tot.delivered, "dropped": tot.dropped,
                       "dropped_loss": tot.dropped_loss, "dropped_burst": tot.dropped_burst,
                       "dropped_outage": tot.dropped_outage, "history": tot.history,
                       "undelivered_at_end": tot.undelivered_at_end,
                       "messages_in": self.messages_in},
            "delay_minus_configured_s": _dist(*all_err) if final else None,
            "lateness_s": _dist(*all_late) if final else None,
            "malformed": self.malformed.count, "malformed_examples": self.malformed.examples,
            "sequence_gaps": {str(k): v for k, v in self.sequence_gaps.items()},
            "links": links, "network": self.rc.network.to_json(), "note": self.status_note,
            "scheduling": self.scheduling,
            "faults": self.faults.to_json(),
            "lost_robots": [self.lost[j] for j in sorted(self.lost)],
            "restarts": self.rejoins,
            "emulator_resumed": self.resume,
            # lockstep: the last grant put again after the router's return (_ask_again)
            "grants_again": self.grants_again,
        }

    def _publish_stats(self, final: bool) -> None:
        self._flush_record()  # lockstep: the samples first, then the statistics of them
        stats = self.stats(final)
        msg = NetStats(final=final, totals=stats.pop("totals"), links=stats.pop("links"),
                       extra={k: v for k, v in stats.items() if k != "final"})
        self.session.put(self.keys.emulator_stats, msg.to_wire(), **put_options())
