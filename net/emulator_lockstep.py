"""The emulator's lockstep clock: grants and the bundles that carry them.

A mixin of :class:`nhfleet.net.emulator.Emulator` (its state lives there): with ``D`` the
lookahead, every delivery with ``td <= t_min + D`` is known, so each robot's bundle carries
the grant and those deliveries (see :mod:`nhfleet.net.emulator` and
:class:`nhfleet.net.lockstep.GrantLedger`).
"""

from __future__ import annotations

import itertools
import math
import operator
import time

from nhfleet.net.lockstep import TIME_EPS

__all__ = ["LockstepRounds", "AGAIN_FIRST_S", "AGAIN_EVERY_S"]

#: Lockstep, after a robot's token came back (the router's return, or a restart): the first
#: put-again of the last grant, then every :data:`AGAIN_EVERY_S` while the clock has not
#: moved, wall s (a robot's subscriptions are declared again a moment after its liveliness
#: token, which is what the emulator sees).
AGAIN_FIRST_S = 0.1
AGAIN_EVERY_S = 0.5

_SENDER, _ERR = operator.itemgetter(2), operator.itemgetter(3)  # of a pending delivery


class LockstepRounds:
    """The lockstep clock of the emulator: grants, one bundle per robot per grant."""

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
            if i in self.lost:
                continue
            due = self._due_round(i, grant)
            self._count_delivered(i, due)
            self._bundle(i, grant, True, [p[4] for p in due])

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
        # the deliveries usable only after the end (td > duration): put as lockstep always
        # put every delivery the network did not drop (the agents are done with them)
        for i in range(1, self.n + 1):
            rest = self._due_round(i, math.inf)
            self._count_delivered(i, rest)
            if rest and i not in self.lost:
                self._bundle(i, self.sc.duration, False, [p[4] for p in rest])
