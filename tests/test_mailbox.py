"""``nhfleet.net.session.Mailbox``: what wakes its owner, and that nothing queued is ever lost."""

from __future__ import annotations

import threading
import time

from nhfleet.net.session import Mail, Mailbox


def _mail(key: str) -> Mail:
    return Mail(key, b"x", time.time())


def test_a_plain_mailbox_wakes_on_every_item() -> None:
    box = Mailbox()
    threading.Timer(0.05, box.put, args=(_mail("a/inbox/1"),)).start()
    t0 = time.perf_counter()
    assert box.get(timeout=2.0).key == "a/inbox/1"
    assert time.perf_counter() - t0 < 1.5


def test_items_it_refuses_wait_quietly_for_one_it_accepts() -> None:
    box = Mailbox(wakes=lambda key: "/inbox/" not in key)
    # queued before the owner looks: returned at once, waking or not
    box.put(_mail("a/inbox/1"))
    assert box.get(timeout=2.0).key == "a/inbox/1"
    # arriving while the owner waits: a delivery does not end the wait ...
    threading.Timer(0.05, box.put, args=(_mail("a/inbox/2"),)).start()
    t0 = time.perf_counter()
    assert box.get(timeout=0.4).key == "a/inbox/2"  # found when the wait times out
    assert time.perf_counter() - t0 >= 0.35
    # ... a clock message does, and whatever came before it is still there, in order
    def later() -> None:
        box.put(_mail("a/inbox/3"))
        box.put(_mail("a/clock"))

    threading.Timer(0.05, later).start()
    t0 = time.perf_counter()
    got = [box.get(timeout=2.0).key]
    assert time.perf_counter() - t0 < 1.5
    got += [m.key for m in box.drain()]
    assert got == ["a/inbox/3", "a/clock"]
    assert box.get(timeout=0) is None and box.backlog() == 0


def test_a_liveliness_event_always_wakes() -> None:
    box = Mailbox(wakes=lambda key: False)
    threading.Timer(0.05, box.put, args=(Mail("a/alive", b"", time.time(), -1),)).start()
    t0 = time.perf_counter()
    assert box.get(timeout=2.0).alive == -1
    assert time.perf_counter() - t0 < 1.5


def test_pulled_samples_wait_for_the_owner_and_none_is_lost() -> None:
    """``subscribe(..., pull=True)``: no callback, the samples wait in Zenoh's channel; they
    never wake a waiting get, come first in drain, count in the backlog, and all arrive."""
    import zenoh
    from nhfleet.net.session import zenoh_config
    from runtime_helpers import free_port

    port = free_port()
    with zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{port}"])) as router, \
            zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"])) as client:
        box = Mailbox()
        with box.subscribe(client, "t/pulled/*", pull=True), \
                box.subscribe(client, "t/woken"):
            time.sleep(0.3)  # the declarations reach the router
            for k in range(500):
                router.put(f"t/pulled/{k % 4}", str(k).encode())
            time.sleep(0.3)
            t0 = time.perf_counter()
            first = box.get(timeout=2.0)  # pulled samples are there: returned at once
            assert first is not None and first.key == "t/pulled/0"
            assert time.perf_counter() - t0 < 0.2
            assert box.backlog() == 499
            # a pulled sample arriving while the owner waits does not end the wait
            threading.Timer(0.05, router.put, args=("t/pulled/9", b"late")).start()
            rest = [m.payload for m in box.drain()]
            assert rest == [str(k).encode() for k in range(1, 500)]
            t0 = time.perf_counter()
            assert box.get(timeout=0.5) is not None  # found when the wait times out
            assert time.perf_counter() - t0 >= 0.45
            # a called-back key still wakes it at once
            threading.Timer(0.05, router.put, args=("t/woken", b"now")).start()
            t0 = time.perf_counter()
            got = box.get(timeout=2.0)
            assert got is not None and got.key == "t/woken"
            assert time.perf_counter() - t0 < 1.0
            # samples pulled before a called-back item come before it, in get and in drain
            for k in range(3):
                router.put(f"t/pulled/{k}", b"before")
            router.put("t/woken", b"after")
            time.sleep(0.3)
            order = [m.payload for m in box.drain()]
            assert order == [b"before"] * 3 + [b"after"], order
            threading.Timer(0.05, lambda: [router.put("t/pulled/0", b"first"),
                                           router.put("t/woken", b"second")]).start()
            got = [box.get(timeout=2.0), box.get(timeout=0.5)]
            assert [m.payload for m in got if m is not None] == [b"first", b"second"], got
        router.put("t/pulled/1", b"after")  # undeclared: nothing, and no error
        time.sleep(0.1)
        assert list(box.drain()) == []


def test_a_stop_wakes_a_waiting_get_and_leaves_no_trace() -> None:
    """``StopFlag.on_set(box.wake)``: a stop ends a long wait for mail at once (the
    lockstep agent's wait for its grant is long because of it); the wake is never an
    item: not returned by get or drain, whatever else is queued, waking or not."""
    from nhfleet.net.lifecycle import StopFlag

    for box in (Mailbox(), Mailbox(wakes=lambda key: False)):
        stop = StopFlag(install_signals=False, watch_parent=False)
        stop.on_set(box.wake)
        threading.Timer(0.05, stop.set, args=("test",)).start()
        t0 = time.perf_counter()
        assert box.get(timeout=5.0) is None
        assert time.perf_counter() - t0 < 2.0 and stop.reason == "test"
        box.put(_mail("a/inbox/1"))
        box.wake()
        box.put(_mail("a/inbox/2"))
        assert [m.key for m in box.drain()] == ["a/inbox/1", "a/inbox/2"]
        assert box.get(timeout=0) is None and box.backlog() == 0
    # registered after the stop: called at once
    woken = []
    stop.on_set(lambda: woken.append(1))
    assert woken == [1]
