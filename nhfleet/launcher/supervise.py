"""Supervising a run: start a :class:`~nhfleet.launcher.plan.RunPlan`'s processes, watch
them, restart those that die (``--restart``), and stop them all in order.

Each process is a fresh interpreter (``subprocess``; a Zenoh session opened before a
``fork`` would hang the child), in a session of its own, its output in
``DIR/logs/<name>.log``, told the launcher's pid (``NHFLEET_PARENT_PID``: it dies with the
launcher); except the agents, which are forked from one preloaded parent
(:mod:`nhfleet.agents.forkserver`, itself a process of the fleet, ``forkserver``) unless
``fork_agents`` is off (``nhfleet run --spawn-agents``): each is still its own process with
its own session, and is watched, stopped and restarted as the others are.
:meth:`Fleet.stop_all` stops them in order (bridges, agents, emulator, recorder, router),
so the recording is flushed and no process is left behind; a second signal
meanwhile kills them at once (:func:`shut_down`).

SIGTERM and SIGHUP stop a run as Ctrl-C does (:func:`catch_stop_signals` turns them into
:class:`Terminated` in the main thread, as SIGINT is KeyboardInterrupt).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from nhfleet.agents.forkserver import ForkedProcess, ForkServer
from nhfleet.commands import FLEET
from nhfleet.launcher.plan import ProcessSpec, RunPlan, client_endpoint, tcp_address
from nhfleet.launcher.progress import Progress, number
from nhfleet.net.lifecycle import PARENT_ENV
from nhfleet.net.session import open_session

__all__ = ["Child", "Fleet", "Terminated", "catch_stop_signals", "shut_down",
           "require_free", "wait_for_router", "refuse_prefix_in_use", "Restarts",
           "MAX_RESTARTS", "STOP_SIGNALS", "watch", "watch_part", "interrupted_by"]

#: How many times ``--restart`` restarts one process.
MAX_RESTARTS = 3
#: Signals that stop a run like Ctrl-C does (SIGINT stays Python's KeyboardInterrupt).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM/SIGHUP, as KeyboardInterrupt is by SIGINT.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way
    swallows it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(signum)


def _note_signal(signum: int, frame: Any) -> None:
    """After the fleet is stopped: a late SIGTERM must not cut the summary short."""


def catch_stop_signals(on_main: bool) -> dict[int, Any]:
    """Make SIGTERM/SIGHUP raise :class:`Terminated` (main thread only); return the
    handlers they had, to restore.

    Without this the launcher dies at once on ``kill``, a closed terminal or a service
    manager; the children see their parent go and exit all together, and the recorder may
    quit before the emulator's final statistics.
    """
    if not on_main:
        return {}
    return {sig: signal.signal(sig, _raise_terminated) for sig in STOP_SIGNALS}


def interrupted_by(exc: BaseException) -> int:
    """The signal number a KeyboardInterrupt or :class:`Terminated` stands for."""
    return exc.signum if isinstance(exc, Terminated) else int(signal.SIGINT)


@dataclass
class Child:
    """One started process."""

    name: str
    proc: subprocess.Popen[bytes] | ForkedProcess
    log: IO[bytes]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None


class Fleet:
    """The processes of one run and their orderly shutdown."""

    def __init__(self, out: Path, fork_agents: bool = True) -> None:
        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, Child] = {}
        self.fork_agents = fork_agents
        self.forkserver: ForkServer | None = None

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env[PARENT_ENV] = str(os.getpid())
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def start(self, name: str, argv: list[str], append: bool = False,
              role: str | None = None) -> Child:
        """Start ``python argv`` as ``name``; an agent (``role``) is forked instead."""
        if name in self.children:  # a restart: the old log stays, the new one follows it
            self.children[name].log.close()
        log = open(self.logs / f"{name}.log", "ab" if append else "wb")  # closed in stop_all
        proc: subprocess.Popen[bytes] | ForkedProcess | None = None
        if role == "agent" and self.fork_agents:
            proc = self._fork(argv, log)
        if proc is None:
            proc = subprocess.Popen([sys.executable, *argv], stdout=log,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=self._env(), start_new_session=True)
        child = Child(name, proc, log)
        self.children[name] = child
        return child

    @staticmethod
    def _agent_argv(argv: list[str]) -> tuple[list[str], list[str]] | None:
        """An agent's ``-m <module> COMMON --robot I ...`` as (COMMON, ``--robot I ...``);
        None for a command line of another form."""
        module = FLEET["agent"].module
        if argv[:2] != ["-m", module] or "--robot" not in argv:
            return None
        cut = argv.index("--robot")
        return argv[2:cut], argv[cut:]

    def _server(self, common: list[str]) -> ForkServer:
        """The fleet's fork server, started with ``common`` if it is not yet."""
        if self.forkserver is None:
            slog = open(self.logs / "forkserver.log", "wb")  # closed in stop_all
            self.forkserver = ForkServer(common, slog, self._env())
            self.children["forkserver"] = Child("forkserver", self.forkserver.proc, slog)
        return self.forkserver

    def preload_agents(self, specs: Sequence[ProcessSpec]) -> None:
        """Start the agents' fork server now, without waiting for it: it loads the
        interpreter, numpy, Zenoh and the scenario (~1 s) while the router comes up (it
        opens no session itself)."""
        if not self.fork_agents:
            return
        for spec in specs:
            split = self._agent_argv(list(spec.argv)) if spec.role == "agent" else None
            if split is not None:
                self._server(split[0])
                return

    def _fork(self, argv: list[str], log: IO[bytes]) -> ForkedProcess | None:
        """An agent's ``-m <module> COMMON --robot I ...`` forked by the fleet's fork server
        (started with COMMON at the first agent, or by :meth:`preload_agents`); None if it
        cannot be (a command line of another form, or a server of other options)."""
        split = self._agent_argv(argv)
        if split is None:
            return None
        common, own = split
        server = self._server(common)
        if not server.wait_ready():
            log_name = self.logs / "forkserver.log"
            raise RuntimeError("the agents' fork server did not start (code "
                               f"{server.proc.poll()}); see {log_name}")
        if common != server.common:
            return None
        log.flush()
        return server.spawn(own, log.name)

    def start_all(self, specs: Sequence[ProcessSpec]) -> None:
        """Start each process of ``specs``, in order."""
        for spec in specs:
            self.start(spec.name, list(spec.argv), role=spec.role)

    def group(self, prefix: str) -> list[Child]:
        return [c for n, c in self.children.items() if n.startswith(prefix)]

    def stop_group(self, children: list[Child], grace: float) -> None:
        """SIGTERM, wait up to ``grace`` s, then SIGKILL."""
        for c in children:
            c.signal(signal.SIGTERM)
        deadline = time.time() + grace
        for c in children:
            if c.wait(max(0.0, deadline - time.time())) is None:
                c.signal(signal.SIGKILL)
                c.wait(2.0)

    def stop_all(self, recorder_grace: float = 10.0) -> None:
        """Agents, then the emulator (final statistics), the recorder (flush), the router."""
        # first: each brakes its vehicle to a standstill, then HOLD (nhfleet.bridge.process
        # FINISH_BOUND_S, 4.5 s at most)
        self.stop_group(self.group("bridge-"), 8.0)
        self.stop_group(self.group("agent-"), 5.0)
        if self.forkserver is not None:  # its children are gone: it exits when told to
            self.forkserver.close()
        self.stop_group(self.group("emulator"), 5.0)
        rec = self.group("recorder")
        for c in rec:  # let it write on its own first: it has everything it will get
            c.wait(1.0)
        self.stop_group(rec, recorder_grace)
        self.stop_group(self.group("router"), 5.0)
        for c in self.children.values():
            c.log.close()

    def failed(self) -> list[tuple[str, int]]:
        return [(n, c.proc.returncode) for n, c in self.children.items()
                if c.proc.poll() is not None and c.proc.returncode not in (0,)]


class Restarts:
    """``--restart``'s budget: each process is restarted at most :data:`MAX_RESTARTS` times.

    Parameters
    ----------
    fleet : Fleet
        Where the processes run.
    say : callable
        Where a restart is announced.
    """

    def __init__(self, fleet: Fleet, say: Callable[[str], None]) -> None:
        self.fleet, self.say = fleet, say
        self.done: dict[str, int] = {}

    def left(self, name: str) -> bool:
        """``name`` may be restarted once more."""
        return self.done.get(name, 0) < MAX_RESTARTS

    def restart(self, spec: ProcessSpec, code: int, carries_on: bool = True) -> bool:
        """Start ``spec`` again (its ``resume_argv``) unless it used up its restarts.

        ``carries_on``: say that it carries on the running fleet (the emulator, the
        recorder) rather than only that it restarts (an agent, which says it resumed).
        """
        if spec.resume_argv is None or not self.left(spec.name):
            return False
        n = self.done[spec.name] = self.done.get(spec.name, 0) + 1
        who = f"the {spec.name}" if carries_on else spec.name
        self.say(f"nhfleet run: {who} exited with code {code}; restarting it "
                 f"({n} of {MAX_RESTARTS})" + ("; it carries on the running fleet"
                                               if carries_on else ""))
        self.fleet.start(spec.name, list(spec.resume_argv), append=True, role=spec.role)
        return True


def shut_down(fleet: Fleet, previous: dict[int, Any]) -> None:
    """Stop every process in order; a second signal meanwhile kills them at once. Then the
    signals the run caught are only noted, so that the launcher can still write its report."""
    try:
        fleet.stop_all()
    except (KeyboardInterrupt, Terminated):  # a second signal: stop waiting
        for c in fleet.children.values():
            c.signal(signal.SIGKILL)
    for sig in previous:
        signal.signal(sig, _note_signal)


def require_free(endpoint: str) -> None:
    """Refuse to start the embedded router where something already listens."""
    addr = tcp_address(endpoint)
    if addr is None:
        return
    with socket.socket(socket.AF_INET6 if ":" in addr[0] else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is no conflict
        try:
            s.bind(addr)
        except OSError as exc:
            raise RuntimeError(
                f"cannot start a router on {endpoint}: {exc.strerror} (another router or "
                f"fleet there?). Use --listen with another endpoint, or --no-router "
                f"--connect {client_endpoint(endpoint)} to join the router there") from None


def wait_for_router(endpoint: str, router: Child | None, timeout: float = 15.0) -> None:
    """Wait until something accepts connections at ``endpoint`` (a ``router`` that exits
    meanwhile is reported with its log)."""
    addr = tcp_address(endpoint)
    deadline = time.time() + timeout
    while time.time() < deadline:
        if router is not None and not router.alive():
            raise RuntimeError(
                f"the router exited at start (code {router.proc.returncode}); is {endpoint} "
                "already in use? Use --listen with another endpoint, or --no-router to join "
                f"the router there; see {router.log.name}")
        if addr is None:
            time.sleep(0.5)
            return
        try:
            with socket.create_connection(addr, timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"no router reachable at {endpoint} after {timeout:.0f} s")


def refuse_prefix_in_use(prefix: str, connect: Sequence[str], config_file: str | None) -> None:
    """Refuse to start a fleet whose key prefix a running fleet already holds.

    Two fleets on one prefix would hear each other's messages; every process of a running
    fleet holds a liveliness token under ``<prefix>/``, so one query tells.
    """
    with open_session(list(connect), config_file, one_thread=False,
                      who="nhfleet run") as session:
        holders = [str(r.ok.key_expr) for r in session.liveliness().get(f"{prefix}/**",
                                                                         timeout=1.0)
                   if r.ok is not None]
    if holders:
        raise RuntimeError(
            f"key prefix {prefix!r} is in use by a running fleet ({holders[0]} is alive); "
            "give this run another --prefix"
        )


def _report_bridges(fleet: Fleet, failed: list[tuple[str, Any]], said: set[str],
                    say: Callable[[str], None]) -> None:
    """Say once that a bridge exited early: its vehicle is no longer driven (the bridge
    stopped it, or the vehicle's own failsafe does), the simulated fleet goes on."""
    for name, code in failed:
        if name.startswith("bridge-") and name not in said:
            said.add(name)
            say(f"nhfleet run: {name} exited with code {code}; robot {name[7:]}'s vehicle is "
                f"no longer driven, the fleet goes on (see {fleet.logs / (name + '.log')})")


def watch(fleet: Fleet, plan: RunPlan, progress: Progress, display: Any, restarts: Restarts,
          *, restart: bool, realtime: bool, duration: float, interval: float,
          say: Callable[[str], None], wall0: float) -> None:
    """Watch a whole fleet until its recorder ends; restart what dies (``restart``).

    A robot that dies is the emulator's to handle (``[faults]``): the fleet goes on without
    it, or, with ``restart`` (realtime), it is restarted and resumes from its last state. A
    recorder killed mid-run (not one that wrote its files: exit 0 or 3) is restarted and
    carries on from its journal; an emulator that dies once the fleet runs (realtime) is
    restarted, the agents holding their neighbours' last values meanwhile; so is the router
    (either clock), on the same endpoints, and every client reconnects to it. Any other
    death (the router or the emulator without ``restart``) ends the run.
    """
    lost_agents: set[str] = set()
    reported_bridges: set[str] = set()
    next_line = time.time()
    while True:
        recorder = fleet.children["recorder"]
        if not recorder.alive():
            died = recorder.proc.returncode
            if not (restart and died not in (0, 3)
                    and restarts.restart(plan.spec("recorder"), died)):
                break
            continue
        recorder.wait(0.1)
        progress.pump()
        display.pump()
        if time.time() >= next_line and not display.shows_progress():
            say(progress.line(duration, time.time() - wall0))
            next_line = time.time() + interval
        failed = [(n, c) for n, c in fleet.failed() if n != "recorder"]
        for name, c in failed:
            if not name.startswith("agent-") or name in lost_agents:
                continue
            if restart and restarts.restart(plan.spec(name), c, carries_on=False):
                continue
            lost_agents.add(name)
            say(f"nhfleet run: {name} exited with code {c}; the fleet goes on "
                f"without it (see {fleet.logs / (name + '.log')})")
        _report_bridges(fleet, failed, reported_bridges, say)  # the fleet goes on
        bad = [(n, c) for n, c in failed if not n.startswith(("agent-", "bridge-"))]
        # a router that dies is restarted: every client reconnects to it on its own
        # (Zenoh's connect/retry) and declares again what it had declared; realtime, the
        # agents run on meanwhile, holding their neighbours' last values; lockstep, the
        # clock waits and the emulator puts its last grant again (what the router carried
        # when it died is lost). Realtime, so is an emulator that dies once the fleet runs
        running = number(progress.report.get("samples"), 0.0) > 0
        if (restart and bad and all(n == "router" or (n == "emulator" and running
                                                     and realtime) for n, _ in bad)):
            if all([restarts.restart(plan.spec(n), c) for n, c in bad]):
                continue
        if bad:
            hint = "" if restart or bad[0][0] != "router" else \
                " (nhfleet run --restart starts it again on the same endpoint)"
            say(f"nhfleet run: {bad[0][0]} exited with code {bad[0][1]}{hint}; stopping "
                f"the fleet in order (see {fleet.logs / (bad[0][0] + '.log')})")
            break


def watch_part(fleet: Fleet, progress: Progress, *, duration: float, interval: float,
               say: Callable[[str], None], wall0: float) -> None:
    """Watch this host's part of a fleet until its processes end (or one of its router,
    emulator or bridges fails: agents are the emulator's to handle, the recorder ends by
    itself)."""
    next_line = time.time()
    # the agents' fork server outlives its agents until stop_all closes it
    while any(c.alive() for n, c in fleet.children.items() if n != "forkserver"):
        time.sleep(0.1)
        progress.pump()
        if time.time() >= next_line:
            say(progress.line(duration, time.time() - wall0))
            next_line = time.time() + interval
        bad = [(n, c) for n, c in fleet.failed()
               if not n.startswith("agent-") and n != "recorder"]
        if bad:
            say(f"nhfleet run: {bad[0][0]} exited with code {bad[0][1]}; stopping "
                f"(see {fleet.logs / (bad[0][0] + '.log')})")
            break
