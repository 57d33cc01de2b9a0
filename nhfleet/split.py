"""Part of a fleet on this host: ``nhfleet run CONFIG --only ROLES`` / ``--robots LIST``.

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

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from agents.errors import ConfigError
from net.config.runtime import resolve_run, run_arguments_of
from net.config.scenario import warn_unproven
from net.session import zenoh_config
from net.wire import Keys
from nhfleet.commands import FLEET
from nhfleet.compose import parse_robots
from nhfleet.launcher import (
    STOP_SIGNALS,
    Fleet,
    _note_signal,
    _Progress,
    _quiet,
    _raise_terminated,
    _report_run,
    _require_free,
    _say,
    _Terminated,
    _wait_for_router,
    client_endpoint,
)
from nhfleet.runfiles import RECORDING_DB

__all__ = ["ROLES", "parse_only", "run_split"]

#: The parts a fleet splits into, in the order they are started.
ROLES: tuple[str, ...] = ("router", "emulator", "recorder", "agents")


def parse_only(text: str | None, robots: str | None) -> set[str]:
    """The roles of ``--only`` (``--robots`` alone means agents only)."""
    if not text:
        return {"agents"} if robots else set(ROLES)
    roles = {r.strip() for r in text.split(",") if r.strip()}
    unknown = roles - set(ROLES)
    if unknown or not roles:
        raise ConfigError(f"--only {text!r}: use a comma-separated subset of "
                          f"{','.join(ROLES)}")
    if robots and "agents" not in roles:
        raise ConfigError("--robots names agents to run here: add agents to --only")
    return roles


def run_split(args: argparse.Namespace) -> int:
    """Run the roles of ``--only`` / ``--robots`` here until the fleet ends."""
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
                     for r in ROLES if r in roles)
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
        try:
            fleet.stop_all()
        except (KeyboardInterrupt, _Terminated):
            for c in fleet.children.values():
                c.signal(signal.SIGKILL)
        for sig in previous:
            signal.signal(sig, _note_signal)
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
