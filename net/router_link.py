"""Whether a client session has its router, and whether it lost one since it last looked.

A client's link goes with its router: when the router dies (``nhfleet run --restart``
starts it again on the same endpoint) every liveliness token the session saw vanishes, and
comes back once the session has reconnected. A process that looks only at *whether* it has
a router misses an outage shorter than the time between its looks (a loop busy with a batch
of messages, a loaded machine); the router's Zenoh id does not miss it: a router started
again has a new one (unless its configuration file fixes ``id``).
"""

from __future__ import annotations

import zenoh

__all__ = ["RouterLink"]


class RouterLink:
    """The routers a client session has, looked at now and then.

    Parameters
    ----------
    session : zenoh.Session
        A client session (a router or a peer has no router of its own to lose).

    Attributes
    ----------
    losses : int
        How many times a router this session had was gone at a look (none, or another in
        its place): compare it before and after an event to tell a router's outage from a
        process's death.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.zids: frozenset[str] = frozenset()
        self.losses = 0

    def look(self) -> bool:
        """Whether the session has a router now; counts in :attr:`losses` one it lost."""
        try:
            zids = frozenset(str(z) for z in self.session.info.routers_zid())
        except Exception:  # a closing session: as good as unlinked
            zids = frozenset()
        if self.zids and not self.zids <= zids:
            self.losses += 1
        self.zids = zids
        return bool(zids)
