"""net.lifecycle.wait_until with a sender's presence: no timeout while it is there
(asked each time the timeout runs out)."""

from __future__ import annotations

import time

import pytest
from nhfleet.net.lifecycle import StopFlag, wait_until


def test_a_wait_does_not_time_out_while_its_sender_is_there() -> None:
    t0 = time.time()
    present = {"alive": True}

    def pump(dt: float) -> None:
        time.sleep(min(dt, 0.01))
        if time.time() - t0 > 0.3:  # the sender goes after 0.3 s
            present["alive"] = False

    with pytest.raises(TimeoutError, match="its sender gone"):
        wait_until(lambda: False, 0.1, "x", StopFlag(), pump, alive=lambda: present["alive"])
    # the wait went on while the sender was there (asked each time the timeout ran out)
    assert time.time() - t0 >= 0.3


def test_without_a_presence_the_timeout_counts_from_the_start() -> None:
    t0 = time.time()
    with pytest.raises(TimeoutError):
        wait_until(lambda: False, 0.1, "x", StopFlag(), lambda dt: time.sleep(min(dt, 0.01)))
    assert time.time() - t0 < 5.0
    done = iter([False, False, True])
    wait_until(lambda: next(done), 10.0, "x", StopFlag(), lambda dt: None,
               alive=lambda: True)


def test_only_an_answered_liveliness_query_says_a_token_is_gone() -> None:
    """token_alive: a live router's answer without the token is "gone"; a query that runs
    out of time unanswered (a router too busy to answer: every robot of a live 1,000-robot
    fleet once gave up on its emulator so) is no evidence, and counts as "there"."""
    import zenoh
    from nhfleet.net.lifecycle import token_alive
    from nhfleet.net.session import zenoh_config
    from runtime_helpers import free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])) as _router, \
            zenoh.open(zenoh_config("client", [endpoint])) as client, \
            client.liveliness().declare_token("lw/emulator/alive"):
        time.sleep(0.3)
        assert token_alive(client, "lw/emulator/alive")
        # answered (the router's final reply came in time), without it: not there
        assert not token_alive(client, "lw/nobody/alive")

    class Unanswered:
        """A session whose liveliness query runs out its whole timeout with no reply."""

        def liveliness(self):
            return self

        def get(self, key: str, timeout: float):
            time.sleep(timeout)
            return []

    assert token_alive(Unanswered(), "lw/emulator/alive", timeout=0.2)  # type: ignore[arg-type]
