"""A Docker Compose file for a fleet: one container per process, Zenoh between them.

``nhfleet compose CONFIG --out FILE [--up]`` writes a Compose file (JSON, which Compose reads
as YAML) with a ``router`` service, the ``emulator``, the ``recorder``, one ``agent-i``
service per robot and one ``bridge-i`` per ``[[bridge]]`` table (beside its agent: the
vehicle's link mapped into the container by :func:`bridge_link`), all from the image of
``docker/Dockerfile``. Every service runs the
``nhfleet`` sub-command that ``nhfleet run`` starts as a local process, with the same
arguments (:data:`nhfleet.commands.FLEET`), so a fleet splits across hosts by giving each
host the services it runs (``--services``, ``--robots``) and the router's address
(``--connect``).

What the file guarantees:

* **It ends by itself**, with the recorder's status: agents and the emulator end at the end
  of the run, the recorder once it has written it, and the router (``--exit-after-fleet``)
  when no process of the fleet is left, so ``docker compose -f FILE up`` returns;
  ``nhfleet compose --up`` runs it detached, waits for the recorder, returns its status
  (0: complete recording) and prints where the run landed.
* **Health-checked start-up**: the router has a health check (its port accepts TCP) and
  every other service waits for ``service_healthy``; a Zenoh client that starts first
  would die with ``Unable to connect``.
* **No pulls**: ``pull_policy: never``; from a checkout the first service has a ``build:``
  section (``docker/Dockerfile``), so a missing image is built, never fetched.
* **Ports only where a split needs them**: a file with the whole fleet publishes nothing
  (two fleets, or a host ``nhfleet run``, live side by side); a file holding the router but
  not every service publishes its port (``--publish``, default ``7447`` on every interface).
* **One run, one directory and one project**: the recorder writes to ``--run-dir`` (default
  ``runs/<scenario>-<clock>-<stamp>`` beside the file) and the project is named after that
  run, so files never overwrite each other's recording nor share containers or networks.
  Writing the file creates nothing: at ``up`` Docker makes the directory and a one-shot
  ``run-dir`` service (root, no network) hands it to the services' user before the recorder
  and the bridges start.
* **Zenoh configuration and security directory mounted** read-only into every service,
  the router included (``/fleet/zenoh.json5``, ``/fleet/secure``).
* **Non-root**: the image's user ``nhfleet`` (uid 10001), or the invoking user's uid:gid
  when that is not root, so the recording belongs to them; with ``--secure DIR`` the owner
  of ``DIR`` (its keys are mode 0600), with a warning if that is root.
* ``init: true`` (a signal reaches the process, not a PID 1 that ignores it); the realtime
  emulator may take ``SCHED_FIFO`` (``cap_add: SYS_NICE``; as the container's root, the one
  service that is, since Docker gives added capabilities to root only; ``--no-sched-fifo``
  keeps it non-root); the recorder's stop grace period exceeds its own wait for the
  emulator's final statistics.

With ``--secure DIR`` (or ``[runtime] security_dir``) the directory is mounted read-only at
``/fleet/secure`` in every service, the router listens on ``tls/0.0.0.0:7447`` with it and
every process connects to ``tls/router:7447`` as its own identity; the certificates must
name the router's host (``nhfleet secure init ... --host router``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from nhfleet.agents.errors import ConfigError
from nhfleet.commands import FLEET, parse_robots
from nhfleet.net.config import flags
from nhfleet.net.config.bridge import load_bridges
from nhfleet.net.config.runtime import (
    add_run_arguments,
    read_security_manifest,
    resolve_run,
    run_arguments_of,
    secure_endpoint,
)
from nhfleet.net.config.scenario import resolve_scenario_path

__all__ = [
    "compose_file",
    "bridge_link",
    "add_arguments",
    "run",
    "parse_robots",
    "run_stack",
    "wait_exited",
    "SCENARIO_IN_CONTAINER",
    "RUN_IN_CONTAINER",
    "ZENOH_CONFIG_IN_CONTAINER",
    "SECURE_IN_CONTAINER",
    "IMAGE_UID",
    "RECORDER_STOP_GRACE_S",
    "RUN_DIR_SERVICE",
]

#: Where every service sees the scenario file (mounted read-only from the host).
SCENARIO_IN_CONTAINER = "/fleet/scenario.toml"
#: Where the recorder writes the run (the host's run directory, mounted read-write).
RUN_IN_CONTAINER = "/fleet/run"
#: Where every service sees the ``--zenoh-config`` file (read-only).
ZENOH_CONFIG_IN_CONTAINER = "/fleet/zenoh.json5"
#: Port the router listens on inside the compose network.
ROUTER_PORT = 7447
#: Where every service sees the security directory of ``--secure`` (read-only).
SECURE_IN_CONTAINER = "/fleet/secure"
#: The router's host name inside the compose network.
ROUTER_HOST = "router"
#: The Docker host's name inside a bridge's container (``host-gateway``).
DOCKER_HOST_NAME = "host.docker.internal"
#: pymavlink links a bridge's container can carry (besides a serial device).
_CONTAINER_PROTOCOLS = ("tcp", "tcpin", "udp", "udpin", "udpout")
#: The image's non-root user (docker/Dockerfile).
IMAGE_UID = 10001
#: Docker's stop timeout for the recorder, s: above the recorder's own wait for the
#: emulator's final statistics (``nhfleet.recorder.STATS_TIMEOUT_S``, 10 s), so a stop
#: lets it write the run instead of killing it at Docker's default 10 s.
RECORDER_STOP_GRACE_S = 25
#: The health check of docker/Dockerfile, run every second while the fleet starts.
HEALTHCHECK = {"test": ["CMD", "python3", "/opt/nhfleet/healthcheck.py"],
               "interval": "1s", "timeout": "3s", "retries": 60, "start_period": "2s"}
#: Where the Dockerfile is, relative to a checkout (``build:`` only when it exists).
_REPO = Path(__file__).resolve().parents[1]
_SERVICES = ("router", "emulator", "recorder", "agents")
#: The one-shot service that makes the run directory the services' own (:func:`compose_file`).
RUN_DIR_SERVICE = "run-dir"


def _slug(text: str) -> str:
    """``text`` as a Compose project name chunk: lower-case letters, digits, '-'."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "fleet"


def _stamp() -> str:
    """A run's stamp: UTC time and 4 random hex digits (two files in one second differ)."""
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(2)


def compose_file(
    args: argparse.Namespace, image: str, services: set[str], robots: list[int] | None,
    out: Path, run_dir: Path | None = None, project: str | None = None,
    publish: str | None = None, build: bool = True, user: str | None = None,
    sched_fifo: bool = True, cpu_rt_runtime_us: int | None = None,
) -> dict[str, Any]:
    """The Compose document for the fleet of ``args`` (the shared run options).

    Parameters
    ----------
    args : argparse.Namespace
        The shared run options (:func:`nhfleet.net.config.runtime.add_run_arguments`).
    image : str
        The image every service runs.
    services : set of str
        Which of router, emulator, recorder, agents this file runs.
    robots : list of int or None
        The agents this file runs (None: all).
    out : Path
        Where the file will be written (host paths in volumes are relative to it).
    run_dir : Path, optional
        The recorder's host directory (default ``runs/<scenario>-<clock>-<stamp>``).
    project : str, optional
        The Compose project name (default ``nhfleet-<scenario>-<clock>-<stamp>``).
    publish : str, optional
        ``[ADDR:]PORT`` to publish the router's port on, ``"none"`` for none; default:
        ``7447`` if the file holds the router but not every service, else none.
    build : bool
        Give the first service a ``build:`` section when ``docker/Dockerfile`` is there.
    user : str, optional
        ``uid:gid`` the services run as (default: the image's user).
    sched_fifo : bool
        Realtime clock: let the emulator take ``SCHED_FIFO`` (``CAP_SYS_NICE``, as the
        container's root); False keeps it as non-root as the others, at normal priority.
    cpu_rt_runtime_us : int, optional
        Realtime clock: the emulator container's real-time budget per second, µs, where
        the kernel has real-time group scheduling (cgroup v1): without one ``SCHED_FIFO``
        is refused there and the emulator falls back to ``nice -5``.
    """
    scenario, rc = resolve_run(args)
    bridges = load_bridges(scenario)
    if bridges and rc.clock != "realtime":
        raise ConfigError("[[bridge]] tables drive vehicles on the wall clock: write the "
                          "file with --clock realtime (or [runtime] clock = \"realtime\")")
    base = out.resolve().parent

    def host_path(path: str | Path) -> str:
        resolved = Path(path).resolve()
        try:
            return "./" + str(resolved.relative_to(base))
        except ValueError:
            return str(resolved)

    stamp = _stamp()
    name = f"{_slug(scenario.name)}-{rc.clock}-{stamp}"
    run_dir = run_dir if run_dir is not None else base / "runs" / name
    project = _slug(project) if project else f"nhfleet-{name}"
    connect = list(args.connect) if args.connect else [f"tcp/{ROUTER_HOST}:{ROUTER_PORT}"]
    shared = argparse.Namespace(**vars(args))
    shared.connect = connect
    shared.prefix = rc.prefix
    mounts = [f"{host_path(str(resolve_scenario_path(args.config)))}:{SCENARIO_IN_CONTAINER}:ro"]
    secure: list[str] = []
    router_conf: list[str] = []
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
        router_conf = secure
    elif rc.zenoh_config:
        # the host path means nothing in a container: mount the file, in every service
        if not Path(rc.zenoh_config).is_file():
            raise ConfigError(f"--zenoh-config: {rc.zenoh_config} is not a file")
        mounts.append(f"{host_path(rc.zenoh_config)}:{ZENOH_CONFIG_IN_CONTAINER}:ro")
        shared.zenoh_config = ZENOH_CONFIG_IN_CONTAINER
        router_conf = ["--zenoh-config", ZENOH_CONFIG_IN_CONTAINER]
    common = run_arguments_of(shared)
    common[0] = SCENARIO_IN_CONTAINER  # run_arguments_of gives the host path
    if secure:  # run_arguments_of resolves paths on this host
        common[common.index("--secure") + 1] = SECURE_IN_CONTAINER
    if rc.zenoh_config and not secure:
        common[common.index("--zenoh-config") + 1] = ZENOH_CONFIG_IN_CONTAINER

    dockerfile = _REPO / "docker" / "Dockerfile"
    # the build arguments come from the environment of `docker compose` (its interpolation):
    # NHFLEET_BASE_IMAGE for a base other than the official image (offline: a local one),
    # EXTRA_CA_CERTS for a proxy's CA; both unset, the Dockerfile's defaults
    build_section = ({"context": host_path(_REPO),
                      "dockerfile": str(dockerfile.relative_to(_REPO)),
                      "args": {"BASE_IMAGE": "${NHFLEET_BASE_IMAGE:-python:3.11-slim}",
                               "EXTRA_CA_CERTS": "${EXTRA_CA_CERTS:-}"}}
                     if build and dockerfile.is_file() else None)

    def service(command: list[str], volumes: tuple[str, ...] = (), **extra: Any) -> dict:
        svc: dict[str, Any] = {"image": image, "pull_policy": "never", "command": command,
                               "init": True, "restart": "no",
                               "volumes": [*mounts, *volumes], **extra}
        if user:
            svc["user"] = user
        return svc

    doc: dict[str, Any] = {"name": project, "services": {}}
    svc = doc["services"]
    deps = {"router": {"condition": "service_healthy"}} if "router" in services else {}
    if "router" in services:
        proto = "tls" if secure else "tcp"
        rcmd = [FLEET["router"].name, "--listen", f"{proto}/0.0.0.0:{ROUTER_PORT}",
                *router_conf, "--exit-after-fleet", rc.prefix]
        split = services != set(_SERVICES) or (robots is not None
                                                and len(robots) < scenario.n)
        if publish is None:
            publish = str(ROUTER_PORT) if split else "none"
        extra: dict[str, Any] = {"healthcheck": HEALTHCHECK}
        if publish != "none":
            extra["ports"] = [f"{publish}:{ROUTER_PORT}"]
        svc["router"] = service(rcmd, **extra)
    if "emulator" in services:
        emu: dict[str, Any] = {}
        if rc.clock == "realtime" and sched_fifo:
            # SCHED_FIFO needs CAP_SYS_NICE in the process, and Docker (20.10) gives added
            # capabilities to root only; an rtprio ulimit would do for a non-root user but
            # needs CAP_SYS_RESOURCE in dockerd, which many hosts (VMs, CI) lack. So the
            # realtime emulator, which writes nothing and mounts only read-only files, runs
            # as the container's root with that one extra capability
            emu = {"cap_add": ["SYS_NICE"], "user": "0:0"}
            if cpu_rt_runtime_us:
                # cgroup v1 with real-time group scheduling gives a container no real-time
                # time at all: SCHED_FIFO fails unless the container gets a budget (and
                # dockerd one to share out, `dockerd --cpu-rt-runtime=...`)
                emu.update(cpu_rt_runtime=int(cpu_rt_runtime_us), cpu_rt_period=1_000_000)
        svc["emulator"] = service([FLEET["emulator"].name, *common], depends_on=deps)
        svc["emulator"].update(emu)
    if "recorder" in services:
        svc["recorder"] = service(
            [FLEET["recorder"].name, *common, "--out", RUN_IN_CONTAINER],
            depends_on=deps, volumes=(f"{host_path(run_dir)}:{RUN_IN_CONTAINER}",),
            stop_grace_period=f"{RECORDER_STOP_GRACE_S}s")
    if "agents" in services:
        for i in robots or range(1, scenario.n + 1):
            svc[f"agent-{i}"] = service([FLEET["agent"].name, *common, "--robot", str(i)],
                                        depends_on=deps)
        for b in bridges:  # a vehicle's bridge goes with its agent
            if robots is not None and b.robot not in robots:
                continue
            conn, link = bridge_link(b.mavlink)
            volumes = [f"{host_path(run_dir)}:{RUN_IN_CONTAINER}"]
            key: list[str] = []
            if b.signing_key:
                key_in = f"/fleet/bridge-{b.robot}.key"
                volumes.append(f"{host_path(b.signing_key)}:{key_in}:ro")
                key = ["--signing-key", key_in]
            svc[f"bridge-{b.robot}"] = service(
                [FLEET["bridge"].name, *common, "--robot", str(b.robot), "--mavlink", conn,
                 *key, "--tlog", f"{RUN_IN_CONTAINER}/bridge-{b.robot}.tlog"],
                volumes=tuple(volumes), depends_on=deps, **link)
    writers = [name for name in svc if name == "recorder" or name.startswith("bridge-")]
    if writers:  # the run directory: made at `up`, by Docker, then given to the services
        svc[RUN_DIR_SERVICE] = _run_dir_service(image, host_path(run_dir), user)
        for name in writers:
            svc[name]["depends_on"] = {**svc[name].get("depends_on", {}), RUN_DIR_SERVICE: {
                "condition": "service_completed_successfully"}}
    if build_section and svc:
        next(iter(svc.values()))["build"] = build_section
    doc["x-nhfleet"] = {"run_dir": str(run_dir.resolve()), "prefix": rc.prefix,
                        "clock": rc.clock, "time_scale": rc.time_scale,
                        "duration_s": scenario.duration}
    return doc


def bridge_link(mavlink: str) -> tuple[str, dict[str, Any]]:
    """A ``[[bridge]]`` table's pymavlink connection string as its container sees it, and
    what the service needs to reach the vehicle.

    * a serial device (``/dev/ttyUSB0[,BAUD]``): passed in (``devices``), with the group
      that owns it on this host, so the container's non-root user may open it;
    * ``udpin:`` / ``udp:`` / ``tcpin:`` (the vehicle or a GCS sends to the bridge): the
      container listens on every interface and the port is published on the host, on the
      address the table names (``127.0.0.1``: loopback only);
    * ``tcp:`` / ``udpout:`` to this host (``localhost``, ``127.*``): that is the container
      itself inside it, so it goes to ``host.docker.internal`` (the host's gateway address;
      the vehicle or SITL must listen where the containers reach it, e.g. ``0.0.0.0``); to
      another host: unchanged;
    * anything else (``udpbcast:``: a broadcast never leaves the compose network) is
      refused.

    Raises
    ------
    ConfigError
        For a string of none of these forms, naming the field.
    """
    if mavlink.startswith("/dev/"):
        device = mavlink.split(",", 1)[0]
        link: dict[str, Any] = {"devices": [f"{device}:{device}"]}
        try:
            link["group_add"] = [str(os.stat(device).st_gid)]
        except OSError:
            link["group_add"] = ["dialout"]  # not on this host (yet): the usual owner
        return mavlink, link
    proto, _, rest = mavlink.partition(":")
    host, _, port = rest.rpartition(":")
    if not (proto and host and port.isdigit()) or ":" in host:
        raise ConfigError(f"[[bridge]] mavlink: {mavlink!r} is not a serial device or a "
                          "pymavlink PROTO:HOST:PORT string with an IPv4 address or a host "
                          "name (udpin:0.0.0.0:14550, tcp:192.168.1.10:5760, ...)")
    if proto == "udpbcast" or proto not in _CONTAINER_PROTOCOLS:
        raise ConfigError(
            f"[[bridge]] mavlink: {mavlink!r}: {proto}: is not a link a container on the "
            f"fleet's network can carry (it takes {', '.join(_CONTAINER_PROTOCOLS)}: or a "
            "serial device; a broadcast never leaves that network): run this robot and its "
            "bridge on the vehicle's host, `nhfleet run CONFIG --robots I --connect ...`")
    if proto in ("udpin", "udp", "tcpin"):
        transport = "tcp" if proto == "tcpin" else "udp"
        addr = "127.0.0.1" if host == "localhost" else host
        bind = "" if addr == "0.0.0.0" else f"{addr}:"
        return f"{proto}:0.0.0.0:{port}", {"ports": [f"{bind}{port}:{port}/{transport}"]}
    if host == "localhost" or host.startswith("127."):
        return (f"{proto}:{DOCKER_HOST_NAME}:{port}",
                {"extra_hosts": [f"{DOCKER_HOST_NAME}:host-gateway"]})
    return mavlink, {}


def _run_dir_service(image: str, host_dir: str, user: str | None) -> dict[str, Any]:
    """The one-shot service that hands the run directory to the services' user.

    Docker creates a bind mount's missing host directory, as root; this service (root, no
    network) gives it to the user the recorder and the bridges run as, before they start
    (``service_completed_successfully``). So ``nhfleet compose`` creates nothing on the host
    (no empty ``runs/...`` folder per call) and a plain ``docker compose up`` still works.
    """
    uid, _, gid = (user or f"{IMAGE_UID}:{IMAGE_UID}").partition(":")
    chown = f"import os; os.chown({RUN_IN_CONTAINER!r}, {int(uid)}, {int(gid or uid)})"
    return {"image": image, "pull_policy": "never", "restart": "no", "user": "0:0",
            "network_mode": "none", "entrypoint": ["python3", "-c", chown],
            "volumes": [f"{host_dir}:{RUN_IN_CONTAINER}"]}


def _prepare_run_dir(run_dir: Path, user: str | None) -> None:
    """Create the run directory before Docker would (as root), writable for the services."""
    run_dir.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0:  # the services' user (the image's by default) writes the recording
        uid, _, gid = (user or f"{IMAGE_UID}:{IMAGE_UID}").partition(":")
        os.chown(run_dir, int(uid), int(gid or uid))


def _publish(text: str) -> str:
    """``--publish``: ``none``, ``PORT`` or ``ADDR:PORT`` (the port 1..65535)."""
    if text == "none":
        return text
    addr, _, port = text.rpartition(":")
    flags.port(port)  # an argparse.ArgumentTypeError names what is wrong
    if _ and not addr:
        raise argparse.ArgumentTypeError(f"{text!r}: give PORT, ADDR:PORT or none")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet compose``."""
    add_run_arguments(parser)
    parser.add_argument("--out", required=True, metavar="FILE", type=flags.out_file(),
                        help="Compose file to write")
    parser.add_argument("--image", default="nhfleet:latest",
                        help="image built from docker/Dockerfile (default nhfleet:latest)")
    parser.add_argument("--services", default="router,emulator,recorder,agents",
                        help="comma-separated subset of router,emulator,recorder,agents "
                        "(split a fleet across hosts)")
    parser.add_argument("--robots", default=None,
                        help="the agents this file runs, e.g. 1-50 (default: all)")
    parser.add_argument("--run-dir", default=None, metavar="DIR", type=flags.out_dir,
                        help="where the recorder writes the run (default "
                        "runs/<scenario>-<clock>-<stamp> beside the file)")
    parser.add_argument("--project", default=None,
                        help="Compose project name (default nhfleet-<scenario>-<clock>-<stamp>)")
    parser.add_argument("--publish", default=None, metavar="[ADDR:]PORT", type=_publish,
                        help="publish the router's port on the host there, or 'none' "
                        "(default: 7447 for a file with the router but not the whole fleet, "
                        "else none)")
    parser.add_argument("--no-sched-fifo", action="store_true",
                        help="realtime: run the emulator as non-root too, without SCHED_FIFO")
    parser.add_argument("--cpu-rt-runtime", type=flags.integer(1, 1_000_000), default=None,
                        metavar="US",
                        help="realtime: the emulator's real-time budget per second (µs), "
                        "for SCHED_FIFO on cgroup-v1 hosts; dockerd needs --cpu-rt-runtime")
    parser.add_argument("--no-build", action="store_true",
                        help="no build: section (the image must exist; it is never pulled)")
    parser.add_argument("--up", action="store_true",
                        help="run the file: up, wait for the recorder, down; exit with the "
                        "recorder's status and print where the run landed")


def _docker_compose(path: Path, *args: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["docker", "compose", "-f", str(path), *args], text=True,
                          stdin=subprocess.DEVNULL, **kw)


def _states(path: Path) -> dict[str, tuple[str, int]]:
    """``{service: (state, exit code)}`` of a project's containers, running or exited."""
    res = _docker_compose(path, "ps", "-a", "--format", "json", capture_output=True)
    text = res.stdout.strip()
    if res.returncode != 0 or not text:
        return {}
    # one JSON object per line (Compose >= 2.21) or one array (older v2)
    rows = json.loads(text) if text.startswith("[") else [json.loads(ln) for ln in
                                                          text.splitlines() if ln.strip()]
    return {r["Service"]: (str(r.get("State", "")), int(r.get("ExitCode", 0) or 0))
            for r in rows}


def wait_exited(path: Path, services: list[str], timeout: float | None) -> dict[str, int]:
    """Wait until every one of ``services`` has exited; their exit codes.

    Polls ``docker compose ps -a`` (``docker compose wait`` reports nothing for a container
    that exited before it was called, which a short run's recorder may well have).

    Raises
    ------
    subprocess.TimeoutExpired
        If they have not all exited after ``timeout`` s.
    """
    deadline = math.inf if timeout is None else time.monotonic() + timeout
    while True:
        states = _states(path)
        done = {s: states[s][1] for s in services
                if s in states and states[s][0] in ("exited", "dead")}
        if len(done) == len(services):
            return done
        if time.monotonic() > deadline:
            raise subprocess.TimeoutExpired(f"docker compose -f {path} wait", timeout or 0.0)
        time.sleep(0.5)


def run_stack(path: Path, doc: dict[str, Any], timeout: float | None = None,
              say: Any = print) -> int:
    """``up -d``, wait for the recorder (or every service), keep the logs, ``down``.

    Returns the recorder's exit status (0: complete recording), or the first non-zero
    status of a file without a recorder. The stack's logs go to ``RUN_DIR/logs/compose.log``.
    """
    from nhfleet.launcher import _final_lines, _late_warning  # the launcher's own report
    from nhfleet.runfiles import read_summary

    if shutil.which("docker") is None:
        raise SystemExit("nhfleet compose --up: no docker CLI on PATH")
    meta = doc.get("x-nhfleet", {})
    run_dir = Path(meta.get("run_dir", "."))
    t0 = time.time()
    up = _docker_compose(path, "up", "-d", capture_output=True)
    if up.returncode != 0:
        say(f"nhfleet compose: `docker compose up` failed:\n{up.stderr.strip()}")
        _docker_compose(path, "down", "--remove-orphans", capture_output=True)
        return up.returncode or 1
    t_up = time.time() - t0
    say(f"nhfleet compose: {len(doc['services'])} containers up in {t_up:.1f} s "
        f"(project {doc['name']}); waiting for the run")
    services = list(doc["services"])
    code = 0
    try:
        if "recorder" in doc["services"]:
            code = wait_exited(path, ["recorder"], timeout)["recorder"]
        # the rest end by themselves (the router once the fleet is gone): wait for them
        codes = wait_exited(path, services, 60.0 if "recorder" in services else timeout)
        if "recorder" not in doc["services"]:
            code = next((c for c in codes.values() if c != 0), 0)
    except subprocess.TimeoutExpired:
        say("nhfleet compose: the stack did not end in time; stopping it")
        code = code or 1
    finally:
        logs = _docker_compose(path, "logs", "--no-color", "--timestamps",
                               capture_output=True)
        if run_dir.is_dir():
            (run_dir / "logs").mkdir(exist_ok=True)
            (run_dir / "logs" / "compose.log").write_text(logs.stdout + logs.stderr)
        _docker_compose(path, "down", "--remove-orphans", "--timeout", "30",
                        capture_output=True)
    wall = time.time() - t0
    if (run_dir / "summary.json").is_file():
        summary = read_summary(run_dir)
        lines, _ = _final_lines(summary, run_dir, wall)
        for line in lines:
            say(line)
        warning = _late_warning(summary, float(meta.get("time_scale", 1.0)))
        if warning:
            print(warning.replace("nhfleet run:", "nhfleet compose:"), file=sys.stderr)
    say(f"nhfleet compose: the run landed in {run_dir} (status {code}; logs "
        f"{run_dir / 'logs' / 'compose.log'}; up {t_up:.1f} s, wall {wall:.1f} s)")
    return code


def run(args: argparse.Namespace) -> int:
    """Write the Compose file (and with ``--up`` run it)."""
    services = {s.strip() for s in args.services.split(",") if s.strip()}
    unknown = services - set(_SERVICES)
    if unknown:
        raise SystemExit(f"nhfleet compose: unknown --services {sorted(unknown)}")
    scenario, _ = resolve_run(args)
    try:
        robots = parse_robots(args.robots, scenario.n) if args.robots else None
    except ValueError as exc:
        raise SystemExit(f"nhfleet compose: {exc}") from None
    user = None if os.geteuid() == 0 else f"{os.getuid()}:{os.getgid()}"
    _, rc = resolve_run(args)
    if rc.security_dir:
        # the keys are mode 0600: the services run as the directory's owner to read them
        st = Path(rc.security_dir).stat()
        user = f"{st.st_uid}:{st.st_gid}"
        if st.st_uid == 0:
            print(f"nhfleet compose: warning: {rc.security_dir} belongs to root, so the "
                  "services run as root to read its keys; `chown -R "
                  f"{IMAGE_UID}:{IMAGE_UID} {rc.security_dir}` (or write it as another "
                  "user) runs them as that user", file=sys.stderr)
    out = Path(args.out)
    doc = compose_file(args, args.image, services, robots, out,
                       run_dir=Path(args.run_dir).resolve() if args.run_dir else None,
                       project=args.project, publish=args.publish,
                       build=not args.no_build, user=user,
                       sched_fifo=not args.no_sched_fifo,
                       cpu_rt_runtime_us=args.cpu_rt_runtime)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}: {len(doc['services'])} services, project {doc['name']}, run "
          f"directory {doc['x-nhfleet']['run_dir']}")
    if not args.up:
        print(f"run it with `nhfleet compose ... --up` or `docker compose -f {out} up` "
              "(it ends by itself with the run)")
        return 0
    if "recorder" in services:  # there to hold the logs of `up` from the start
        _prepare_run_dir(Path(doc["x-nhfleet"]["run_dir"]), user)
    duration = float(doc["x-nhfleet"]["duration_s"])
    scale = float(doc["x-nhfleet"]["time_scale"])
    # generous: lockstep is not paced by the wall clock, a slow host is still not stuck
    timeout = max(300.0, 10 * duration / scale) if math.isfinite(duration) else None
    return run_stack(out, doc, timeout=timeout)
