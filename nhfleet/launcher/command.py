"""``nhfleet run``: plan the run (:mod:`~nhfleet.launcher.plan`), carry it out and watch it
(:mod:`~nhfleet.launcher.supervise`), say how it went (:mod:`~nhfleet.launcher.progress`).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from nhfleet.agents.errors import ConfigError, ConnectError
from nhfleet.launcher.outdir import prepare_out, recording_bytes
from nhfleet.launcher.plan import RunPlan, plan_run
from nhfleet.launcher.progress import Progress, quiet, report_run, say_line
from nhfleet.launcher.supervise import (
    MAX_RESTARTS,
    Fleet,
    Restarts,
    Terminated,
    catch_stop_signals,
    interrupted_by,
    refuse_prefix_in_use,
    require_free,
    shut_down,
    wait_for_router,
    watch,
    watch_part,
)
from nhfleet.net.config import flags
from nhfleet.net.config.faults import load_faults
from nhfleet.net.config.runtime import (
    DEFAULT_ROUTER_ENDPOINT,
    RuntimeConfig,
    add_run_arguments,
    resolve_run,
)
from nhfleet.net.config.scenario import Scenario, warn_unproven
from nhfleet.net.lifecycle import process_main, set_process_title
from nhfleet.net.scheduling import yield_cpu
from nhfleet.net.session import LEASE_ENV, check_config_file, fleet_lease_ms, open_session
from nhfleet.net.wire import Keys

__all__ = ["add_arguments", "run", "run_split", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet run``."""
    add_run_arguments(parser)
    parser.add_argument("--out", required=True, metavar="DIR", type=flags.out_dir,
                        help="run directory to write")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        type=flags.endpoint,
                        help="where the embedded router listens (default: [runtime] listen, "
                        f"else {DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--force", action="store_true",
                        help="clear --out first if it holds a run (else it is refused)")
    parser.add_argument("--no-router", action="store_true",
                        help="start no router: connect every process to --connect")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress lines and no live view")
    parser.add_argument("--foxglove", nargs="?", type=flags.port, const=8765, default=None,
                        metavar="PORT", help="stream the fleet live over the Foxglove "
                        "WebSocket protocol on 127.0.0.1:PORT (default 8765)")
    parser.add_argument("--restart", action="store_true",
                        help=f"realtime: restart a robot process that dies (up to "
                        f"{MAX_RESTARTS} times each); it resumes from its last state. The "
                        "emulator and the recorder are restarted too and carry on the "
                        "running fleet (the recorder from its journal). Lockstep: only "
                        "with [faults] on_robot_lost = \"wait\"; a robot resumes from its "
                        "checkpoint and a dead router is restarted while the clock waits, "
                        "the run bit for bit the undisturbed one")
    parser.add_argument("--spawn-agents", action="store_true",
                        help="start each agent as a fresh interpreter instead of forking it "
                        "from one preloaded parent (the default: a fraction of the start-up "
                        "time and memory per robot)")
    parser.add_argument("--progress-interval", type=flags.positive, default=1.0,
                        metavar="SECONDS",
                        help="wall seconds between progress lines")
    # a split fleet: this host runs part of it and joins the rest (nhfleet.split)
    parser.add_argument("--only", default=None, metavar="ROLES",
                        help="run only these of router,emulator,recorder,agents here "
                        "(comma-separated); the others run elsewhere, reached via --connect")
    parser.add_argument("--robots", default=None, metavar="LIST",
                        help="run only these robots' agents here, e.g. 1-50 or 1-3,7 "
                        "(alone: --only agents)")
    parser.add_argument("--mesh", action="append", default=None, metavar="ENDPOINT",
                        type=flags.endpoint,
                        help="the router started here also connects to this router "
                        "(repeatable): one router per site, meshed")


def _prepare(args: argparse.Namespace, scenario: Scenario, rc: RuntimeConfig, out: Path,
             records: bool) -> None:
    """Everything checked before a process starts, beyond the configuration's own fields:
    the Zenoh configuration file as Zenoh reads it, and the run directory (an earlier run's
    refused unless --force, writable, room for the recording)."""
    if rc.zenoh_config is not None:
        check_config_file(rc.zenoh_config, scenario.source)
    port = getattr(args, "foxglove", None)
    if port is not None:  # the live server binds it once the fleet runs: too late to fail
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
            except OSError as exc:
                raise ConfigError(f"--foxglove {port}: 127.0.0.1:{port} cannot be used "
                                  f"({exc.strerror}); give another port") from None
    prepare_out(out, force=args.force, records=records,
                need_bytes=recording_bytes(scenario.n, rc.steps(scenario.duration)))


def _start_router(fleet: Fleet, plan: RunPlan, timeout: float) -> None:
    """Start the plan's router (if it has one) and wait until the fleet's endpoint answers."""
    router = None
    if plan.router is not None:
        for e in plan.listen:
            require_free(e)
        router = fleet.start(plan.router.name, list(plan.router.argv))
    wait_for_router(plan.connect[0], router, timeout=timeout)


def run(args: argparse.Namespace) -> int:
    """Run the fleet; return 0 if the recording is complete."""
    if getattr(args, "only", None) or getattr(args, "robots", None):
        return run_split(args)  # part of a fleet on this host
    scenario, rc = resolve_run(args)
    if args.restart and rc.clock != "realtime" and load_faults(scenario).on_robot_lost != "wait":
        raise ConfigError("--restart needs --clock realtime, or [faults] on_robot_lost = "
                          "\"wait\" on the lockstep clock (a lockstep fleet otherwise goes "
                          "on without a lost robot, per [faults] on_robot_lost)")
    warn_unproven(scenario, "nhfleet run")
    plan = plan_run(args, scenario, rc)
    # every process of the fleet, and this one, with the fleet's link lease
    os.environ[LEASE_ENV] = str(fleet_lease_ms(scenario.n))
    out = plan.out
    _prepare(args, scenario, rc, out, records=True)
    set_process_title(plan.title)
    fleet = Fleet(out, fork_agents=not getattr(args, "spawn_agents", False))
    say = quiet if args.quiet else say_line
    wall0 = time.time()

    def start_and_watch() -> int:
        fleet.preload_agents(plan.processes)
        _start_router(fleet, plan, 15.0)
        refuse_prefix_in_use(rc.prefix, plan.connect, rc.zenoh_config)
        say(f"nhfleet run: {scenario.name}, {scenario.n} robots, {rc.clock} clock, "
            f"{rc.hold} hold, period {rc.period_s} s, prefix {rc.prefix}, via {plan.connect[0]}")
        fleet.start_all(plan.processes)
        if rc.clock == "realtime":
            yield_cpu()  # after the children are started: they do not inherit it
        keys = Keys(rc.prefix)
        progress = Progress(keys)
        with open_session(list(plan.connect), rc.zenoh_config, one_thread=False,
                          who="nhfleet run") as session:
            subs = [session.declare_subscriber(keys.recorder_status, progress.mail)]
            # the live view (a terminal, no --quiet) and --foxglove; else the plain lines
            from nhfleet.live import open_display

            display = open_display(args, scenario, rc, session, say)
            watch(fleet, plan, progress, display, Restarts(fleet, say), restart=args.restart,
                  realtime=rc.clock == "realtime", duration=scenario.duration,
                  interval=args.progress_interval, say=say, wall0=wall0)
            progress.pump()
            display.close()
            for s in subs:
                s.undeclare()
            recorder = fleet.children["recorder"]
            died = recorder.proc.poll()
            if died is not None and died not in (0, 3):  # 3: it wrote an incomplete run
                say(f"nhfleet run: the recorder exited with code {died}; stopping the fleet "
                    f"(see {fleet.logs / 'recorder.log'})")
        return 0 if recorder.proc.poll() == 0 else 1

    def report(code: int) -> int:
        return report_run(out, fleet.logs, say, time.time() - wall0, rc.time_scale, code)

    return _carry_out(fleet, say, "stopping every process and flushing the recording",
                      start_and_watch, report)


def _carry_out(fleet: Fleet, say: Callable[[str], None], stopping: str,
               start_and_watch: Callable[[], int], report: Callable[[int], int]) -> int:
    """Start and watch the fleet with SIGTERM/SIGHUP caught as Ctrl-C is, stop every process
    in order whatever happens, then report; return the exit code (``128 + signal`` after
    one). ``stopping`` says what an interrupt leads to."""
    interrupted: int | None = None  # the signal that stopped the run
    code = 1
    previous = catch_stop_signals(threading.current_thread() is threading.main_thread())
    try:
        code = start_and_watch()
    except (KeyboardInterrupt, Terminated) as exc:
        interrupted = interrupted_by(exc)
        say(f"nhfleet run: interrupted ({signal.Signals(interrupted).name}); {stopping}")
    except (RuntimeError, ConnectError) as exc:
        print(f"nhfleet run: {exc}", file=sys.stderr, flush=True)
    finally:
        shut_down(fleet, previous)
    try:
        code = report(code)
    finally:
        _restore(previous)
    return code if interrupted is None else 128 + int(interrupted)


def _restore(previous: dict[int, Any]) -> None:
    """Give the stop signals back the handlers they had before the run."""
    for sig, handler in previous.items():
        signal.signal(sig, handler)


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
    those of a whole ``nhfleet run`` (:func:`nhfleet.launcher.plan.plan_run`).

    Each part ends by itself with the fleet: agents and the emulator end at the end of the
    run, the recorder when it has written it, a router (``--exit-after-fleet``) once no
    process of the fleet is left. The part holding the recorder reports the run and returns 0
    if the recording is complete; other parts return 0 if all their processes ended cleanly.
    """
    scenario, rc = resolve_run(args)
    plan = plan_run(args, scenario, rc)
    roles = plan.roles
    os.environ[LEASE_ENV] = str(fleet_lease_ms(scenario.n))  # as a whole run's
    if args.restart:
        raise ConfigError("--restart restarts agents of a whole fleet on one host; it is not "
                          "supported with --only/--robots")
    if "emulator" in roles:
        warn_unproven(scenario, "nhfleet run")
    out = plan.out
    _prepare(args, scenario, rc, out, records="recorder" in roles)
    fleet = Fleet(out, fork_agents=not getattr(args, "spawn_agents", False))
    say = quiet if args.quiet else say_line
    wall0 = time.time()
    here = ", ".join(r if r != "agents" else f"agents {args.robots or 'all'}"
                     for r in ("router", "emulator", "recorder", "agents") if r in roles)

    def start_and_watch() -> int:
        fleet.preload_agents(plan.processes)
        # the other sites start at their own pace: wait for the router as long as for peers
        _start_router(fleet, plan, rc.start_timeout_s)
        say(f"nhfleet run: {scenario.name}, part of a fleet of {scenario.n} robots "
            f"({here}), {rc.clock} clock, prefix {rc.prefix}, via {plan.connect[0]}")
        fleet.start_all(plan.processes)
        keys = Keys(rc.prefix)
        progress = Progress(keys)
        with open_session(list(plan.connect), rc.zenoh_config, one_thread=False,
                          who="nhfleet run") as session:
            sub = session.declare_subscriber(keys.recorder_status, progress.mail)
            watch_part(fleet, progress, duration=scenario.duration,
                       interval=args.progress_interval, say=say, wall0=wall0)
            progress.pump()
            sub.undeclare()
        codes = [c.proc.poll() for c in fleet.children.values()]
        return 0 if all(c in (0, None) for c in codes) else 1

    def report(code: int) -> int:
        if "recorder" in roles:
            return report_run(out, fleet.logs, say, time.time() - wall0, rc.time_scale, code)
        say(f"nhfleet run: this host's part ({here}) ended; wall "
            f"{time.time() - wall0:.1f} s; logs in {fleet.logs}")
        return code

    return _carry_out(fleet, say, "stopping this host's processes", start_and_watch, report)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.launcher``."""
    return process_main("python -m nhfleet.launcher", "Run a networked fleet.",
                        add_arguments, run, argv)
