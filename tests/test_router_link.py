"""RouterLink: a client session's router, and a router lost between two looks.

Real Zenoh sessions in this process: a router, and a client of it (the fleet's reconnecting
client configuration). The router is closed and another opened on the same endpoint, as
``nhfleet run --restart`` does; the client reconnects by itself.
"""

from __future__ import annotations

import time

import zenoh
from nhfleet.net.router_link import RouterLink
from nhfleet.net.session import open_session, zenoh_config
from runtime_helpers import free_port


def _router(port: int) -> zenoh.Session:
    return zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{port}"]))


def _until(predicate, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "the client did not reconnect"
        time.sleep(0.02)


def _restarted(port: int, client: zenoh.Session, first: zenoh.Session) -> zenoh.Session:
    """Close ``first`` and open a router again on ``port``; return once ``client`` has it
    (looked at bare, not through a RouterLink)."""
    old = {str(z) for z in client.info.routers_zid()}
    first.close()
    second = _router(port)
    _until(lambda: {str(z) for z in client.info.routers_zid()} - old != set())
    return second


def test_a_router_started_again_between_two_looks_is_a_loss() -> None:
    """The outage no look saw (the race that took a router's return for restarts): the new
    router's id tells."""
    port = free_port()
    first = _router(port)
    with open_session([f"tcp/127.0.0.1:{port}"]) as client:
        link = RouterLink(client)
        assert link.look() and link.losses == 0
        assert link.look() and link.losses == 0  # the same router: nothing lost
        second = _restarted(port, client, first)
        try:
            assert link.look() and link.losses == 1
            assert link.look() and link.losses == 1
        finally:
            second.close()


def test_an_outage_seen_is_one_loss() -> None:
    """Looked at while the router is away (none) and once it is back: one loss, not two."""
    port = free_port()
    first = _router(port)
    with open_session([f"tcp/127.0.0.1:{port}"]) as client:
        link = RouterLink(client)
        assert link.look()
        first.close()
        _until(lambda: not link.look())
        assert link.losses == 1
        second = _router(port)
        try:
            _until(link.look)
            assert link.losses == 1
        finally:
            second.close()

