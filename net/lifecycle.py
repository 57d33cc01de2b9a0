"""Process life cycle of the fleet processes: stop requests, dying with the launcher, entry.

* :class:`StopFlag` turns SIGINT/SIGTERM, a ``stop`` message and the death of the launching
  parent (``NHFLEET_PARENT_PID``) into one event a main loop polls. A main loop busy
  elsewhere (an agent inside one period's integration) does not poll it: after a signal or
  the parent's death, the process is ended with ``os._exit`` once ``exit_grace_s`` has
  passed without it stopping on its own.
* :func:`die_with_parent` (called by :func:`process_main`, so by every fleet process a
  launcher started) asks Linux to SIGKILL the process when its launcher dies
  (``PR_SET_PDEATHSIG``): no fleet process outlives its launcher, even one stuck in a
  computation.
* :func:`wait_until`: the one loop that waits for a condition while handling messages,
  with a deadline and the stop flag.
* :func:`set_process_title` and :func:`fleet_title`: what ``ps`` and ``top`` show for a
  fleet process (``nhfleet agent 3 <prefix> <endpoint>``), set by :func:`process_main`.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh
from nhfleet.agents.errors import ConfigError, ConnectError, StopRequested
from nhfleet.net.config.flags import OneLineParser

__all__ = [
    "token_alive",
    "PARENT_ENV",
    "DEFAULT_EXIT_GRACE_S",
    "POLL_FIRST_S",
    "POLL_MAX_S",
    "StopFlag",
    "StopRequested",
    "die_with_parent",
    "wait_until",
    "set_process_title",
    "fleet_title",
    "process_main",
]

#: Environment variable naming the launcher's pid; a child exits when that parent dies.
PARENT_ENV = "NHFLEET_PARENT_PID"
#: First and largest wait of one :func:`wait_until` pump, s.
POLL_FIRST_S = 0.05
POLL_MAX_S = 0.5
#: Wall seconds a process may take to stop on its own after SIGINT/SIGTERM or its parent's
#: death before :class:`StopFlag` ends it. Long enough for the recorder to write its files
#: (the launcher gives it 10 s before SIGKILL).
DEFAULT_EXIT_GRACE_S = 10.0


#: The parent whose death kills this process (``PR_SET_PDEATHSIG`` set by
#: :func:`die_with_parent`), else None.
_DEATH_SIGNAL_OF: int | None = None


class StopFlag:
    """One event set by SIGINT/SIGTERM, by :meth:`set`, or when the launching parent dies.

    Parameters
    ----------
    install_signals : bool
        Handle SIGINT and SIGTERM (main thread only).
    watch_parent : bool
        Watch the pid in ``NHFLEET_PARENT_PID`` and stop when it is no longer the parent
        (not needed, so not done, once :func:`die_with_parent` has had the kernel kill
        this process with that parent).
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
        #: called at the first :meth:`set` (from a signal handler, too): what wakes a wait
        self._on_set: list[Callable[[], None]] = []
        self.exit_grace_s = exit_grace_s
        self._forcing = False
        if install_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._on_signal)
            signal.signal(signal.SIGTERM, self._on_signal)
        parent = os.environ.get(PARENT_ENV)
        # the kernel kills a process whose death signal is set (die_with_parent) the moment
        # its parent dies: a thread looking twice a second would only cost wake-ups
        if watch_parent and parent and parent.isdigit() and _DEATH_SIGNAL_OF != int(parent):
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
        first = not self.event.is_set()
        if first:
            self.reason = reason
        self.event.set()
        for wake in self._on_set if first else ():
            wake()

    def on_set(self, wake: Callable[[], None]) -> None:
        """Call ``wake`` when a stop is requested (at once if it was): for instance
        :meth:`nhfleet.net.session.Mailbox.wake`, so that a wait for mail sees the stop
        at once, not when its timeout runs out. ``wake`` must be safe in a signal
        handler."""
        self._on_set.append(wake)
        if self.event.is_set():
            wake()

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
    if ok:
        global _DEATH_SIGNAL_OF
        _DEATH_SIGNAL_OF = int(parent)
    return ok


#: A liveliness query that took this fraction of its timeout or more went unanswered.
UNANSWERED_FRACTION = 0.9


def token_alive(session: zenoh.Session, key: str, timeout: float = 2.0) -> bool:
    """Whether a liveliness token ``key`` is there now (one liveliness query).

    Asked only when a wait runs out, never per message: a liveliness subscriber in each of
    a thousand agents made the router's start-up take over a minute (its interest
    declarations went to every client), where a query costs nothing until it is needed.

    Only an answer says the token is gone: the router's final reply came, without it. A
    query that runs out of time unanswered (a router busy with a thousand sessions on two
    cores: every robot of a live 1,000-robot fleet gave up on its emulator so) says
    nothing, and counts as there; a dead process's token is gone from a live router at
    once, and the router's own death ends the session.
    """
    start = time.monotonic()
    try:
        replies = list(session.liveliness().get(key, timeout=timeout))
    except zenoh.ZError:
        return False
    if any(r.ok is not None for r in replies):
        return True
    return time.monotonic() - start >= UNANSWERED_FRACTION * timeout


def wait_until(cond: Callable[[], bool], timeout: float, what: str, stop: StopFlag,
               pump: Callable[[float], None], who: str = "process",
               stopped: Callable[[], str | None] = lambda: None,
               alive: Callable[[], bool] | None = None) -> None:
    """Call ``pump(dt)`` (handle messages, waiting up to ``dt`` s for one) until ``cond()``
    holds; ``dt`` starts at :data:`POLL_FIRST_S` and doubles up to :data:`POLL_MAX_S`.

    ``alive``: whether the process that brings what is awaited is there (its liveliness
    token, :func:`token_alive`), asked each time ``timeout`` runs out; while it is, the
    wait goes on: a lockstep clock goes at its slowest robot's pace, however slow.

    Raises
    ------
    StopRequested
        If ``stop`` is set, or ``stopped()`` returns a reason (a ``stop`` message).
    TimeoutError
        After ``timeout`` wall seconds, naming ``who`` and ``what`` it waited for.
    """
    deadline = time.time() + timeout
    # a pump returns as soon as a message comes; the interval only bounds how late a stop
    # (or a deadline) is seen. It grows while the wait goes on: a thousand processes
    # waiting for each other at start woke 20 times a second each, two cores' worth
    dt = POLL_FIRST_S
    while not cond():
        if stop.is_set():
            raise StopRequested(stop.reason)
        reason = stopped()
        if reason is not None:
            raise StopRequested(reason)
        if time.time() > deadline and alive is not None and alive():
            deadline = time.time() + timeout
        if time.time() > deadline:
            gone = "" if alive is None else " (its sender gone)"
            raise TimeoutError(f"{who}: timed out after {timeout:.0f} s waiting for {what}"
                               f"{gone}")
        pump(dt)
        dt = min(2.0 * dt, POLL_MAX_S)


def set_process_title(title: str, keep_args: bool = True) -> bool:
    """Show ``title`` as this process's command line in ``ps`` and ``top``.

    Uses ``setproctitle``: ``/proc/<pid>/cmdline`` becomes ``title``, followed (with
    ``keep_args``) by the process's own arguments in parentheses, ``sys.argv[1:]``, so that
    whatever finds a process by its arguments (``pgrep -f -- '--robot 3'``, a prefix, an
    endpoint) still does; the kernel's short name (``top``'s default, ``/proc/<pid>/comm``)
    becomes the first 15 characters of ``title``. Python's ``sys.argv`` is untouched.

    Parameters
    ----------
    title : str
        E.g. ``nhfleet agent 3 nhfleet/case1 tcp/127.0.0.1:7447``.
    keep_args : bool
        Append the original arguments.

    Returns
    -------
    bool
        True if the title was set (False without the ``setproctitle`` package).
    """
    try:
        from setproctitle import setproctitle
    except ImportError:
        return False
    if keep_args and len(sys.argv) > 1:
        title = f"{title} ({' '.join(sys.argv[1:])})"
    setproctitle(title)
    return True


def fleet_title(role: str, default_endpoints: Sequence[str] = ()
                ) -> Callable[[argparse.Namespace], str]:
    """The title maker of a fleet process, for :func:`process_main`'s ``title``.

    Parameters
    ----------
    role : str
        ``agent``, ``emulator``, ``recorder`` or ``router``.
    default_endpoints : sequence of str
        The endpoints shown when the command line names none (the router's default).

    Returns
    -------
    callable
        ``args -> "nhfleet <role> [<robot>] <prefix> <endpoint> ..."``: the robot number
        (``args.robot``, agents), the key prefix (``args.prefix``, else the scenario file
        ``args.config``) and the endpoints the process connects to (``args.connect``; for
        the router, those it listens on, ``args.listen``). Several fleets on one host are
        told apart by their prefix, several routers by their endpoint.
    """

    def title(args: argparse.Namespace) -> str:
        parts = ["nhfleet", role]
        robot = getattr(args, "robot", None)
        if robot is not None:
            parts.append(str(robot))
        if role == "router":
            return " ".join([*parts, *(getattr(args, "listen", None) or default_endpoints)])
        where = getattr(args, "prefix", None) or getattr(args, "config", None)
        if where:
            parts.append(str(where))
        return " ".join([*parts, *(getattr(args, "connect", None) or default_endpoints)])

    return title


def process_main(
    prog: str,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None = None,
    title: str | Callable[[argparse.Namespace], str] | None = None,
) -> int:
    """The ``python -m`` entry point of a fleet process: parse, run, report a bad config.

    First of all, a process started by a launcher asks to die with it
    (:func:`die_with_parent`). Once the arguments are parsed, the process title that
    ``ps`` and ``top`` show is set from ``title``: a role (``"agent"``, ``"emulator"``,
    ``"recorder"``: :func:`fleet_title` of it) or a function of the parsed arguments. A
    title that cannot be made is no reason to fail.

    A :class:`~nhfleet.agents.errors.ConfigError` is printed as one line naming the field (exit
    code 2), never as a traceback; so is a session that could not be opened
    (:class:`~nhfleet.agents.errors.ConnectError` or Zenoh's ``ZError``; exit code 1).
    """
    die_with_parent()
    parser = OneLineParser(prog=prog, description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    if title is not None:
        make = fleet_title(title) if isinstance(title, str) else title
        try:
            set_process_title(make(args))
        except Exception as exc:  # cosmetic: say so, run anyway
            print(f"{prog}: process title not set: {exc}", file=sys.stderr, flush=True)
    if os.environ.get("RUST_LOG"):
        # Zenoh's own log (leases, links, refused declarations) on this process's stderr,
        # i.e. in its logs/<role>.log: RUST_LOG=zenoh=warn nhfleet run ...
        zenoh.try_init_log_from_env()
    try:
        return run(args)
    except ConfigError as exc:
        print(f"{prog}: config error: {exc}", file=sys.stderr, flush=True)
        return 2
    except ConnectError as exc:  # retried for as long as the fleet waits: say why, once
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        return 1
    except Exception as exc:
        # a session Zenoh refuses (no router, wrong credentials or certificate, a denied
        # access) is a one-line error naming the cause, not a traceback
        if type(exc).__name__ != "ZError":
            raise
        print(f"{prog}: Zenoh refused the session: {exc} (check --connect, the router, and "
              "--secure credentials)", file=sys.stderr, flush=True)
        return 1
