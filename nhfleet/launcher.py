"""The launcher: ``nhfleet run CONFIG --out DIR [--clock lockstep|realtime] [--time-scale S]
[--hold zoh|foh] [--period SECONDS]``.

Starts the fleet as separate OS processes, each a fresh interpreter (``subprocess``; a
Zenoh session opened before a ``fork`` would hang the child): the Zenoh router (unless
``--no-router``: then every process connects to ``--connect``), the network emulator, the
recorder and one agent per robot. While the run goes on it prints the simulated time, the
consensus spread, the message counts and the drops. At the end, on Ctrl-C, SIGTERM or
SIGHUP, or when a process fails, it stops them all in order (agents, emulator, recorder,
router), so the recording is flushed and no process is left behind; ``DIR`` then holds the
run (``trajectory.npz``, ``summary.json``) and ``DIR/logs/*.log``. After a signal it exits
with ``128 + signal number`` (130 for Ctrl-C, 143 for SIGTERM), once the recording is
written. A realtime run whose robots published more than one period late is reported
with a warning (the fleet did not keep up with ``--time-scale``).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from nhfleet.agents.errors import ConfigError
from nhfleet.commands import FLEET, parse_robots
from nhfleet.net.checks import is_real, real_or
from nhfleet.net.config.runtime import (
    DEFAULT_ROUTER_ENDPOINT,
    add_run_arguments,
    resolve_run,
    run_arguments_of,
)
from nhfleet.net.config.scenario import warn_unproven
from nhfleet.net.lifecycle import PARENT_ENV, process_main, set_process_title
from nhfleet.net.scheduling import yield_cpu
from nhfleet.net.session import Mailbox, zenoh_config
from nhfleet.net.wire import Keys, WireError, decode
from nhfleet.runfiles import RECORDING_DB, read_summary

__all__ = ["Child", "Fleet", "add_arguments", "run", "main", "client_endpoint",
           "run_split", "parse_only", "SPLIT_ROLES"]


#: How many times ``--restart`` restarts one robot's process.
MAX_RESTARTS = 3
#: Signals that stop a run like Ctrl-C does (SIGINT stays Python's KeyboardInterrupt).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class _Terminated(BaseException):
    """Raised in the main thread by SIGTERM/SIGHUP, as KeyboardInterrupt is by SIGINT.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way
    swallows it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated(signum)


def _note_signal(signum: int, frame: Any) -> None:
    """After the fleet is stopped: a late SIGTERM must not cut the summary short."""


_number = real_or  # ``value`` if it is a finite real number (not a bool), else the default


def _count(value: Any) -> str:
    """A count for display: the integer, or ``?`` for anything else."""
    return str(int(value)) if is_real(value) else "?"


def _say(line: str) -> None:
    """Print a progress line; a closed terminal (SIGHUP) must not stop the shutdown."""
    try:
        print(line, flush=True)
    except OSError:
        pass


def _quiet(line: str) -> None:
    """``--quiet``: no progress lines."""


def _mapping(value: Any) -> dict[str, Any]:
    """``value`` if it is a dict, else an empty one (a wrong type reads as missing)."""
    return value if isinstance(value, dict) else {}


def client_endpoint(listen: str) -> str:
    """The endpoint a local client uses to reach a router listening on ``listen``."""
    for wild in ("0.0.0.0", "[::]"):
        listen = listen.replace(f"/{wild}:", "/127.0.0.1:")
    return listen


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls") or ":" not in rest:
        return None
    host, _, port = rest.split("#")[0].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


@dataclass
class Child:
    """One started process."""

    name: str
    proc: subprocess.Popen[bytes]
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

    def __init__(self, out: Path) -> None:
        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, Child] = {}

    def start(self, name: str, argv: list[str], append: bool = False) -> Child:
        env = dict(os.environ)
        env[PARENT_ENV] = str(os.getpid())
        env.setdefault("PYTHONUNBUFFERED", "1")
        if name in self.children:  # a restart: the old log stays, the new one follows it
            self.children[name].log.close()
        log = open(self.logs / f"{name}.log", "ab" if append else "wb")  # closed in stop_all
        proc = subprocess.Popen([sys.executable, *argv], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        child = Child(name, proc, log)
        self.children[name] = child
        return child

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
        self.stop_group(self.group("bridge-"), 5.0)  # first: each puts its vehicle in HOLD
        self.stop_group(self.group("agent-"), 5.0)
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


def _restart_service(fleet: Fleet, name: str, code: int, restarts: dict[str, int],
                     say: Any, argv: list[str]) -> bool:
    """Restart the fleet process ``name`` (with ``--resume``) unless it used up its restarts."""
    done = restarts.get(name, 0)
    if done >= MAX_RESTARTS:
        return False
    restarts[name] = done + 1
    say(f"nhfleet run: the {name} exited with code {code}; restarting it "
        f"({done + 1} of {MAX_RESTARTS}); it carries on the running fleet")
    fleet.start(name, argv, append=True)
    return True


def _start_bridges(fleet: Fleet, scenario: Any, common: list[str], out: Path,
                   clock: str, robots: list[int] | None = None) -> None:
    """One MAVLink bridge process per ``[[bridge]]`` table (``nhfleet.bridge.process``), each with
    its .tlog in the run directory; only those of ``robots`` if given (a split fleet's part
    runs the bridges of its own agents)."""
    from nhfleet.net.config.bridge import load_bridges

    bridges = load_bridges(scenario)
    if bridges and clock != "realtime":
        raise ConfigError("[[bridge]] tables drive vehicles on the wall clock: run with "
                          "--clock realtime (or [runtime] clock = \"realtime\")")
    for b in bridges:
        if robots is not None and b.robot not in robots:
            continue
        fleet.start(f"bridge-{b.robot}", ["-m", FLEET["bridge"].module, *common, "--robot",
                                          str(b.robot), "--tlog",
                                          str(out / f"bridge-{b.robot}.tlog")])


def _report_bridges(fleet: Fleet, failed: list[tuple[str, Any]], said: set[str],
                    say: Any) -> None:
    """Say once that a bridge exited early: its vehicle is no longer driven (the bridge
    stopped it, or the vehicle's own failsafe does), the simulated fleet goes on."""
    for name, code in failed:
        if name.startswith("bridge-") and name not in said:
            said.add(name)
            say(f"nhfleet run: {name} exited with code {code}; robot {name[7:]}'s vehicle is "
                f"no longer driven, the fleet goes on (see {fleet.logs / (name + '.log')})")


def _shut_down(fleet: Fleet, previous: dict[int, Any]) -> None:
    """Stop every process in order; a second signal meanwhile kills them at once. Then the
    signals the run caught are only noted, so that the launcher can still write its report."""
    try:
        fleet.stop_all()
    except (KeyboardInterrupt, _Terminated):  # a second signal: stop waiting
        for c in fleet.children.values():
            c.signal(signal.SIGKILL)
    for sig in previous:
        signal.signal(sig, _note_signal)


def _require_free(endpoint: str) -> None:
    """Refuse to start the embedded router where something already listens."""
    addr = _tcp_address(endpoint)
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


def _wait_for_router(endpoint: str, router: Child | None, timeout: float = 15.0) -> None:
    addr = _tcp_address(endpoint)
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


class _Progress:
    """What the launcher shows: the recorder's progress reports (its own Zenoh client)."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.report: dict[str, Any] = {}
        self.mail = Mailbox()
        self.malformed = 0

    def pump(self) -> None:
        for item in self.mail.drain():
            try:
                msg = decode(item.payload, ("status",))
                if isinstance(msg, WireError):
                    self.malformed += 1
                elif msg.get("state") == "recording":
                    self.report = msg
            except Exception:  # a progress line is not worth the run
                self.malformed += 1

    def line(self, duration: float, wall: float) -> str:
        """One progress line; a field of the wrong type is shown as missing."""
        r = self.report
        spread = _number(r.get("spread"), -1.0)
        shown = f"{spread:9.3e}" if spread >= 0 else "      n/a"
        t = max(_number(r.get("t"), 0.0), 0.0)
        return (f"t = {t:7.2f} / {duration:.2f} s | spread {shown} | "
                f"samples {_count(r.get('samples', 0))} | delivered "
                f"{_count(r.get('delivered', 0))} | dropped {_count(r.get('dropped', 0))} | "
                f"missing {_count(r.get('missing', 0))} | wall {wall:6.1f} s")


def _final_lines(summary: dict[str, Any], out: Path, wall: float) -> tuple[list[str], bool]:
    """What the launcher says about a written run, and whether the recording is complete.

    Tolerant of any content (a summary holds what other processes sent): a field of the
    wrong type is shown as missing.
    """
    rec = _mapping(summary.get("recording"))
    tot = _mapping(_mapping(summary.get("network")).get("totals"))
    lines = [f"wrote {out}/trajectory.npz and summary.json: {rec.get('samples_received')} of "
             f"{rec.get('samples_expected')} samples ({rec.get('reason')}); delivered "
             f"{tot.get('delivered')}, dropped {tot.get('dropped')}; wall {wall:.1f} s"]
    spread = _mapping(summary.get("final_spread"))
    if spread:
        t_end = _number(summary.get("t_end_s"), math.nan)
        lines.append(f"final spread (t = {t_end:g} s): " + ", ".join(
            f"{k} {_number(v, math.nan):.2e}" for k, v in spread.items()))
    return lines, rec.get("complete") is True


def _late_warning(summary: dict[str, Any], time_scale: float) -> str | None:
    """A warning if realtime publications ran more than one period late, else None."""
    rec = _mapping(summary.get("recording"))
    late = rec.get("late_periods")
    if isinstance(late, bool) or not isinstance(late, int) or late <= 0:
        return None
    lag = _number(rec.get("max_publish_lag_s"), math.nan)
    return (f"nhfleet run: warning: {late} of {rec.get('samples_received')} samples were "
            f"published more than one period late (max lag {lag:.3g} s wall): the fleet "
            f"did not keep up with the wall clock at --time-scale {time_scale:g}; the "
            "realtime figures are not those of a fleet on time")


def _refuse_prefix_in_use(prefix: str, connect: list[str], config_file: str | None) -> None:
    """Refuse to start a fleet whose key prefix a running fleet already holds.

    Two fleets on one prefix would hear each other's messages; every process of a running
    fleet holds a liveliness token under ``<prefix>/``, so one query tells.
    """
    import zenoh

    with zenoh.open(zenoh_config("client", connect, config_file=config_file)) as session:
        holders = [str(r.ok.key_expr) for r in session.liveliness().get(f"{prefix}/**",
                                                                         timeout=1.0)
                   if r.ok is not None]
    if holders:
        raise RuntimeError(
            f"key prefix {prefix!r} is in use by a running fleet ({holders[0]} is alive); "
            "give this run another --prefix"
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet run``."""
    add_run_arguments(parser)
    parser.add_argument("--out", required=True, metavar="DIR", help="run directory to write")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="where the embedded router listens (default: [runtime] listen, "
                        f"else {DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--no-router", action="store_true",
                        help="start no router: connect every process to --connect")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress lines and no live view")
    parser.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None,
                        metavar="PORT", help="stream the fleet live over the Foxglove "
                        "WebSocket protocol on 127.0.0.1:PORT (default 8765)")
    parser.add_argument("--restart", action="store_true",
                        help=f"realtime: restart a robot process that dies (up to "
                        f"{MAX_RESTARTS} times each); it resumes from its last state. The "
                        "emulator and the recorder are restarted too and carry on the "
                        "running fleet (the recorder from its journal)")
    parser.add_argument("--progress-interval", type=float, default=1.0, metavar="SECONDS",
                        help="wall seconds between progress lines")
    # a split fleet: this host runs part of it and joins the rest (nhfleet.split)
    parser.add_argument("--only", default=None, metavar="ROLES",
                        help="run only these of router,emulator,recorder,agents here "
                        "(comma-separated); the others run elsewhere, reached via --connect")
    parser.add_argument("--robots", default=None, metavar="LIST",
                        help="run only these robots' agents here, e.g. 1-50 or 1-3,7 "
                        "(alone: --only agents)")
    parser.add_argument("--mesh", action="append", default=None, metavar="ENDPOINT",
                        help="the router started here also connects to this router "
                        "(repeatable): one router per site, meshed")


def run(args: argparse.Namespace) -> int:
    """Run the fleet; return 0 if the recording is complete."""
    import zenoh

    if getattr(args, "only", None) or getattr(args, "robots", None):
        return run_split(args)  # part of a fleet on this host
    scenario, rc = resolve_run(args)
    if args.restart and rc.clock != "realtime":
        raise ConfigError("--restart needs --clock realtime: a restarted robot continues on "
                          "the fleet's wall clock (a lockstep fleet goes on without a lost "
                          "robot, per [faults] on_robot_lost)")
    warn_unproven(scenario, "nhfleet run")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # an earlier run's files, its journal among them, must not pass for this run's
    for stale in ("trajectory.npz", "summary.json", *(RECORDING_DB + s
                                                      for s in ("", "-wal", "-shm"))):
        (out / stale).unlink(missing_ok=True)
    if args.no_router:
        connect = list(rc.connect)
    else:
        listen = list(rc.listen)  # --listen or [runtime] listen; tls/ when secured
        connect = list(rc.connect) if args.connect else [client_endpoint(e) for e in listen]
    # what ps and top show: the scenario, the fleet's prefix, the router's endpoint
    set_process_title(" ".join(["nhfleet run", scenario.name, rc.prefix,
                                *(connect if args.no_router else listen)]))
    child_args = argparse.Namespace(**vars(args))
    child_args.connect = connect
    child_args.prefix = rc.prefix
    common = run_arguments_of(child_args)
    fleet = Fleet(out)
    say = _quiet if args.quiet else _say
    wall0 = time.time()
    interrupted: int | None = None  # the signal that stopped the run
    code = 1
    on_main = threading.current_thread() is threading.main_thread()
    # SIGTERM/SIGHUP (kill, a closed terminal, a service manager) stop the run as Ctrl-C
    # does: without this the launcher dies at once, the children see their parent go and
    # exit all together, and the recorder may quit before the emulator's final statistics
    previous = {sig: signal.signal(sig, _raise_terminated) for sig in STOP_SIGNALS} \
        if on_main else {}
    try:
        router = None
        if not args.no_router:
            for e in listen:
                _require_free(e)
            rargs = ["-m", FLEET["router"].module]
            for e in listen:
                rargs += ["--listen", e]
            if rc.security_dir:  # rc.zenoh_config is then the launcher's own identity
                rargs += ["--secure", rc.security_dir]
            elif rc.zenoh_config:
                rargs += ["--zenoh-config", rc.zenoh_config]
            for e in getattr(args, "mesh", None) or ():
                rargs += ["--connect", e]
            # ends with the fleet by itself too (what a router no launcher stops needs)
            rargs += ["--exit-after-fleet", rc.prefix]
            router = fleet.start("router", rargs)
        _wait_for_router(connect[0], router)
        _refuse_prefix_in_use(rc.prefix, connect, rc.zenoh_config)
        say(f"nhfleet run: {scenario.name}, {scenario.n} robots, {rc.clock} clock, "
            f"{rc.hold} hold, period {rc.period_s} s, prefix {rc.prefix}, via {connect[0]}")
        secured = bool(rc.security_dir)  # each connects as its own identity
        # the same command lines restart them (--restart), with --resume
        emulator_argv = ["-m", FLEET["emulator"].module, *common,
                         *(["--identity", "emulator"] if secured else [])]
        recorder_argv = ["-m", FLEET["recorder"].module, *common, "--out", str(out),
                         *(["--identity", "recorder"] if secured else [])]
        fleet.start("emulator", emulator_argv)
        fleet.start("recorder", recorder_argv)
        for i in range(1, scenario.n + 1):
            fleet.start(f"agent-{i}", ["-m", FLEET["agent"].module, *common, "--robot", str(i)])
        _start_bridges(fleet, scenario, common, out, rc.clock)
        if rc.clock == "realtime":
            yield_cpu()  # after the children are started: they do not inherit it
        keys = Keys(rc.prefix)
        progress = _Progress(keys)
        conf = zenoh_config("client", connect, config_file=rc.zenoh_config)
        with zenoh.open(conf) as session:
            subs = [session.declare_subscriber(keys.recorder_status, progress.mail)]
            # the live view (a terminal, no --quiet) and --foxglove; else the plain lines
            from nhfleet.live import open_display

            display = open_display(args, scenario, rc, session, say)
            recorder = fleet.children["recorder"]
            lost_agents: set[str] = set()
            reported_bridges: set[str] = set()
            restarts: dict[int, int] = {}
            service_restarts: dict[str, int] = {}
            next_line = time.time()
            while True:
                recorder = fleet.children["recorder"]
                if not recorder.alive():
                    died = recorder.proc.returncode
                    # a recorder killed mid-run (not one that wrote its files: 0, 3)
                    # carries on from its journal; the samples put meanwhile are gaps
                    if not (args.restart and died not in (0, 3) and _restart_service(
                            fleet, "recorder", died, service_restarts, say,
                            [*recorder_argv, "--resume"])):
                        break
                    continue
                recorder.wait(0.1)
                progress.pump()
                display.pump()
                if time.time() >= next_line and not display.shows_progress():
                    say(progress.line(scenario.duration, time.time() - wall0))
                    next_line = time.time() + args.progress_interval
                failed = [(n, c) for n, c in fleet.failed() if n != "recorder"]
                # a robot that dies is the emulator's to handle ([faults]): the fleet goes
                # on without it; a dead router or emulator ends the run
                for name, c in failed:
                    if not name.startswith("agent-") or name in lost_agents:
                        continue
                    robot = int(name.split("-", 1)[1])
                    if args.restart and restarts.get(robot, 0) < MAX_RESTARTS:
                        restarts[robot] = restarts.get(robot, 0) + 1
                        say(f"nhfleet run: {name} exited with code {c}; restarting it "
                            f"({restarts[robot]} of {MAX_RESTARTS})")
                        fleet.start(name, ["-m", FLEET["agent"].module, *common,
                                           "--robot", str(robot), "--resume"], append=True)
                        continue
                    lost_agents.add(name)
                    say(f"nhfleet run: {name} exited with code {c}; the fleet goes on "
                        f"without it (see {fleet.logs / (name + '.log')})")
                _report_bridges(fleet, failed, reported_bridges, say)  # the fleet goes on
                bad = [(n, c) for n, c in failed if not n.startswith(("agent-", "bridge-"))]
                # an emulator that dies once the fleet runs (realtime) is restarted: the
                # agents run on, holding their neighbours' last values meanwhile
                if (args.restart and rc.clock == "realtime" and [n for n, _ in bad] == ["emulator"]
                        and _number(progress.report.get("samples"), 0.0) > 0
                        and _restart_service(fleet, "emulator", bad[0][1], service_restarts,
                                             say, [*emulator_argv, "--resume"])):
                    continue
                if bad:
                    say(f"nhfleet run: {bad[0][0]} exited with code {bad[0][1]}; stopping "
                        f"(see {fleet.logs / (bad[0][0] + '.log')})")
                    break
            progress.pump()
            display.close()
            for s in subs:
                s.undeclare()
            died = recorder.proc.poll()
            if died is not None and died not in (0, 3):  # 3: it wrote an incomplete run
                say(f"nhfleet run: the recorder exited with code {died}; stopping the fleet "
                    f"(see {fleet.logs / 'recorder.log'})")
        code = 0 if recorder.proc.poll() == 0 else 1
    except (KeyboardInterrupt, _Terminated) as exc:
        interrupted = exc.signum if isinstance(exc, _Terminated) else signal.SIGINT
        say(f"nhfleet run: interrupted ({signal.Signals(interrupted).name}); stopping every "
            "process and flushing the recording")
    except RuntimeError as exc:
        print(f"nhfleet run: {exc}", file=sys.stderr, flush=True)
    finally:
        _shut_down(fleet, previous)
    try:
        code = _report_run(out, fleet, say, time.time() - wall0, rc.time_scale, code)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code if interrupted is None else 128 + int(interrupted)


def _report_run(out: Path, fleet: Fleet, say: Any, wall: float, time_scale: float,
                code: int) -> int:
    """Print what was written; return ``code``, made non-zero if the recording is not whole."""
    summary_path = out / "summary.json"
    if not summary_path.exists():
        print(f"nhfleet run: no recording was written; see {fleet.logs}", file=sys.stderr)
        if (out / RECORDING_DB).is_file():
            print(f"nhfleet run: the samples committed before the recorder stopped are in "
                  f"{out / RECORDING_DB}; rebuild the run directory with: nhfleet recover "
                  f"{out}", file=sys.stderr)
        return code or 1
    try:
        s = read_summary(out)
    except ValueError as exc:  # not JSON: say so rather than die with a traceback
        print(f"nhfleet run: {summary_path} is unreadable: {exc}", file=sys.stderr)
        return code or 1
    s = _mapping(s)
    lines, complete = _final_lines(s, out, wall)
    for line in lines:
        say(line)
    warning = _late_warning(s, time_scale)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    return code if complete else (code or 1)


# --- part of a fleet on this host: --only / --robots / --mesh ---------------------------

#: The parts a fleet splits into (``--only``), in the order they are started.
SPLIT_ROLES: tuple[str, ...] = ("router", "emulator", "recorder", "agents")


def parse_only(text: str | None, robots: str | None) -> set[str]:
    """The roles of ``--only`` (``--robots`` alone means agents only)."""
    if not text:
        return {"agents"} if robots else set(SPLIT_ROLES)
    roles = {r.strip() for r in text.split(",") if r.strip()}
    unknown = roles - set(SPLIT_ROLES)
    if unknown or not roles:
        raise ConfigError(f"--only {text!r}: use a comma-separated subset of "
                          f"{','.join(SPLIT_ROLES)}")
    if robots and "agents" not in roles:
        raise ConfigError("--robots names agents to run here: add agents to --only")
    return roles


def run_split(args: argparse.Namespace) -> int:
    """Run the roles of ``--only`` / ``--robots`` here until the fleet ends.

    Part of a fleet on this host: ``nhfleet run CONFIG --only ROLES`` / ``--robots LIST``.

    A fleet splits across hosts by process: one host runs the router (``--only router``),
    one the emulator and recorder (``--only emulator,recorder --connect tcp/ROUTER:7447``),
    others agents (``--robots 1-50 --connect ...``); every part is started with the same
    scenario and options, and the emulator still carries every inter-robot message, wherever
    it runs. Sites may each run their own router, meshed with the others (``--only
    router,agents --robots 51-100 --mesh tcp/OTHER_ROUTER:7447``); processes connect to the
    router of their own site. The processes started, and their command lines, are exactly
    those of a whole ``nhfleet run`` (:data:`nhfleet.commands.FLEET`).

    Each part ends by itself with the fleet: agents and the emulator end at the end of the
    run, the recorder when it has written it, a router (``--exit-after-fleet``) once no
    process of the fleet is left. The part holding the recorder reports the run and returns 0
    if the recording is complete; other parts return 0 if all their processes ended cleanly.
    """
    import zenoh

    scenario, rc = resolve_run(args)
    roles = parse_only(args.only, args.robots)
    try:
        robots = parse_robots(args.robots, scenario.n) if args.robots else \
            list(range(1, scenario.n + 1))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.restart:
        raise ConfigError("--restart restarts agents of a whole fleet on one host; it is not "
                          "supported with --only/--robots")
    if "emulator" in roles:
        warn_unproven(scenario, "nhfleet run")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if "recorder" in roles:  # an earlier run's files must not pass for this run's
        for stale in ("trajectory.npz", "summary.json", *(RECORDING_DB + s
                                                          for s in ("", "-wal", "-shm"))):
            (out / stale).unlink(missing_ok=True)
    listen = list(rc.listen)
    if "router" in roles:
        connect = list(rc.connect) if args.connect else [client_endpoint(e) for e in listen]
    else:
        connect = list(rc.connect)
    child_args = argparse.Namespace(**vars(args))
    child_args.connect = connect
    child_args.prefix = rc.prefix
    common = run_arguments_of(child_args)
    fleet = Fleet(out)
    say = _quiet if args.quiet else _say
    wall0 = time.time()
    interrupted: int | None = None
    code = 1
    on_main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, _raise_terminated) for sig in STOP_SIGNALS} \
        if on_main else {}
    here = ", ".join(r if r != "agents" else f"agents {args.robots or 'all'}"
                     for r in SPLIT_ROLES if r in roles)
    try:
        router = None
        if "router" in roles:
            for e in listen:
                _require_free(e)
            rargs = ["-m", FLEET["router"].module]
            for e in listen:
                rargs += ["--listen", e]
            if rc.security_dir:
                rargs += ["--secure", rc.security_dir]
            elif rc.zenoh_config:
                rargs += ["--zenoh-config", rc.zenoh_config]
            for e in args.mesh or ():
                rargs += ["--connect", e]
            rargs += ["--exit-after-fleet", rc.prefix]
            router = fleet.start("router", rargs)
        # the other sites start at their own pace: wait for the router as long as for peers
        _wait_for_router(connect[0], router, timeout=rc.start_timeout_s)
        say(f"nhfleet run: {scenario.name}, part of a fleet of {scenario.n} robots "
            f"({here}), {rc.clock} clock, prefix {rc.prefix}, via {connect[0]}")
        secured = bool(rc.security_dir)
        if "emulator" in roles:
            fleet.start("emulator", ["-m", FLEET["emulator"].module, *common,
                                     *(["--identity", "emulator"] if secured else [])])
        if "recorder" in roles:
            fleet.start("recorder", ["-m", FLEET["recorder"].module, *common, "--out",
                                     str(out), *(["--identity", "recorder"] if secured else [])])
        if "agents" in roles:
            for i in robots:
                fleet.start(f"agent-{i}", ["-m", FLEET["agent"].module, *common,
                                           "--robot", str(i)])
            # a vehicle's MAVLink bridge runs beside its agent
            _start_bridges(fleet, scenario, common, out, rc.clock, robots)
        keys = Keys(rc.prefix)
        progress = _Progress(keys)
        conf = zenoh_config("client", connect, config_file=rc.zenoh_config)
        with zenoh.open(conf) as session:
            sub = session.declare_subscriber(keys.recorder_status, progress.mail)
            next_line = time.time()
            while any(c.alive() for c in fleet.children.values()):
                time.sleep(0.1)
                progress.pump()
                if time.time() >= next_line:
                    say(progress.line(scenario.duration, time.time() - wall0))
                    next_line = time.time() + args.progress_interval
                bad = [(n, c) for n, c in fleet.failed()
                       if not n.startswith("agent-") and n != "recorder"]
                if bad:
                    say(f"nhfleet run: {bad[0][0]} exited with code {bad[0][1]}; stopping "
                        f"(see {fleet.logs / (bad[0][0] + '.log')})")
                    break
            progress.pump()
            sub.undeclare()
        codes = [c.proc.poll() for c in fleet.children.values()]
        code = 0 if all(c in (0, None) for c in codes) else 1
    except (KeyboardInterrupt, _Terminated) as exc:
        interrupted = exc.signum if isinstance(exc, _Terminated) else signal.SIGINT
        say(f"nhfleet run: interrupted ({signal.Signals(interrupted).name}); stopping this "
            "host's processes")
    except RuntimeError as exc:
        print(f"nhfleet run: {exc}", file=sys.stderr, flush=True)
    finally:
        _shut_down(fleet, previous)
    try:
        if "recorder" in roles:
            code = _report_run(out, fleet, say, time.time() - wall0, rc.time_scale, code)
        else:
            say(f"nhfleet run: this host's part ({here}) ended; wall "
                f"{time.time() - wall0:.1f} s; logs in {fleet.logs}")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code if interrupted is None else 128 + int(interrupted)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.launcher``."""
    return process_main("python -m nhfleet.launcher", "Run a networked fleet.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
