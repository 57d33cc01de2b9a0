"""CPU scheduling of a realtime fleet: the emulator first, the agents and recorder last.

On a loaded machine the emulated delays are only as exact as the emulator's wake-up
latency; these calls order the processes so that deliveries go out on time.
"""

from __future__ import annotations

import gc
import os
import sys

__all__ = ["yield_cpu", "yield_cpu_recoverably", "can_leave_idle", "catch_up_cpu", "claim_cpu",
           "SHORT_SLICE_NS", "GC_YOUNG_THRESHOLD", "settle_gc"]

#: Allocations between two young collections of a process that calls :func:`settle_gc`
#: (Python's default is 700).
GC_YOUNG_THRESHOLD = 50_000


def settle_gc(young_threshold: int | None = GC_YOUNG_THRESHOLD) -> None:
    """Collect once, freeze what survives, and collect the young generation seldom.

    A process that carries a fleet's messages (the emulator, the recorder) allocates a
    few dicts and lists per sample and keeps many alive (pending deliveries, statistics):
    with the default thresholds the collector ran every 700 allocations and walked them,
    17.6 % of the lockstep emulator's busy samples at N = 100 (``py-spy record
    --native``). When the collector runs changes no result (those objects hold almost no
    reference cycles; the few there are live a little longer), and the frozen start-up
    objects (modules, the scenario, the links) are never walked again. Lockstep only: a
    young collection of 50,000 objects is a pause a realtime delivery would feel.

    ``young_threshold = None`` (realtime): the thresholds stay, only the start-up is
    frozen. Unfrozen, the first full collection of a realtime emulator walked every
    module's objects in one 22-25 ms pause about 2 s into the run, and every robot's
    bundle of that period went out that late (N = 32 at 50 Hz: all 32 samples of the
    period a period late, in each of four runs).
    """
    gc.collect()
    gc.freeze()
    if young_threshold is not None:
        _g0, g1, g2 = gc.get_threshold()
        gc.set_threshold(young_threshold, g1, g2)


def yield_cpu() -> None:
    """Realtime: let the router and the network emulator preempt this process at once.

    Their wake-ups set the emulated delays; under the kernel's fair scheduler a task that
    wakes while agents integrate can wait a whole time slice (~3 ms on this machine), far
    above the delay accuracy the emulator promises. ``SCHED_IDLE`` (no privilege needed)
    makes every normal task preempt it on wake-up; it still gets all the idle CPU,
    which is most of it. Falls back to a higher niceness where ``SCHED_IDLE`` is missing.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        try:
            os.nice(5)
        except OSError:
            pass


def can_leave_idle() -> bool:
    """Whether this process could come back from ``SCHED_IDLE`` to a normal share.

    Linux lets an unprivileged task leave ``SCHED_IDLE`` only if ``RLIMIT_NICE`` would let
    it lower its nice value to the current one (the default limit, 0, does not).
    """
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
        nice = os.getpriority(os.PRIO_PROCESS, 0)
    except (ImportError, AttributeError, OSError, ValueError):
        return False
    return os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= 20 - nice


def yield_cpu_recoverably() -> str:
    """:func:`yield_cpu` for a process that must be able to take a share again
    (:func:`catch_up_cpu`); where it could not come back, nice 19 instead. Returns which."""
    if can_leave_idle():
        yield_cpu()
        return "SCHED_IDLE"
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 19)
    except OSError:
        pass
    return "nice 19"


def catch_up_cpu(behind: bool) -> None:
    """A process that yields (:func:`yield_cpu_recoverably`) but must not fall behind.

    ``SCHED_IDLE`` gets only what every normal task leaves: on an overloaded machine
    that can be nothing for minutes, and a recorder's unread samples then pile up in
    memory (and its journal stops committing). ``behind``: take a normal share
    (``SCHED_OTHER``, nice 0 where allowed, else 19: the agents, on ``SCHED_IDLE``, then
    wait for it); otherwise yield again. Without the privilege to leave ``SCHED_IDLE``
    this changes nothing, and the process runs at nice 19 throughout.
    """
    try:  # every thread: Zenoh's, which fill the mailbox, as much as the main one
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            if behind:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                try:
                    os.setpriority(os.PRIO_PROCESS, tid, 0)
                except OSError:
                    os.setpriority(os.PRIO_PROCESS, tid, 19)
            else:
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError):
            pass


def claim_cpu() -> str:
    """Realtime emulator: ask for the CPU first where the OS allows it; return what it got.

    Tries ``SCHED_FIFO`` at the lowest real-time priority (the emulator sleeps between
    deliveries, so it never holds a CPU long; the kernel's real-time throttling bounds it
    anyway), then a lower niceness, then (unprivileged) a short EEVDF time slice, else stays
    as it is. Without privileges the delays are then only as exact as the machine's wake-up
    latency under load.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        return "SCHED_FIFO"
    except (AttributeError, OSError):
        pass
    try:
        os.nice(-5)
        return "nice -5"
    except OSError:
        pass
    return "short slice" if _request_short_slice() else "normal"


#: Time slice a realtime emulator asks the fair scheduler for, ns (EEVDF, Linux >= 6.12).
SHORT_SLICE_NS = 100_000


def _request_short_slice() -> bool:
    """Ask the EEVDF scheduler for a short slice (no privilege needed).

    A task with a short slice has an early virtual deadline and so preempts a running
    agent on wake-up instead of waiting out its slice. ``sched_setattr`` with
    ``sched_runtime`` set, policy ``SCHED_OTHER``; False where unsupported.
    """
    import ctypes
    import platform
    import struct

    numbers = {"x86_64": 314, "aarch64": 274}
    nr = numbers.get(platform.machine())
    if nr is None or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        # struct sched_attr (SCHED_ATTR_SIZE_VER0 = 48 bytes)
        attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQ", 48, 0, 0, 0, 0,
                                                       SHORT_SLICE_NS, 0, 0))
        ok = libc.syscall(nr, 0, attr, 0) == 0
        # and every other thread (Zenoh's, which take the GIL to run callbacks)
        for task in os.listdir("/proc/self/task"):
            libc.syscall(nr, int(task), attr, 0)
        return ok
    except (OSError, AttributeError, ValueError):
        return False


