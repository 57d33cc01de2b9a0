"""Planning a run: which processes this host starts, in which order, with which command lines.

:func:`plan_run` turns the parsed ``nhfleet run`` options, the scenario and the runtime
configuration into a :class:`RunPlan`, a frozen data structure: the router to start (or
none), the endpoints every process connects to, and one :class:`ProcessSpec` per fleet
process (its name, its role in :data:`nhfleet.commands.FLEET`, its command line, and the
command line that restarts it). It starts nothing, opens no session and writes no file;
:mod:`nhfleet.launcher.supervise` carries a plan out.

A whole fleet and a part of one (``--only`` / ``--robots``, :func:`parse_only`) are planned
by the same code, so a split fleet's processes run exactly the command lines of a whole
``nhfleet run``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

from nhfleet.agents.errors import ConfigError
from nhfleet.commands import FLEET, parse_robots
from nhfleet.net.config.runtime import RuntimeConfig, run_arguments_of
from nhfleet.net.config.scenario import Scenario

__all__ = ["ProcessSpec", "RunPlan", "plan_run", "parse_only", "client_endpoint",
           "tcp_address", "SPLIT_ROLES", "RESUMABLE_ROLES"]

#: The parts a fleet splits into (``--only``), in the order they are started.
SPLIT_ROLES: tuple[str, ...] = ("router", "emulator", "recorder", "agents")
#: Roles whose restarted process carries on the running fleet (``--resume``).
RESUMABLE_ROLES: tuple[str, ...] = ("emulator", "recorder", "agent")


def client_endpoint(listen: str) -> str:
    """The endpoint a local client uses to reach a router listening on ``listen``."""
    for wild in ("0.0.0.0", "[::]"):
        listen = listen.replace(f"/{wild}:", "/127.0.0.1:")
    return listen


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/`` or ``tls/`` endpoint, else None."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls") or ":" not in rest:
        return None
    host, _, port = rest.split("#")[0].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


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


@dataclass(frozen=True)
class ProcessSpec:
    """One fleet process of a plan.

    Attributes
    ----------
    name : str
        Its name in the run: ``router``, ``emulator``, ``recorder``, ``agent-<i>``,
        ``bridge-<i>`` (also its log, ``logs/<name>.log``).
    role : str
        Its role in :data:`nhfleet.commands.FLEET`.
    argv : tuple of str
        Its command line after the interpreter (``-m <module> ...``).
    resume_argv : tuple of str or None
        The command line of its restart, carrying on the running fleet (``--resume``; the
        router's own, on the same endpoints); None if it has none.
    """

    name: str
    role: str
    argv: tuple[str, ...]
    resume_argv: tuple[str, ...] | None = None


@dataclass(frozen=True)
class RunPlan:
    """What one host starts for a run (:func:`plan_run`).

    Attributes
    ----------
    out : Path
        The run directory.
    roles : frozenset of str
        The parts of the fleet run here (:data:`SPLIT_ROLES`; all of them for a whole run).
    robots : tuple of int
        The robots whose agents (and bridges) run here.
    connect : tuple of str
        Where every process of the fleet, and the launcher, connects.
    listen : tuple of str
        Where the router started here listens (empty: no router here).
    router : ProcessSpec or None
        The router to start first, or None (``--no-router``, or it runs elsewhere).
    processes : tuple of ProcessSpec
        The rest, in the order they are started: emulator, recorder, agents, bridges.
    title : str
        What ``ps`` shows for the launcher.
    split : bool
        Part of a fleet (``--only`` / ``--robots``): the other parts run elsewhere.
    """

    out: Path
    roles: frozenset[str]
    robots: tuple[int, ...]
    connect: tuple[str, ...]
    listen: tuple[str, ...]
    router: ProcessSpec | None
    processes: tuple[ProcessSpec, ...] = field(default_factory=tuple)
    title: str = ""
    split: bool = False

    def spec(self, name: str) -> ProcessSpec:
        """The process named ``name`` (the router included)."""
        for p in (self.router, *self.processes):
            if p is not None and p.name == name:
                return p
        raise KeyError(name)


def _spec(name: str, role: str, argv: list[str]) -> ProcessSpec:
    if role == "router":  # it holds no state: started again on the same endpoints
        return ProcessSpec(name, role, tuple(argv), tuple(argv))
    resume = (*argv, "--resume") if role in RESUMABLE_ROLES else None
    return ProcessSpec(name, role, tuple(argv), resume)


def plan_run(args: argparse.Namespace, scenario: Scenario, rc: RuntimeConfig) -> RunPlan:
    """The processes of ``nhfleet run`` on this host, with their command lines.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options of ``nhfleet run`` (:func:`nhfleet.launcher.add_arguments`).
    scenario : Scenario
        The resolved scenario.
    rc : RuntimeConfig
        Its runtime configuration (``--connect``, ``--listen``, security, prefix).

    Returns
    -------
    RunPlan

    Raises
    ------
    ConfigError
        A bad ``--only`` / ``--robots``, or ``[[bridge]]`` tables on the lockstep clock.
    """
    from nhfleet.net.config.bridge import load_bridges
    from nhfleet.net.config.faults import CHECKPOINT_DIR, load_faults

    only, robots_text = getattr(args, "only", None), getattr(args, "robots", None)
    split = bool(only or robots_text)
    roles = parse_only(only, robots_text) if split else set(SPLIT_ROLES)
    try:
        robots = parse_robots(robots_text, scenario.n) if robots_text else \
            list(range(1, scenario.n + 1))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    no_router = bool(getattr(args, "no_router", False))
    router_here = "router" in roles and not no_router
    listen = list(rc.listen) if router_here else []  # --listen or [runtime] listen
    # the processes reach the router started here on its local address, else --connect
    connect = [client_endpoint(e) for e in listen] if router_here and not args.connect \
        else list(rc.connect)
    child_args = argparse.Namespace(**vars(args))
    child_args.connect = connect
    child_args.prefix = rc.prefix
    common = run_arguments_of(child_args)
    router = None
    if router_here:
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
        router = _spec("router", "router", rargs)
    secured = bool(rc.security_dir)  # each connects as its own identity
    procs: list[ProcessSpec] = []
    if "emulator" in roles:
        procs.append(_spec("emulator", "emulator", [
            "-m", FLEET["emulator"].module, *common,
            *(["--identity", "emulator"] if secured else [])]))
    if "recorder" in roles:
        procs.append(_spec("recorder", "recorder", [
            "-m", FLEET["recorder"].module, *common, "--out", str(Path(args.out)),
            *(["--identity", "recorder"] if secured else [])]))
    if "agents" in roles:
        # on_robot_lost = "wait": each agent checkpoints its state at every round in the
        # run directory, where its restart (--resume) takes it back from
        ckpt = ["--checkpoint", str(Path(args.out) / CHECKPOINT_DIR)] \
            if rc.clock == "lockstep" and load_faults(scenario).on_robot_lost == "wait" else []
        for i in robots:
            procs.append(_spec(f"agent-{i}", "agent",
                               ["-m", FLEET["agent"].module, *common, "--robot", str(i),
                                *ckpt]))
        bridges = load_bridges(scenario)
        if bridges and rc.clock != "realtime":
            raise ConfigError("[[bridge]] tables drive vehicles on the wall clock: run with "
                              "--clock realtime (or [runtime] clock = \"realtime\")")
        # a vehicle's MAVLink bridge runs beside its agent, with its .tlog in the run dir
        for b in bridges:
            if b.robot in robots:
                procs.append(_spec(f"bridge-{b.robot}", "bridge", [
                    "-m", FLEET["bridge"].module, *common, "--robot", str(b.robot),
                    "--tlog", str(Path(args.out) / f"bridge-{b.robot}.tlog")]))
    # what ps and top show: the scenario, the fleet's prefix, the router's endpoint
    title = " ".join(["nhfleet run", scenario.name, rc.prefix, *(listen or connect)])
    return RunPlan(Path(args.out), frozenset(roles), tuple(robots), tuple(connect),
                   tuple(listen), router, tuple(procs), title, split)
