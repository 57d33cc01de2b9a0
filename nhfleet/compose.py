"""A docker-compose file for a fleet: one container per process, Zenoh between them.

``nhfleet compose CONFIG --out FILE`` writes a Compose file (JSON, which Compose reads as
YAML) with a ``router`` service, the ``emulator``, the ``recorder`` and one ``agent-i``
service per robot, all from the image built by ``docker/Dockerfile``. Every service runs an
``nhfleet`` sub-command that is startable on its own given an endpoint, exactly what
``nhfleet run`` starts as local processes, so a fleet splits across hosts by giving each
host the services it runs (``--services``, ``--robots``) and the router's address
(``--connect``).

With ``--secure DIR`` (or ``[runtime] security_dir``) the directory is mounted read-only at
``/fleet/secure`` in every service, the router listens on ``tls/0.0.0.0:7447`` with it and
every process connects to ``tls/router:7447`` as its own identity; the certificates must
name the router's host (``nhfleet secure init ... --host router``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from agents.errors import ConfigError
from net.config.runtime import (
    add_run_arguments,
    read_security_manifest,
    resolve_run,
    run_arguments_of,
    secure_endpoint,
)
from nhfleet.commands import FLEET

__all__ = ["compose_file", "add_arguments", "run", "parse_robots"]

#: Where every service sees the scenario file (mounted read-only from the host).
SCENARIO_IN_CONTAINER = "/fleet/scenario.toml"
#: Port the router listens on inside the compose network.
ROUTER_PORT = 7447
#: Where every service sees the security directory of ``--secure`` (read-only).
SECURE_IN_CONTAINER = "/fleet/secure"
#: The router's host name inside the compose network.
ROUTER_HOST = "router"


def parse_robots(text: str, n: int) -> list[int]:
    """Robot numbers from ``"1-3,7"`` style text, each checked against 1..N."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--robots {text!r}: use numbers and ranges like 1-3,7") from None
        if not 1 <= first <= last <= n:
            raise ValueError(f"--robots {text!r}: robots are numbered 1..{n}")
        out.extend(range(first, last + 1))
    return sorted(set(out))


def compose_file(
    args: argparse.Namespace, image: str, services: set[str], robots: list[int] | None,
    out: Path,
) -> dict[str, Any]:
    """The Compose document for the fleet of ``args`` (the shared run options), to be
    written at ``out`` (host paths in volumes are relative to it)."""
    scenario, rc = resolve_run(args)

    def host_path(path: str | Path) -> str:
        resolved = Path(path).resolve()
        try:
            return "./" + str(resolved.relative_to(out.resolve().parent))
        except ValueError:
            return str(resolved)

    connect = list(args.connect) if args.connect else [f"tcp/{ROUTER_HOST}:{ROUTER_PORT}"]
    shared = argparse.Namespace(**vars(args))
    shared.connect = connect
    shared.prefix = rc.prefix
    mounts = [f"{host_path(args.config)}:{SCENARIO_IN_CONTAINER}:ro"]
    secure: list[str] = []
    if rc.security_dir:
        hosts = read_security_manifest(rc.security_dir).get("hosts", [])
        if ROUTER_HOST not in hosts and not args.connect:
            raise ConfigError(
                f"[runtime] security_dir: the certificates of {rc.security_dir} do not name "
                f"the host {ROUTER_HOST!r} that the services connect to; write them with "
                f"`nhfleet secure init CONFIG --out DIR --host {ROUTER_HOST}`")
        shared.connect = [secure_endpoint(e) for e in connect]
        shared.secure = SECURE_IN_CONTAINER
        shared.zenoh_config = None
        mounts.append(f"{host_path(rc.security_dir)}:{SECURE_IN_CONTAINER}:ro")
        secure = ["--secure", SECURE_IN_CONTAINER]
    common = run_arguments_of(shared)
    common[0] = SCENARIO_IN_CONTAINER  # run_arguments_of gives the host path
    if secure:  # run_arguments_of resolves paths on this host
        common[common.index("--secure") + 1] = SECURE_IN_CONTAINER

    def service(command: list[str], volumes: tuple[str, ...] = (), **extra: Any) -> dict:
        return {"image": image, "command": ["nhfleet", *command], "init": True,
                "restart": "no", "volumes": [*mounts, *volumes], **extra}

    doc: dict[str, Any] = {"name": f"nhfleet-{scenario.name}", "services": {}}
    svc = doc["services"]
    deps = {"router": {"condition": "service_started"}} if "router" in services else {}
    if "router" in services:
        proto = "tls" if secure else "tcp"
        svc["router"] = service([FLEET["router"].name, "--listen",
                                 f"{proto}/0.0.0.0:{ROUTER_PORT}", *secure],
                                ports=[f"{ROUTER_PORT}:{ROUTER_PORT}"])
    if "emulator" in services:
        svc["emulator"] = service([FLEET["emulator"].name, *common], depends_on=deps)
    if "recorder" in services:
        svc["recorder"] = service([FLEET["recorder"].name, *common, "--out", "/runs/out"],
                                  depends_on=deps, volumes=("./runs:/runs",))
    if "agents" in services:
        for i in robots or range(1, scenario.n + 1):
            svc[f"agent-{i}"] = service([FLEET["agent"].name, *common, "--robot", str(i)],
                                        depends_on=deps)
    return doc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet compose``."""
    add_run_arguments(parser)
    parser.add_argument("--out", required=True, metavar="FILE", help="Compose file to write")
    parser.add_argument("--image", default="nhfleet:latest",
                        help="image built from docker/Dockerfile (default nhfleet:latest)")
    parser.add_argument("--services", default="router,emulator,recorder,agents",
                        help="comma-separated subset of router,emulator,recorder,agents "
                        "(split a fleet across hosts)")
    parser.add_argument("--robots", default=None,
                        help="the agents this file runs, e.g. 1-50 (default: all)")


def run(args: argparse.Namespace) -> int:
    """Write the Compose file."""
    services = {s.strip() for s in args.services.split(",") if s.strip()}
    unknown = services - {"router", "emulator", "recorder", "agents"}
    if unknown:
        raise SystemExit(f"nhfleet compose: unknown --services {sorted(unknown)}")
    scenario, _ = resolve_run(args)
    robots = parse_robots(args.robots, scenario.n) if args.robots else None
    doc = compose_file(args, args.image, services, robots, Path(args.out))
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}: {len(doc['services'])} services; build the image with "
          "`docker build -f docker/Dockerfile -t nhfleet:latest .`, then "
          f"`docker compose -f {args.out} up`")
    return 0
