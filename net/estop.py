"""The fleet-wide emergency stop latch, and the fleet processes that hold it on Zenoh.

An ``estop`` on ``<prefix>/control/estop`` (:class:`nhfleet.net.wire.Estop`) is one put; the latch
must outlive it, so that a MAVLink bridge started (or restarted) after the put still keeps
its vehicle still. Every process that holds the latch, each bridge and the emulator (always
there while a fleet runs, with or without bridges), answers a query on that key with the
engaged ``estop`` while it holds one, and asks the others when it starts. The operator's
tool (``python -m nhfleet.bridge.estop``) asks too, and says whether anybody holds what it put.

:class:`EstopLatch` is the state (no I/O); :class:`EstopHolder` keeps one on a session;
:func:`ask_estop` is the query.
"""

from __future__ import annotations

import threading
import types
from collections.abc import Callable

import zenoh
from nhfleet.net.wire import Estop, Keys, parse

__all__ = ["EstopLatch", "EstopHolder", "ask_estop", "ESTOP_QUERY_S"]

#: How long a starting process waits for the latch holders' answers, s.
ESTOP_QUERY_S = 1.0


class EstopLatch:
    """The fleet-wide emergency stop: engaged by a message, released only by a clear."""

    def __init__(self) -> None:
        self.engaged = False
        self.reason = ""
        self.engagements = 0

    def engage(self, reason: str) -> bool:
        """Engage; True if it was not engaged already."""
        first = not self.engaged
        if first:
            self.engagements += 1
            self.reason = reason or "emergency stop"
        self.engaged = True
        return first

    def clear(self) -> bool:
        """Release; True if it was engaged."""
        was = self.engaged
        self.engaged, self.reason = False, ""
        return was

    def apply(self, msg: Estop) -> bool:
        """Engage or clear as ``msg`` says; True if the latch changed."""
        if msg.engaged:
            return self.engage(str(msg.reason or "emergency stop"))
        return self.clear()

    def answer(self, query: zenoh.Query, key: str) -> None:
        """Reply to ``query`` with the engaged ``estop`` (no reply while released)."""
        if self.engaged:
            query.reply(key, Estop(engaged=True, reason=self.reason).to_wire())


def ask_estop(session: zenoh.Session, keys: Keys, timeout: float = ESTOP_QUERY_S
              ) -> list[Estop]:
    """The engaged ``estop`` of every process that holds one (an empty list: none does).

    Raises
    ------
    zenoh.ZError
        If the query cannot be sent.
    """
    found: list[Estop] = []
    # every holder answers on the same key: Zenoh's default consolidation would keep one
    for reply in session.get(keys.control_estop, timeout=timeout,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        msg = parse(reply.ok.payload.to_bytes(), ("estop",))
        if isinstance(msg, Estop) and msg.engaged:
            found.append(msg)
    return found


class EstopHolder:
    """Hold the fleet's latch on ``session`` (a context manager): hear ``control/estop``,
    answer queries for it, and take the one the fleet already holds on entry.

    For a process that only keeps the latch for others (the emulator); a bridge, which
    acts on it in its own loop, uses :class:`EstopLatch` with its own subscriber.

    Parameters
    ----------
    session : zenoh.Session
    keys : Keys
        The fleet's keys.
    on_change : callable, optional
        Called with the latch after each change (from a Zenoh thread: keep it short).
    """

    def __init__(self, session: zenoh.Session, keys: Keys,
                 on_change: Callable[[EstopLatch], None] | None = None) -> None:
        self.session, self.keys, self.on_change = session, keys, on_change
        self.latch = EstopLatch()
        #: payloads on the key that were not an ``estop``
        self.malformed = 0
        #: ``estop`` messages heard: an answer to the query on entry is older than any
        self._heard_count = 0
        self._lock = threading.Lock()
        self._declared: list[zenoh.Subscriber | zenoh.Queryable] = []

    def _heard(self, sample: zenoh.Sample) -> None:
        msg = parse(sample.payload.to_bytes(), ("estop",))
        with self._lock:
            if not isinstance(msg, Estop):
                self.malformed += 1
                return
            self._heard_count += 1
            changed = self.latch.apply(msg)
        if changed and self.on_change is not None:
            self.on_change(self.latch)

    def _answer(self, query: zenoh.Query) -> None:
        with self._lock:
            self.latch.answer(query, self.keys.control_estop)

    def __enter__(self) -> EstopHolder:
        key = self.keys.control_estop
        self._declared = [self.session.declare_subscriber(key, self._heard),
                          self.session.declare_queryable(key, self._answer)]
        with self._lock:
            before = self._heard_count
        try:
            held = ask_estop(self.session, self.keys)
        except zenoh.ZError:  # nobody to ask is no latch
            held = []
        changed = False
        with self._lock:
            # an estop or a clear heard while the query ran is newer than its answers
            if held and self._heard_count == before:
                changed = self.latch.apply(held[0])
        if changed and self.on_change is not None:
            self.on_change(self.latch)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: types.TracebackType | None) -> None:
        for d in self._declared:
            d.undeclare()
        self._declared = []
