"""What a robot holds of its neighbours between messages: samples, the hold, the links.

A neighbour's sample (:class:`Sample`) becomes usable at its delivery time ``td``; between
samples the law uses the value the hold reconstructs (:func:`held_value`: zero-order or
first-order hold, Section 3's sampled-data setting of the delayed laws (27) and (31)).
:class:`NeighbourLink` keeps one in-neighbour's pending and current samples. Pure data and
arithmetic, no I/O; :class:`nhfleet.agents.sampled.SampledAgent` holds one link per
in-neighbour.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["HOLDS", "TIME_EPS", "DELIVERY_ROW", "Sample", "held_value", "NeighbourLink"]

Array = NDArray[np.float64]

#: The holds an agent can apply between messages.
HOLDS: tuple[str, str] = ("zoh", "foh")

#: Tolerance on sim-time comparisons (delivery time <= t), s.
TIME_EPS = 1e-9

#: A delivery as a row of floats (a block of them: a lockstep grant's, read without an
#: object per delivery, :func:`nhfleet.net.wire.bundle_rows`): the index of its sender's
#: link, ``td``, ``t``, ``seq``, ``z`` (5), ``zdot`` (5).
DELIVERY_ROW = 14


@dataclass(frozen=True, order=True)
class Sample:
    """One neighbour sample as delivered by the network.

    Attributes
    ----------
    td : float
        Simulated time at which it was delivered (usable from then on), s.
    t : float
        Simulated time it was taken at by the sender, s.
    z : tuple of float
        The sender's chained-form state at ``t``.
    zdot : tuple of float
        Its time derivative (zero for a history sample).
    seq : int
        The sender's sequence number (-1 for the history sample).
    """

    td: float
    t: float
    z: tuple[float, ...] = field(compare=False)
    zdot: tuple[float, ...] = field(compare=False)
    seq: int = field(default=0, compare=False)


def held_value(sample: Sample, t: float, hold: str, horizon: float = math.inf) -> Array:
    """A neighbour's value as the hold reconstructs it at ``t`` from one sample.

    ``"zoh"``: the sample's ``z``; ``"foh"``: ``z + zdot min(t - td, horizon)``, the
    first-order extrapolation from the delivery time ``td`` over at most ``horizon`` s,
    then held at the value reached there. The one definition of the hold (the compiled
    step, ``agents/_cstep.c``, evaluates the same expression).
    """
    z = np.asarray(sample.z, dtype=float)
    if hold == "foh":
        return z + np.asarray(sample.zdot, dtype=float) * min(t - sample.td, horizon)
    return z


class NeighbourLink:
    """What robot ``i`` knows of one in-neighbour ``j``: pending and current samples."""

    def __init__(self, sender: int, weight: float) -> None:
        self.sender = sender
        self.weight = float(weight)
        #: the samples not yet usable, a heap of rows ``(td, t, n, seq, z, zdot)``: tuples
        #: compare in C where the dataclass's ``__lt__`` was a Python call per comparison
        #: (~6 % of a lockstep agent's CPU); ``n`` (the count received) breaks ties, so
        #: nothing after it is ever compared. A row, not a :class:`Sample`: a lockstep
        #: round's ~100 deliveries go into the compiled round as they are (a Sample made
        #: of each cost ~0.5 us, a fifth of the round's Python), and only the sample a
        #: link ends on becomes one (:meth:`sample_of`)
        self.pending: list[tuple[float, float, int, int, tuple[float, ...],
                                 tuple[float, ...]]] = []
        self.current: Sample | None = None
        self.received = 0

    def add(self, sample: Sample) -> None:
        """Queue a delivered sample; it becomes usable once the clock reaches ``td``."""
        self.add_fields(sample.td, sample.t, sample.seq, sample.z, sample.zdot)

    def add_fields(self, td: float, t: float, seq: int, z: tuple[float, ...],
                   zdot: tuple[float, ...]) -> None:
        """:meth:`add` of ``Sample(td, t, z, zdot, seq)``, without making the sample."""
        heapq.heappush(self.pending, (td, t, self.received, seq, z, zdot))
        self.received += 1

    @staticmethod
    def sample_of(row: tuple[float, float, int, int, tuple[float, ...], tuple[float, ...]]
                  ) -> Sample:
        """The :class:`Sample` of a row of :attr:`pending`."""
        return Sample(row[0], row[1], row[4], row[5], row[3])

    def advance(self, t: float | None) -> None:
        """Make every sample delivered by ``t`` usable (all of them if ``t`` is None);
        the current one is the newest by sample time (which of two of the same ``td`` and
        ``t`` comes first changes nothing: the rule below picks the same one)."""
        while self.pending and (t is None or self.pending[0][0] <= t + TIME_EPS):
            s = self.sample_of(heapq.heappop(self.pending))
            if self.current is None or s.t > self.current.t or (
                s.t == self.current.t and self.current.seq < 0 <= s.seq
            ):
                self.current = s

    def value(self, t: float, hold: str, horizon: float = math.inf) -> Array:
        """The neighbour's value the law uses at ``t``.

        ``"foh"`` extrapolates over at most ``horizon`` s past the delivery time, then
        holds the value reached there.
        """
        c = self.current
        if c is None:
            raise RuntimeError(f"no sample of robot {self.sender} has been delivered yet")
        return held_value(c, t, hold, horizon)

    def stale(self, t: float, horizon: float) -> bool:
        """The current sample is older than ``horizon`` at ``t`` (none at all: stale).

        The constant history (``seq < 0``) is never stale: it is the exact value
        ``z_j(s) = z_j(0)`` for every ``s <= 0``, used until the first real sample is due.
        """
        c = self.current
        return c is None or (c.seq >= 0 and t - c.td > horizon + TIME_EPS)
