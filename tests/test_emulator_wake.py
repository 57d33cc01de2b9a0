"""The lockstep emulator's wake-up gate (:meth:`nhfleet.net.emulator.Emulator._wakes`).

A grant needs a message from every robot still running, so the robots' states wait in the
emulator's queue until the last of them has come; any other key (a stop, a liveliness
token) wakes it at once. Starts no fleet: a real Zenoh session without a router.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.emulator import Emulator
from nhfleet.net.lifecycle import StopFlag
from nhfleet.net.session import Mail
from nhfleet.net.wire import encode
from runtime_helpers import CONFIGS, unique_prefix


@pytest.fixture
def emulator():
    sc = load_scenario(CONFIGS / "paper-case1-eq22.toml")
    rc = load_runtime(sc).with_overrides(prefix=unique_prefix("wake"), clock="lockstep")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        yield Emulator(sc, rc, session, StopFlag())


def _state(em: Emulator, robot: int, seq: int) -> Mail:
    z = [0.1 * robot, 0.2, 0.3, 0.4, 0.5]
    sample = dict(robot=robot, seq=seq, t=seq * em.h, z=z, q=[0.0, 0.0, 0.1, 0.3, -0.2],
                  zdot=[0.0] * 5, u=[0.0] * 3, nu=[0.0] * 3, margins=[0.5, 0.5],
                  margins_min=[0.5, 0.5], saturated=False, stale=[], chart=0, last=False,
                  tw=1.0)
    return Mail(em.keys.state(robot), encode("states", robot=robot, s=[sample]), 0.0)


def _first_grant(em: Emulator) -> None:
    """Every robot's sample 0, through the mailbox as Zenoh hands them over: a grant."""
    for i in range(1, em.n + 1):
        em.mail.put(_state(em, i, 0))
    for mail in em.mail.drain():
        em._handle(mail)
    em._update_grant()


def test_a_grant_asks_to_be_woken_by_the_last_state_it_waits_for(emulator) -> None:
    em = emulator
    _first_grant(em)
    assert em.grant == 0.0  # no lookahead in Case 1: a grant per period
    # the next grant waits for the 4 robots: the first 3 states do not wake, the 4th does
    assert [em._wakes(em.keys.state(i)) for i in range(1, em.n + 1)] == \
        [False, False, False, True]
    assert em._wakes(em.keys.control_stop)  # anything else wakes at once
    assert em._wakes(em.keys.state(1))  # past the count every state wakes (a repeat)


def test_a_waiting_emulator_sleeps_through_all_but_the_last_state(emulator) -> None:
    em = emulator
    _first_grant(em)
    # the ring the first states left (before a grant every state wakes) is spent first
    assert em.mail.get(timeout=0.01) is None
    got: list[Mail | None] = []
    done = threading.Event()

    def wait() -> None:
        got.append(em.mail.get(timeout=30.0))
        done.set()

    waiter = threading.Thread(target=wait)
    waiter.start()
    # until it waits on the bell (items queued before would be taken at once, as they are)
    deadline = time.monotonic() + 10.0
    while not em.mail._bell._cond._waiters and time.monotonic() < deadline:
        time.sleep(0.001)
    for i in range(1, em.n):
        em.mail.put(_state(em, i, 1))
    assert not done.wait(0.3), "woken before the grant could move"
    em.mail.put(_state(em, em.n, 1))
    assert done.wait(10.0), "not woken by the last state the grant waits for"
    waiter.join()
    # it takes the queue in order: robot 1's state first, then the rest, then a grant
    assert got[0] is not None and got[0].key == em.keys.state(1)
    em._handle(got[0])
    for more in em.mail.drain():
        em._handle(more)
    em._update_grant()
    assert em.grant == pytest.approx(em.h)
