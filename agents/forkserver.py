"""The agents' fork server: ``python -m nhfleet.agents.forkserver COMMON_OPTIONS``.

A fleet of a thousand robot processes cannot afford a fresh interpreter per robot: each
would import numpy, Zenoh and the scenario again (~0.5 s of CPU) and keep its own copy of
them (~20 MB, the dense 1,000 x 1,000 graph of a large scenario alone 8 MB). The fork
server imports what an agent needs and loads the scenario once, freezes the garbage
collector's view of those objects (``gc.freeze``: a collection in a child then never
writes to, and so never copies, the pages they live on) and forks one child per robot on
request. It never opens a Zenoh session: a session open before ``fork`` would hang the
child's own. Each child is a whole agent process (:func:`nhfleet.agents.process.main`):
it sets its process title, opens its own session, declares its own liveliness token and
runs; what it shares with its siblings is only the copy-on-write memory of the server,
and a pipe of :data:`CONNECT_TOKENS` tokens that bounds how many of them are in their
session's handshake with the router at once (a thousand at once swamp it: see
:func:`nhfleet.net.session.open_session`).

The launcher supervises every child as its own process through :class:`ForkServer`:
:meth:`ForkServer.spawn` returns a :class:`ForkedProcess`, which answers ``poll``,
``wait``, ``send_signal`` and ``returncode`` as :class:`subprocess.Popen` does (the exit
codes are the server's ``waitpid``: ``-9`` for ``kill -9``), so a killed robot is seen and,
with ``--restart``, forked again with ``--resume``.

Protocol (the server's stdin and stdout, one JSON object a line): the launcher writes
``{"id": n, "args": [...], "log": path}`` (the agent's options besides the common ones,
e.g. ``["--robot", "3"]``, and the log file the child appends to); the server answers
``{"ready": pid}`` once loaded, ``{"id": n, "pid": p}`` (or ``{"id": n, "error": why}``)
per request, and ``{"exit": p, "code": c}`` when a child ends. When its stdin closes it
stops the children left (SIGTERM, SIGKILL after :data:`STOP_GRACE_S`) and exits. It dies
with the launcher, and its children with it (``PR_SET_PDEATHSIG``, the same as every fleet
process: :func:`nhfleet.net.lifecycle.die_with_parent`).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from typing import IO, Any

from nhfleet.net.lifecycle import PARENT_ENV, die_with_parent, set_process_title
from nhfleet.net.session import CONNECT_GATE_ENV

__all__ = ["ForkServer", "ForkedProcess", "STOP_GRACE_S", "main"]

#: Wall seconds the children left at the end get between SIGTERM and SIGKILL.
STOP_GRACE_S = 5.0
#: Wall seconds the launcher waits for the server to load the scenario and say it is ready.
READY_TIMEOUT_S = 120.0
#: Children opening their Zenoh session at once (the gate of
#: :func:`nhfleet.net.session.open_session`): enough to keep the router busy, few enough
#: that no handshake waits past its timeout.
CONNECT_TOKENS = 16


# ---------------------------------------------------------------------------- the server
def _parse(argv: Sequence[str]) -> argparse.Namespace:
    from nhfleet.net.config.runtime import add_run_arguments

    parser = argparse.ArgumentParser(prog="python -m nhfleet.agents.forkserver",
                                     description="Fork one robot agent per request.")
    add_run_arguments(parser)
    return parser.parse_args(argv)


def _preload(args: argparse.Namespace) -> Any:
    """Import everything an agent needs and load the scenario; return the scenario."""
    # one BLAS thread: an agent's arrays are 5 long, and a thread pool would not survive
    # the fork anyway
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import zenoh  # noqa: F401  (the module only: no session, no runtime started)
    from nhfleet.agents import cstep, process  # noqa: F401
    from nhfleet.net.config.runtime import resolve_run
    from nhfleet.net.config.scenario import load_scenario

    scenario = load_scenario(args.config, allow_unproven=args.allow_unproven)
    resolve_run(args, scenario)  # what every child does next: the same errors, said once
    cstep.available()
    # what the law builds on first use is built here, once, and shared: an agent takes its
    # row of the dense adjacency, which a large scenario holds sparse (N = 1,000: 8 MB that
    # every child built for itself)
    scenario.law.adjacency  # noqa: B018
    return scenario


class _Server:
    """The loop of the fork server: requests in, children forked, exits reported."""

    def __init__(self, argv: list[str], scenario: Any) -> None:
        self.argv = argv  # the common options, first in every child's command line
        self.scenario = scenario
        self.children: set[int] = set()
        # the protocol gets fds of its own; fd 0 and 1 become /dev/null and the log, so
        # that nothing a child (or this process) prints can garble it
        self.inp = os.fdopen(os.dup(0), "rb", buffering=0)
        self.out = os.fdopen(os.dup(1), "w", buffering=1)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        os.dup2(2, 1)
        # the connect gate of the children (nhfleet.net.session): this many handshakes
        # with the router at once
        self.gate_r, self.gate_w = os.pipe()
        os.write(self.gate_w, b"." * CONNECT_TOKENS)
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_w, False)
        os.set_blocking(self.wake_r, False)
        signal.set_wakeup_fd(self.wake_w)
        signal.signal(signal.SIGCHLD, lambda *_: None)  # wakes select through the fd
        self.stopping = False
        signal.signal(signal.SIGTERM, self._on_stop)
        signal.signal(signal.SIGINT, self._on_stop)

    def _on_stop(self, signum: int, frame: Any) -> None:
        self.stopping = True

    def say(self, **msg: Any) -> None:
        try:
            self.out.write(json.dumps(msg) + "\n")
        except OSError:  # the launcher is gone: its death kills this process soon
            self.stopping = True

    def serve(self) -> int:
        self.say(ready=os.getpid())
        buf = b""
        while not self.stopping:
            try:
                ready, _, _ = select.select([self.inp, self.wake_r], [], [], 1.0)
            except InterruptedError:
                ready = []
            if self.wake_r in ready:
                try:
                    while os.read(self.wake_r, 512):
                        pass
                except BlockingIOError:
                    pass
            self._reap()
            if self.inp in ready:
                chunk = self.inp.read(65536)
                if not chunk:
                    break  # the launcher closed the pipe: the run is over
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    if line.strip():
                        self._request(line)
        self._stop_children()
        return 0

    def _request(self, line: bytes) -> None:
        try:
            req = json.loads(line)
            rid, extra, log = req["id"], [str(a) for a in req["args"]], str(req["log"])
        except (ValueError, KeyError, TypeError) as exc:
            print(f"forkserver: malformed request {line[:200]!r}: {exc}", file=sys.stderr,
                  flush=True)
            return
        try:
            logfd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            self.say(id=rid, error=f"cannot open {log}: {exc.strerror}")
            return
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            pid = os.fork()
        except OSError as exc:
            os.close(logfd)
            self.say(id=rid, error=f"fork failed: {exc.strerror}")
            return
        if pid == 0:
            self._child(logfd, [*self.argv, *extra])  # never returns
        os.close(logfd)
        self.children.add(pid)
        self.say(id=rid, pid=pid)

    def _child(self, logfd: int, argv: list[str]) -> None:
        """In the child: become a robot agent process; exit with its code."""
        code = 1
        try:
            os.setsid()  # as the launcher's other children: a terminal's ^C is the launcher's
            signal.set_wakeup_fd(-1)
            for sig in (signal.SIGCHLD, signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, signal.SIG_DFL)
            os.dup2(logfd, 1)
            os.dup2(logfd, 2)
            for fd in (logfd, self.inp.fileno(), self.out.fileno(), self.wake_r, self.wake_w):
                os.close(fd)
            os.environ[PARENT_ENV] = str(os.getppid())  # it dies with this server
            os.environ[CONNECT_GATE_ENV] = f"{self.gate_r},{self.gate_w}"
            sys.argv = [sys.argv[0], *argv]  # its process title shows its own options
            from nhfleet.agents.process import main as agent_main

            code = agent_main(argv, scenario=self.scenario)
        except SystemExit as exc:  # argparse
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        except BaseException:  # a crash is the child's, reported as a process's would be
            traceback.print_exc()
            code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)  # never back into the server's loop; no shared teardown

    def _reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                self.children.clear()
                return
            if pid == 0:
                return
            self.children.discard(pid)
            self.say(exit=pid, code=os.waitstatus_to_exitcode(status))

    def _stop_children(self) -> None:
        for pid in list(self.children):
            _kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        while self.children and time.monotonic() < deadline:
            self._reap()
            time.sleep(0.05)
        for pid in list(self.children):
            _kill(pid, signal.SIGKILL)
        while self.children:
            try:
                pid, status = os.waitpid(-1, 0)
            except ChildProcessError:
                break
            self.children.discard(pid)
            self.say(exit=pid, code=os.waitstatus_to_exitcode(status))


def _kill(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.agents.forkserver``."""
    from nhfleet.agents.errors import ConfigError

    die_with_parent()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    where = args.prefix or args.config
    set_process_title(" ".join(["nhfleet forkserver", str(where), *(args.connect or ())]))
    try:
        scenario = _preload(args)
    except ConfigError as exc:
        print(f"python -m nhfleet.agents.forkserver: config error: {exc}", file=sys.stderr,
              flush=True)
        return 2
    gc.collect()
    gc.freeze()  # what is loaded now stays shared: no collection in a child touches it
    return _Server(argv, scenario).serve()


# ---------------------------------------------------------------------------- the client
class ForkedProcess:
    """One child of a :class:`ForkServer`, seen as :class:`subprocess.Popen` sees a child.

    ``returncode`` is None while it runs, then the server's ``waitpid`` code (negative: the
    signal that ended it).
    """

    def __init__(self, server: ForkServer, rid: int) -> None:
        self._server = server
        self.rid = rid
        self._pid: int | None = None
        self.returncode: int | None = None
        self.error = ""
        self._forked = threading.Event()
        self._ended = threading.Event()

    @property
    def pid(self) -> int:
        """The child's pid (waits for the server's answer to the request)."""
        if not self._forked.wait(READY_TIMEOUT_S) or self._pid is None:
            return -1
        return self._pid

    def _set_pid(self, pid: int | None, error: str = "") -> None:
        self._pid, self.error = pid, error
        self._forked.set()
        if pid is None:
            self._end(1)

    def _end(self, code: int) -> None:
        if self.returncode is None:
            self.returncode = code
        self._forked.set()
        self._ended.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._ended.wait(timeout):
            raise subprocess.TimeoutExpired(f"forked agent {self.rid}", timeout or 0.0)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None and self._forked.wait(READY_TIMEOUT_S) and self._pid:
            _kill(self._pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The launcher's handle on a fork server process (:func:`main`).

    Parameters
    ----------
    common : list of str
        The options every agent of the fleet shares
        (:func:`nhfleet.net.config.runtime.run_arguments_of`).
    log : IO[bytes]
        Where the server's own messages go.
    env : dict, optional
        The server's environment (its children inherit it).
    """

    def __init__(self, common: list[str], log: IO[bytes],
                 env: dict[str, str] | None = None) -> None:
        self.common = list(common)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nhfleet.agents.forkserver", *common],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env,
            start_new_session=True)
        self._lock = threading.Lock()
        self._next = 0
        self._requests: dict[int, ForkedProcess] = {}
        self._by_pid: dict[int, ForkedProcess] = {}
        self._early_exits: dict[int, int] = {}
        self._ready = threading.Event()
        self._closed = False
        self._reader = threading.Thread(target=self._read, daemon=True, name="forkserver")
        self._reader.start()

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> bool:
        """True once the server has loaded the scenario (False: it exited or timed out)."""
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                return False
        return True

    def spawn(self, args: list[str], log: str) -> ForkedProcess:
        """Fork an agent with the common options and ``args``; its output appended to
        ``log``. Returns at once; the child's pid follows."""
        with self._lock:
            rid = self._next
            self._next += 1
            child = ForkedProcess(self, rid)
            self._requests[rid] = child
        line = json.dumps({"id": rid, "args": args, "log": log}) + "\n"
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(line.encode())
            self.proc.stdin.flush()
        except (OSError, ValueError):
            child._set_pid(None, "the fork server is gone")
        return child

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            try:
                msg = json.loads(raw)
            except ValueError:
                continue
            with self._lock:
                if "ready" in msg:
                    self._ready.set()
                elif "exit" in msg:
                    pid, code = int(msg["exit"]), int(msg["code"])
                    child = self._by_pid.pop(pid, None)
                    if child is None:
                        self._early_exits[pid] = code
                    else:
                        child._end(code)
                elif "id" in msg:
                    child = self._requests.pop(int(msg["id"]), None)
                    if child is None:
                        continue
                    pid = msg.get("pid")
                    if isinstance(pid, int):
                        self._by_pid[pid] = child
                        child._set_pid(pid)
                        if pid in self._early_exits:
                            child._end(self._early_exits.pop(pid))
                    else:
                        child._set_pid(None, str(msg.get("error", "fork failed")))
        # the server is gone: its children died with it (PR_SET_PDEATHSIG, SIGKILL)
        with self._lock:
            for child in [*self._requests.values(), *self._by_pid.values()]:
                child._set_pid(None, "the fork server is gone") if child._pid is None \
                    else child._end(-signal.SIGKILL)
            self._requests.clear()
            self._by_pid.clear()

    def close(self, timeout: float = STOP_GRACE_S + 5.0) -> int | None:
        """Close the request pipe (the server stops what is left and exits); its code."""
        if not self._closed:
            self._closed = True
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(5.0)
        self._reader.join(5.0)
        return code


if __name__ == "__main__":
    sys.exit(main())
