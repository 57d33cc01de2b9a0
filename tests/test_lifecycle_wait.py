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
