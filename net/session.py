"""Zenoh sessions, message queues and process life cycle shared by the runtime processes.

* :func:`zenoh_config` builds a session configuration with explicit endpoints; multicast
  scouting is off whenever an endpoint is given (a fleet never discovers strangers).
* :class:`MessageQueue` is the hand-off from Zenoh callbacks: the callback only appends
  ``(key, bytes, wall time)`` to a queue, never blocks, and the process's own thread
  decodes and acts (blocking or Zenoh calls inside a callback back-pressure the session).
* :func:`yield_cpu` lowers a realtime agent or recorder below the router and emulator;
  :func:`claim_cpu` raises the realtime emulator where the OS allows it.
* :class:`StopFlag` turns SIGINT/SIGTERM, a ``stop`` message and the death of the launching
  parent (``NHFLEET_PARENT_PID``) into one event a main loop polls. A main loop busy
  elsewhere (an agent inside one period's integration) does not poll it: after a signal or
  the parent's death, the process is ended with ``os._exit`` once ``exit_grace_s`` has
  passed without it stopping on its own.
* :func:`die_with_parent` (called by :func:`process_main`, so by every fleet process a
  launcher started) asks Linux to SIGKILL the process when its launcher dies
  (``PR_SET_PDEATHSIG``): no fleet process outlives its launcher, even one stuck in a
  computation.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import zenoh

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "PARENT_ENV",
    "zenoh_config",
    "MessageQueue",
    "StopFlag",
    "state_publisher_options",
    "put_options",
    "yield_cpu",
    "claim_cpu",
    "die_with_parent",
    "process_main",
    "DEFAULT_EXIT_GRACE_S",
]

#: Where the embedded router listens unless told otherwise.
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
#: Environment variable naming the launcher's pid; a child exits when that parent dies.
PARENT_ENV = "NHFLEET_PARENT_PID"
#: Wall seconds a process may take to stop on its own after SIGINT/SIGTERM or its parent's
#: death before :class:`StopFlag` ends it. Long enough for the recorder to write its files
#: (the launcher gives it 10 s before SIGKILL).
DEFAULT_EXIT_GRACE_S = 10.0


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
) -> zenoh.Config:
    """A Zenoh configuration.

    Parameters
    ----------
    mode : {"client", "peer", "router"}
        Session mode. Agents, emulator and recorder are clients of a router (peers would
        gossip into a full mesh and bypass it).
    connect, listen : sequence of str
        Endpoints such as ``tcp/127.0.0.1:7447``.
    config_file : str, optional
        A Zenoh JSON5 configuration file to start from (TLS, authentication, ...);
        ``mode`` and the endpoints given here override its values.
    multicast : bool
        Keep multicast scouting on (off by default: endpoints are explicit).
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if not multicast:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "peer":
        conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def state_publisher_options() -> dict[str, Any]:
    """Publisher options of every state and delivery message: reliable and blocking.

    The Zenoh default (``DROP``) silently loses bursts; loss must come only from the
    network emulator.
    """
    return {
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "reliability": zenoh.Reliability.RELIABLE,
    }


def put_options() -> dict[str, Any]:
    """Options of a one-off ``session.put`` of a control or status message: blocking."""
    return {"congestion_control": zenoh.CongestionControl.BLOCK}


class MessageQueue:
    """A never-blocking sink for Zenoh samples, drained by the owning thread."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()

    def __call__(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: copy the key and payload out and return at once."""
        self._q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    def get(self, timeout: float | None = None) -> tuple[str, bytes, float] | None:
        """Next ``(key, payload, wall time of arrival)``, or None after ``timeout`` s."""
        try:
            if timeout is None:
                return self._q.get()
            if timeout <= 0:
                return self._q.get_nowait()
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self) -> Iterable[tuple[str, bytes, float]]:
        """Every queued item, without waiting."""
        while True:
            try:
                yield self._q.get_nowait()
            except queue.Empty:
                return


class StopFlag:
    """One event set by SIGINT/SIGTERM, by :meth:`set`, or when the launching parent dies.

    Parameters
    ----------
    install_signals : bool
        Handle SIGINT and SIGTERM (main thread only).
    watch_parent : bool
        Watch the pid in ``NHFLEET_PARENT_PID`` and stop when it is no longer the parent.
    exit_grace_s : float or None
        After a signal or the parent's death, end the process (``os._exit``, code
        ``128 + signal`` or 1) if it is still running this many wall seconds later: the
        flag only helps a main loop that polls it, and one stuck in a computation does
        not. ``None``: never force.
    """

    def __init__(self, install_signals: bool = True, watch_parent: bool = True,
                 exit_grace_s: float | None = DEFAULT_EXIT_GRACE_S) -> None:
        self.event = threading.Event()
        self.reason = ""
        self.exit_grace_s = exit_grace_s
        self._forcing = False
        if install_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._on_signal)
            signal.signal(signal.SIGTERM, self._on_signal)
        parent = os.environ.get(PARENT_ENV)
        if watch_parent and parent and parent.isdigit():
            threading.Thread(target=self._watch, args=(int(parent),), daemon=True,
                             name="parent-watch").start()

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.set(signal.Signals(signum).name)
        self._force_exit_later(128 + signum)

    def _watch(self, parent: int) -> None:
        while not self.event.wait(0.5):
            if os.getppid() != parent:
                self.set("parent process exited")
                self._force_exit_later(1)
                return
        # stopped for another reason: keep watching, an orphan must still end
        while os.getppid() == parent:
            time.sleep(0.5)
        self._force_exit_later(1)

    def _force_exit_later(self, code: int) -> None:
        """Arm (once) the deadline after which the process ends whatever it is doing."""
        if self.exit_grace_s is None or self._forcing:
            return
        self._forcing = True
        grace = float(self.exit_grace_s)

        def force() -> None:
            time.sleep(grace)
            try:
                print(f"{os.path.basename(sys.argv[0]) or 'process'} (pid {os.getpid()}): "
                      f"still running {grace:g} s after '{self.reason}': exiting now",
                      file=sys.stderr, flush=True)
            finally:
                os._exit(code)

        threading.Thread(target=force, daemon=True, name="forced-exit").start()

    def set(self, reason: str = "stop requested") -> None:
        """Request a stop (first reason wins)."""
        if not self.event.is_set():
            self.reason = reason
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)


def die_with_parent() -> bool:
    """Linux: have the kernel SIGKILL this process when the launcher that started it dies.

    Only for a process started by a launcher (``NHFLEET_PARENT_PID`` names its parent): a
    fleet process run by hand from a shell keeps running on its own. The parent-watch thread
    of :class:`StopFlag` remains the portable fallback (it needs the interpreter to run).
    Returns True if the request took effect.
    """
    parent = os.environ.get(PARENT_ENV, "")
    if not (sys.platform.startswith("linux") and parent.isdigit()):
        return False
    if os.getppid() != int(parent):
        return False  # not the launcher's direct child: the watch thread decides
    import ctypes

    PR_SET_PDEATHSIG = 1
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        ok = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
    if ok and os.getppid() != int(parent):
        os._exit(1)  # the launcher died between the check and the request
    return ok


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


def process_main(
    prog: str,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None = None,
) -> int:
    """The ``python -m`` entry point of a fleet process: parse, run, report a bad config.

    First of all, a process started by a launcher asks to die with it
    (:func:`die_with_parent`).

    A :class:`~nhfleet.scenario.ConfigError` is printed as one line naming the field (exit
    code 2), never as a traceback.
    """
    from nhfleet.scenario import ConfigError

    die_with_parent()
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"{prog}: config error: {exc}", file=sys.stderr, flush=True)
        return 2
