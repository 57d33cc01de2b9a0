"""The emulator's lockstep clock: grants and the bundles that carry them.

A mixin of :class:`nhfleet.net.emulator.Emulator` (its state lives there): with ``D`` the
lookahead, every delivery with ``td <= t_min + D`` is known, so each robot's bundle carries
the grant and those deliveries (see :mod:`nhfleet.net.emulator` and
:class:`nhfleet.net.lockstep.GrantLedger`).
"""

from __future__ import annotations

import collections
import itertools
import math
import operator
import time
from typing import Any

from nhfleet.net.lockstep import TIME_EPS
from nhfleet.net.wire import ROUNDS_COMPILED, STATE_ROW, pack_deliveries, state_rows

__all__ = ["LockstepRounds", "AGAIN_FIRST_S", "AGAIN_EVERY_S"]

#: Lockstep, after a robot's token came back (the router's return, or a restart): the first
#: put-again of the last grant, then every :data:`AGAIN_EVERY_S` while the clock has not
#: moved, wall s (a robot's subscriptions are declared again a moment after its liveliness
#: token, which is what the emulator sees).
AGAIN_FIRST_S = 0.1
AGAIN_EVERY_S = 0.5

_SENDER, _ERR = operator.itemgetter(2), operator.itemgetter(3)  # of a pending delivery
#: Bytes of a row of :func:`nhfleet.net.wire.state_rows`.
_ROW_BYTES = 8 * STATE_ROW


class LockstepRounds:
    """The lockstep clock of the emulator: grants, one bundle per robot per grant."""

    # ---------------------------------------------------------------- rounds as blocks
    def _init_blocks(self) -> None:
        """Lockstep: the senders whose rounds travel as blocks of floats.

        A sender whose every out-link has a fixed fate (no loss, jitter or outage:
        :attr:`LinkModel.fixed`) sends each of its samples to each out-link after the
        link's ``tau``, whatever happens: its round (a ``states`` batch in the agent's
        layout, :func:`nhfleet.net.wire.state_rows`) is queued once per out-link as it
        came, and each grant packs the rows due from the queue in C
        (:func:`nhfleet.net.wire.pack_deliveries`), with no object per delivery: a
        100-robot round was ~2,600 heap entries, packed maps and statistics appends. The
        same deliveries at the same ``td`` (``t + tau``, the same additions) go in the same
        grants with the same statistics; within a bundle they follow the pending ones
        (nothing depends on that order: docs/wire.md). Anything else (another layout, a
        repeat or gap, a restarted emulator's first round of each robot) goes the general
        way.
        """
        #: per sender: its out-links as (tau, statistics, queue of [rows, next row, rows])
        self._block_routes: dict[int, list[tuple[float, Any, collections.deque]]] = {}
        #: per receiver: its in-links' queues as (sender, tau, statistics, queue)
        self._block_in: dict[int, list[tuple[int, float, Any, collections.deque]]] = {
            i: [] for i in range(1, self.n + 1)}
        if self.rc.clock != "lockstep" or not ROUNDS_COMPILED:
            return
        for j, links in self.out_links.items():
            if not links or not all(link.fixed for link in links):
                continue
            routes = []
            for link in links:
                queue: collections.deque = collections.deque()
                st = self.link_stats[(link.i, j)]
                routes.append((link.tau, st, queue))
                self._block_in[link.i].append((j, link.tau, st, queue))
            self._block_routes[j] = routes
        for ins in self._block_in.values():
            ins.sort(key=operator.itemgetter(0))

    def _on_rows(self, j: int, payload: bytes) -> bool:
        """Robot ``j``'s round as a block, queued on its out-links; False (nothing done) if
        it is not a canonical next round (the general way takes it and says why)."""
        if self.resume and j not in self._resumed_robots:
            return False
        rows = state_rows(payload, j)
        if rows is None:
            return False
        n = len(rows) // _ROW_BYTES
        f = memoryview(rows).cast("d")
        last = (n - 1) * STATE_ROW
        if int(f[0]) != self.last_seq[j] + 1:
            return False
        t, seq = f[last + 1], int(f[last])
        # what _handle_one and _on_state keep of each payload and sample
        self.recent[j - 1].append((t, payload))
        self.messages_in += 1
        self.last_seq[j], self.latest_t[j] = seq, t
        if seq >= self.K:
            self.finished.add(j)
        for _tau, st, queue in self._block_routes[j]:
            st.sent += n
            queue.append([rows, 0, n])
        self.ledger.sample(j, t)
        return True

    def _take_blocks(self, i: int, t: float) -> tuple[list[bytes], int]:
        """Receiver ``i``'s queued deliveries usable by ``t`` (``td <= t``), packed, and
        how many; counted into each link's statistics (on time, at their configured
        delay: the error and the lateness are 0)."""
        items: list[bytes] = []
        count = 0
        limit = t + TIME_EPS
        for j, tau, st, queue in self._block_in[i]:
            k = 0
            while queue:
                entry = queue[0]
                packed, c = pack_deliveries(entry[0], entry[1], j, tau, limit)
                if c:
                    items.append(packed)
                    k += c
                    entry[1] += c
                if entry[1] < entry[2]:
                    break  # the rest of this round is not due yet
                queue.popleft()
            if k:
                st.delivered += k
                st.delay_minus_configured.extend_same(0.0, k)
                st.lateness.extend_same(0.0, k)
                count += k
        return items, count

    def _grant_bundle(self, i: int, t: float, tick: bool) -> int:
        """Robot ``i``'s deliveries usable by ``t``, pending and queued, counted; put as
        one bundle unless ``i`` is lost (or, with ``tick`` false, there are none); how many
        there were."""
        due = self._due_round(i, t)
        self._count_delivered(i, due)
        items = [p[4] for p in due]
        count = len(items)
        if self._block_in[i]:
            more, k = self._take_blocks(i, t)
            items += more
            count += k
        if i not in self.lost and (tick or count):
            self._bundle(i, min(t, self.sc.duration), tick, items, count)
        return count

    @property
    def grant(self) -> float:
        """The last lockstep grant (``-inf`` before the first)."""
        return self.ledger.t

    # ---------------------------------------------------------------- lockstep grants
    def _update_grant(self) -> None:
        """A new grant: each robot's bundle of every delivery usable by then."""
        grant = self.ledger.advance()
        if grant is None:
            return
        # the next grant waits for a message from every robot still running: wake for
        # the last of them (earlier ones wait in the queue; see Emulator._wakes)
        running = sum(1 for j in self.ledger.latest if j not in self.finished)
        self._wake_at = self._taken + max(1, running)
        for i in range(1, self.n + 1):
            if i not in self.lost:
                self._grant_bundle(i, grant, True)

    def _count_delivered(self, i: int, due: list) -> None:
        """Receiver ``i``'s deliveries ``due`` into each link's statistics: per link at
        once, in their order (on time: lockstep has no lateness)."""
        # grouped by sender in C (a stable sort: each link's own order kept), not a dict
        # append per delivery (a 100-robot round: 79 us per receiver)
        for j, group in itertools.groupby(sorted(due, key=_SENDER), key=_SENDER):
            e = list(map(_ERR, group))
            st = self.link_stats[(i, j)]
            st.delivered += len(e)
            st.delay_minus_configured.extend(e)
            st.lateness.extend([0.0] * len(e))

    def _ask_again(self) -> None:
        """After a robot's token came back: put each running robot's last grant again,
        until the clock moves.

        Whether the router or the robot went, the same: a router's return can be seen as
        restarts (its outage shorter than a look), a restart can follow a router's death.

        What the router carried when it died is lost: a robot's bundle (it waits for it
        for good) or its round (the clock waits for it for good). Lockstep has at most one
        of each in flight per robot, so the last grant put again mends either: a robot
        that had it puts its round again (dropped here as a repeat), one that had not
        integrates it now. Put again every :data:`AGAIN_EVERY_S` while the clock has not
        moved: a robot's subscriptions come back a moment after its liveliness token.
        """
        assert self._again is not None
        grant, at = self._again
        if self.ledger.t > grant + TIME_EPS:
            self._again = None
            return
        now = time.time()
        if now < at:
            return
        for i, payload in self.last_grant.items():
            if i not in self.lost and i not in self.finished:
                self.inbox_pub[i].put(payload)
        self.grants_again += 1
        self._again = (grant, now + AGAIN_EVERY_S)

    def _lockstep_loop(self) -> None:
        next_stats = time.time() + self.rc.network.stats_interval_s
        while not self._done() and not self.stop.is_set():
            item = self.mail.get(timeout=0.05)
            if item is not None:
                self._handle(item)
                for more in self.mail.drain():
                    self._handle(more)
            if self.gone:
                self._declare_lost()
            self._update_grant()
            if self._again is not None:
                self._ask_again()
            self._flush_record(time.time())
            if time.time() >= next_stats:
                self._publish_stats(final=False)
                next_stats = time.time() + self.rc.network.stats_interval_s
        self._put_the_rest()

    def _put_the_rest(self) -> None:
        """The deliveries usable only after the end (``td > duration``): put, as lockstep
        always puts every delivery the network did not drop (the agents are done with
        them), and counted."""
        for i in range(1, self.n + 1):
            self._grant_bundle(i, math.inf, False)
