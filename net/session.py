"""Zenoh session helpers shared by the fleet processes.

* :func:`zenoh_config` builds a session configuration with explicit endpoints; multicast
  scouting is off whenever an endpoint is given (a fleet never discovers strangers). With
  security on (``[runtime] security_dir``, ``--secure``) the file it starts from is the
  process's identity's ``DIR/<identity>/zenoh.json5``
  (:func:`nhfleet.net.config.runtime.resolve_run`
  puts it in ``RuntimeConfig.zenoh_config``): mutual TLS and usrpwd credentials, with the
  certificate paths re-pointed at wherever the directory is now.
* :func:`state_publisher_options`, :func:`put_options`: the quality of service of the
  contract (reliable, blocking congestion control: the only losses are the emulator's).
* :class:`Mailbox` is the hand-off from Zenoh callbacks: the callback only appends a
  :class:`Mail` to a queue, never blocks, and the process's own thread decodes and acts.
* :func:`open_session` runs Zenoh's background work on one thread per process
  (:data:`ONE_THREAD_RUNTIME`) unless ``ZENOH_RUNTIME`` says otherwise, and retries a
  router that is not there yet or busy (:data:`CONNECT_RETRY_S`) before it gives up with a
  one-line :class:`~nhfleet.agents.errors.ConnectError`.
* :func:`router_limits`: the router's transport limits raised for fleets of thousands.

Process life cycle (stop requests, dying with the launcher) is :mod:`nhfleet.net.lifecycle`; CPU
scheduling of realtime processes is :mod:`nhfleet.net.scheduling`.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import json
import math
import os
import queue
import random
import re
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import zenoh
from nhfleet.agents.errors import ConfigError, ConnectError
from nhfleet.net.config.runtime import DEFAULT_ROUTER_ENDPOINT

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "LEASE_MS",
    "RECONNECT_RETRY",
    "LEASE_ENV",
    "LARGE_FLEET_N",
    "fleet_lease_ms",
    "wait_before_close_us",
    "LEASE_MS_PER_ROBOT",
    "MAX_FLEET_LEASE_MS",
    "BLOCKED_QUEUE_LEASES",
    "zenoh_config",
    "check_config_file",
    "open_session",
    "CONNECT_RETRY_S",
    "NO_LISTENER_RETRY_S",
    "CONNECT_GATE_ENV",
    "ONE_THREAD_RUNTIME",
    "ROUTER_SETTINGS",
    "router_limits",
    "relocate_security_files",
    "Mail",
    "Mailbox",
    "PULL_CAPACITY",
    "state_publisher_options",
    "put_options",
]


#: Link lease of every fleet session, ms: a hung process is noticed within about this long.
LEASE_MS = 2000
#: How a client session retries its router once the link is lost (Zenoh's ``connect/retry``,
#: ms): first after 100 ms, then at most every 500 ms, so that a restarted router is joined
#: again within half a second of listening.
RECONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
#: Environment variable overriding :data:`LEASE_MS` for every session this process opens
#: (the launcher sets it for its children and itself: :func:`fleet_lease_ms`).
LEASE_ENV = "NHFLEET_LEASE_MS"
#: Fleets above this many robots get :data:`LARGE_FLEET_LEASE_MS` (Zenoh's default):
#: with a thousand processes on 2 cores a process or the router can go 2 s without a core,
#: and a 2 s lease then drops live sessions, every declaration of theirs with them
#: (measured at N = 1,000: the emulator heard no robot's liveliness and its start reached
#: none; with 10 s, every init sample was in).
LARGE_FLEET_N = 200
LARGE_FLEET_LEASE_MS = 10_000
#: ... and above that, this much per robot, up to :data:`MAX_FLEET_LEASE_MS`: with 1,000
#: agents on 2 cores a live agent's keep-alives waited over 10 s for its one Zenoh thread
#: (which waits for the interpreter lock, which waits for a core), the router dropped a
#: few hundred of them at once and refused their reconnection while the old link lingered.
LEASE_MS_PER_ROBOT = 60
MAX_FLEET_LEASE_MS = 60_000
#: How many leases a session waits on a full transmit queue before Zenoh closes the link
#: (:func:`wait_before_close_us`).
BLOCKED_QUEUE_LEASES = 6
#: How long a fleet process keeps trying to open its session, wall s: as long as fleet
#: processes wait for each other at start (``[runtime] start_timeout_s``' default).
CONNECT_RETRY_S = 60.0
#: First pause between two attempts, s; it doubles up to :data:`RETRY_MAX_S`.
RETRY_FIRST_S = 0.05
RETRY_MAX_S = 2.0
#: How long a session is retried while nothing listens at its endpoints at all, s.
NO_LISTENER_RETRY_S = 1.0
#: Environment variable naming a pipe ``"READ_FD,WRITE_FD"`` of tokens, one held while a
#: session opens (a fork server's children: :func:`_connect_gate`).
CONNECT_GATE_ENV = "NHFLEET_CONNECT_GATE"
#: Longest wait for a token of the gate, s.
GATE_WAIT_S = 10.0

#: ``ZENOH_RUNTIME`` of a fleet client: Zenoh's receive, transmit, acceptor and network
#: runtimes handed over to its application runtime, one worker thread in all. A client has
#: one link (to its router), so the five threads Zenoh starts by default only hand each
#: message from one to the next; on a 2-core machine carrying a hundred processes every
#: such wake-up waits for a core. Measured side by side, alternating (``nhfleet run``,
#: this 2-core VM): an agent's CPU per period 10-15 % lower (realtime, 16 robots on a ring
#: with chords of degree 4: 1.07-1.17 -> 0.90-1.02 ms), lockstep Case 1 5.7-6.0 s instead
#: of 7.2 s; the realtime publish lag moved less than it varies from run to run. The
#: router, which has a link per process, keeps Zenoh's default.
ONE_THREAD_RUNTIME = ("(rx: (handover: app), tx: (handover: app), acc: (handover: app), "
                      "net: (handover: app))")


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's message on one line, without the Rust source location it ends with."""
    text = " ".join(str(exc).split())
    return re.sub(r" at /\S+\.rs:\d+\.?$", "", text)


def check_config_file(path: str, source: str = "command line") -> zenoh.Config:
    """The Zenoh configuration in ``path``, as Zenoh parses it.

    Raises
    ------
    ConfigError
        If the file is missing, unreadable or not a configuration Zenoh accepts; one line
        naming ``[runtime] zenoh_config`` and Zenoh's reason (never "is the port in use?"
        later, when a router started from it dies).
    """
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh.ZError, for every kind of bad file
        raise ConfigError(f"{source}: [runtime] zenoh_config (or --zenoh-config): {path}: "
                          f"Zenoh cannot use it: {_zenoh_reason(exc)}; fix the file or leave "
                          "it out for the defaults") from None


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
    lease_ms: int | None = -1,
    timestamping: bool = False,
    data_queue: int | None = None,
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
        ``mode`` and the endpoints given here override its values. An identity's file of an
        ``nhfleet secure init`` directory has its files re-pointed at that directory
        (:func:`relocate_security_files`), so the directory may be moved or mounted anywhere.
    multicast : bool
        Keep multicast scouting on (off by default: endpoints are explicit).
    lease_ms : int or None
        The link lease: a peer that sends nothing (not even a keep-alive) for this long is
        declared gone and its liveliness tokens vanish. Zenoh's default (10 s) lets a hung
        (SIGSTOP) process go unnoticed for 10 s; :data:`LEASE_MS` notices it within ~2 s.
        ``None`` keeps the configuration file's (or Zenoh's) value; the default (-1) is
        ``$NHFLEET_LEASE_MS`` if set (:data:`LEASE_ENV`), else :data:`LEASE_MS`.
    timestamping : bool
        Stamp every put with the session's hybrid logical clock: what a publisher that
        keeps a cache of its samples needs (:func:`declare_state_publisher`).
    data_queue : int, optional
        Batches (64 KB each) of the transmit queue at the states' priority, unless the
        configuration file sets it (Zenoh's default: 2; at most 16).
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    conf = check_config_file(config_file) if config_file else zenoh.Config()
    if config_file:
        relocate_security_files(conf, config_file)
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if not multicast:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "peer":
        conf.insert_json5("scouting/gossip/enabled", "false")
    if mode == "client":
        # a router that dies and comes back (nhfleet run --restart) is reconnected to within
        # a fraction of a second of its return; the session declares again its subscribers,
        # queryables and liveliness tokens by itself
        conf.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
    if timestamping:
        conf.insert_json5("timestamping/enabled", "true")
    queue_key = "transport/link/tx/queue/size/data"
    if data_queue is not None and conf.get_json(queue_key) == zenoh.Config().get_json(queue_key):
        conf.insert_json5(queue_key, json.dumps(int(data_queue)))
    if lease_ms is not None and lease_ms < 0:
        lease_ms = _env_lease()
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
        # keep-alives 4 per lease (Zenoh's ratio): a busy but live process is never dropped
        conf.insert_json5("transport/link/tx/keep_alive", "4")
        # nor for a full transmit queue: Zenoh closes a link whose queue stays full for
        # block/wait_before_close (5 s by default), and 1,000 agents on 2 cores starve the
        # router that long (every robot was declared lost at once: "Unable to push non
        # droppable network message ... Closing transport!"); a hung peer is still noticed
        # by the lease, so waiting longer only spares a busy one
        if lease_ms > LEASE_MS:
            conf.insert_json5(
                "transport/link/tx/queue/congestion_control/block/wait_before_close",
                json.dumps(wait_before_close_us(int(lease_ms))))
    return conf


def wait_before_close_us(lease_ms: int) -> int:
    """Zenoh's ``block/wait_before_close`` for a link of lease ``lease_ms``, microseconds:
    :data:`BLOCKED_QUEUE_LEASES` leases, and never less than Zenoh's default (5 s). Set
    only with a lease longer than :data:`LEASE_MS` (large fleets): a small fleet keeps
    Zenoh's default."""
    return max(5_000_000, BLOCKED_QUEUE_LEASES * int(lease_ms) * 1000)


def _env_lease() -> int:
    """:data:`LEASE_ENV` if it holds a positive whole number of ms, else :data:`LEASE_MS`."""
    text = os.environ.get(LEASE_ENV, "")
    return int(text) if text.isdigit() and int(text) > 0 else LEASE_MS


def fleet_lease_ms(robots: int) -> int:
    """The link lease of a fleet of ``robots``: :data:`LEASE_MS`, or for fleets above
    :data:`LARGE_FLEET_N` robots :data:`LEASE_MS_PER_ROBOT` per robot, from
    :data:`LARGE_FLEET_LEASE_MS` up to :data:`MAX_FLEET_LEASE_MS`; a ``$NHFLEET_LEASE_MS``
    of the user's own wins."""
    if os.environ.get(LEASE_ENV, "").isdigit():
        return _env_lease()
    if robots <= LARGE_FLEET_N:
        return LEASE_MS
    return min(max(LARGE_FLEET_LEASE_MS, LEASE_MS_PER_ROBOT * robots), MAX_FLEET_LEASE_MS)


def relocate_security_files(conf: zenoh.Config, config_file: str | Path) -> int:
    """Point the certificate, key and dictionary paths of ``conf`` at ``config_file``'s folder.

    ``nhfleet secure init`` writes absolute paths (what a stock client reads) and, under
    ``metadata/nhfleet/files``, each path relative to the configuration file; this inserts
    the latter, resolved against where the file is now. A file without that metadata is
    left alone.

    Parameters
    ----------
    conf : zenoh.Config
        The configuration read from ``config_file``.
    config_file : str or Path
        Where it was read from.

    Returns
    -------
    int
        How many paths were re-pointed.
    """
    try:
        meta = json.loads(conf.get_json("metadata"))
    except (ValueError, zenoh.ZError):
        return 0
    files = meta.get("nhfleet", {}).get("files") if isinstance(meta, dict) else None
    if not isinstance(files, dict):
        return 0
    base = Path(config_file).resolve().parent
    count = 0
    for key, rel in files.items():
        if isinstance(key, str) and isinstance(rel, str):
            conf.insert_json5(key, json.dumps(str((base / rel).resolve())))
            count += 1
    return count


def state_publisher_options() -> dict[str, Any]:
    """Publisher options of every state and delivery message: reliable and blocking.

    The Zenoh default (``DROP``) silently loses bursts; loss must come only from the
    network emulator.
    """
    return {
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "reliability": zenoh.Reliability.RELIABLE,
    }


#: Wall seconds of its own states a realtime agent keeps for a recorder that missed them
#: (a router restarted by ``nhfleet run --restart`` is back, and the recorder linked again,
#: within about a second).
STATE_CACHE_S = 2.0
#: At most this many samples per robot in that cache, ~45 KB: the cache answers a query
#: all at once, and on a fleet client's one Zenoh thread (ONE_THREAD_RUNTIME) a reply that
#: finds the transmit queue full waits for that same thread to drain it, holding the
#: cache's lock, and the agent's next put waits on the lock for good (seen with 500
#: samples: every agent stopped after a router restart). The queue holds 2 batches of
#: 64 KB at the states' priority (Zenoh's default)
STATE_CACHE_MAX = 100


def state_cache(rc: Any) -> int:
    """How many of its samples a robot's state publisher keeps (0: none, lockstep)."""
    if rc.clock != "realtime":
        return 0  # the emulator relays a lockstep fleet's states; no router restart there
    return max(1, min(STATE_CACHE_MAX, math.ceil(STATE_CACHE_S * rc.time_scale / rc.period_s)))


def declare_state_publisher(session: zenoh.Session, key: str, cache: int = 0) -> Any:
    """A robot's state publisher (:func:`state_publisher_options`); with ``cache > 0``, a
    Zenoh advanced publisher that keeps its last ``cache`` samples for a subscriber that
    missed them (the session must be opened with ``timestamping``).

    A realtime recorder subscribes with the matching history (:meth:`Mailbox.subscribe`):
    when the router dies and comes back, or the recorder itself is restarted, it asks each
    robot's cache for what it did not hear meanwhile, and Zenoh delivers those samples in
    order, each once. The payloads are the same; Zenoh adds its own keys under the state
    key (``.../state/@adv/...``: a liveliness token and the cache's queryable).
    """
    if cache <= 0:
        return session.declare_publisher(key, **state_publisher_options())
    import zenoh.ext as zext  # only where a cache is kept: realtime agents

    return zext.declare_advanced_publisher(
        session, key, cache=zext.CacheConfig(min(int(cache), STATE_CACHE_MAX)),
        publisher_detection=True, **state_publisher_options())


def put_options() -> dict[str, Any]:
    """Options of a one-off ``session.put`` of a control or status message: blocking."""
    return {"congestion_control": zenoh.CongestionControl.BLOCK}


def open_session(connect: Sequence[str], config_file: str | None = None, *,
                 retry_s: float = CONNECT_RETRY_S, one_thread: bool = True,
                 who: str | None = None, timestamping: bool = False,
                 data_queue: int | None = None) -> zenoh.Session:
    """A client session of the fleet's router (use it in a ``with`` block), retried.

    A router busy accepting the other processes of a large fleet (it closes a link at once
    while more than ``accept_pending`` handshakes are under way, and drops one that takes
    longer than ``accept_timeout``: see :data:`ROUTER_SETTINGS`) makes ``zenoh.open`` fail
    at once; so does a refusal. While something listens at the endpoints, each failure is
    retried after a growing, randomised pause (:data:`RETRY_FIRST_S` doubling up to
    :data:`RETRY_MAX_S`, so that a thousand processes do not retry in step) until
    ``retry_s`` wall seconds have passed; the first failure is said once on stderr. Where
    nothing listens at all, the router truly cannot be reached: Zenoh's own error is raised
    after :data:`NO_LISTENER_RETRY_S`.

    Parameters
    ----------
    connect : sequence of str
        The router's endpoints (``tls/...`` when secured).
    config_file : str, optional
        A Zenoh JSON5 file; with security on, the process's identity's
        ``DIR/<identity>/zenoh.json5`` (``RuntimeConfig.zenoh_config`` after
        :func:`nhfleet.net.config.runtime.resolve_run`).
    retry_s : float
        How long to keep trying, wall seconds (0: once).
    one_thread : bool
        Run Zenoh's background work on one thread (:data:`ONE_THREAD_RUNTIME`), as every
        fleet client does; a process with many links of its own keeps Zenoh's default.
    who : str, optional
        The process named at the head of the messages (default: none; the caller's own
        error handling names it, as :func:`nhfleet.net.lifecycle.process_main` does).
    timestamping : bool
        As :func:`zenoh_config`'s (a realtime agent's state cache needs it).
    data_queue : int, optional
        As :func:`zenoh_config`'s (the emulator's bursts of bundles).

    Raises
    ------
    ConnectError
        If no attempt succeeded within ``retry_s``: one line naming the endpoints, the
        attempts, Zenoh's last error and what to check.
    zenoh.ZError
        If nothing listens at the endpoints (no router there).
    """
    name = f"{who}: " if who else ""
    where = ", ".join(connect) or "the configured endpoints"
    conf_of = functools.partial(zenoh_config, "client", connect, config_file=config_file,
                                timestamping=timestamping, data_queue=data_queue)
    t0 = time.monotonic()
    pause = RETRY_FIRST_S
    attempts = 0
    said = heard = False
    while True:
        attempts += 1
        try:
            with _connect_gate():
                return _open(conf_of(), one_thread)
        except zenoh.ZError as exc:
            waited = time.monotonic() - t0
            heard = heard or _listening(connect)  # once there, a router is waited for
            if not heard:
                # nothing listens there: no router to wait for, Zenoh's own refusal says so
                # (process_main: one line); a router a moment from listening gets a second
                if waited + pause > min(retry_s, NO_LISTENER_RETRY_S):
                    raise
            elif waited + pause > retry_s:
                raise ConnectError(
                    f"{name}no Zenoh session with the router at {where} after {attempts} "
                    f"attempt(s) over {waited:.1f} s ({_zenoh_reason(exc)}): is the router "
                    "running and reachable there? check --connect, and the --secure credentials"
                ) from None
            elif not said:
                said = True
                print(f"{name}the router at {where} did not take the session yet "
                      f"({_zenoh_reason(exc)}); "
                      f"retrying for up to {retry_s:g} s", file=sys.stderr, flush=True)
        time.sleep(pause * random.uniform(0.5, 1.5))
        pause = min(2.0 * pause, RETRY_MAX_S)


@contextlib.contextmanager
def _connect_gate() -> Iterator[None]:
    """Hold one of the tokens of :data:`CONNECT_GATE_ENV`'s pipe while a session opens.

    A thousand processes forked at once all opening their sessions swamp the router: past
    a handshake's timeout each attempt fails and is retried, and on 2 cores the retries
    themselves keep the router from finishing any (measured: a few hundred sessions in a
    minute). The fork server hands its children a pipe holding a few tokens; a child takes
    one before its attempt and puts it back after, so that only that many handshakes run
    at once. No token within :data:`GATE_WAIT_S` (one lost with a process killed while
    connecting): the attempt goes ahead anyway.
    """
    fds = os.environ.get(CONNECT_GATE_ENV, "")
    try:
        r, w = (int(x) for x in fds.split(","))
    except ValueError:
        yield
        return
    took = False
    try:
        ready, _, _ = select.select([r], [], [], GATE_WAIT_S)
        took = bool(ready) and len(os.read(r, 1)) == 1
    except OSError:
        pass
    try:
        yield
    finally:
        if took:
            try:
                os.write(w, b".")
            except OSError:
                pass


def _listening(connect: Sequence[str]) -> bool:
    """Whether something accepts TCP connections at one of the ``tcp/`` or ``tls/``
    endpoints (True for an endpoint of another protocol: nothing to tell)."""
    for endpoint in connect:
        proto, _, rest = endpoint.partition("/")
        if proto not in ("tcp", "tls"):
            return True
        host, _, port = re.split(r"[#?]", rest)[0].rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                return True
        except (OSError, ValueError):
            continue
    return False


def _open(conf: zenoh.Config, one_thread: bool) -> zenoh.Session:
    """``zenoh.open(conf)``, with :data:`ONE_THREAD_RUNTIME` if asked and the user sets none."""
    # read by Zenoh when it starts its runtimes, at the process's first session, and kept
    # for the process's life; a ZENOH_RUNTIME of the user's own wins. Set only for the
    # call: the processes this one starts (a router above all) keep Zenoh's default
    own = one_thread and "ZENOH_RUNTIME" not in os.environ
    if own:
        os.environ["ZENOH_RUNTIME"] = ONE_THREAD_RUNTIME
    try:
        return zenoh.open(conf)
    finally:
        if own:
            os.environ.pop("ZENOH_RUNTIME", None)


#: Transport settings of the fleet's router, changed from Zenoh's defaults (those of
#: ``zenoh.Config()``, eclipse-zenoh 1.10) for fleets of a thousand processes and more:
#:
#: * ``max_sessions`` (default 1000) caps the transports the router keeps at once: a
#:   1,000-robot fleet has 1,003 clients with the emulator, the recorder and the launcher;
#: * past ``accept_pending`` (default 100) links in handshake the router closes a new link
#:   straight away (Zenoh's guard against a flood), and a handshake not done within
#:   ``accept_timeout`` (default 10 s) is dropped: on 2 cores a thousand processes starting
#:   together wait that long for a core;
#: * shared memory off: Zenoh gives every client on the same host a counter of one
#:   shared-memory segment of the router's, and once they are used up ("No available SHM
#:   counters" in its debug log) it fails every further local session at once: here
#:   after ~350 clients (measured), whatever the limits above. The fleet's payloads are a
#:   few hundred bytes, below Zenoh's shared-memory threshold (3 KB): nothing used it;
#: * ``scouting/delay`` (default 500 ms) is how long ``zenoh.open`` waits for scouted
#:   routers and peers before it returns, while its endpoints accept clients from the first
#:   millisecond: a router's own declarations (``--exit-after-fleet``'s watch of the
#:   fleet's liveliness) came that much after the clients, and a lockstep Case 1 of 2 s
#:   split over four `nhfleet run` came and went within it (0.1 s at 32x real time): the
#:   router never saw it and waited for good. 0: ``open`` returns in ~4 ms; the routers it
#:   connects to (``--connect``) are reached in the background as before.
ROUTER_SETTINGS: dict[str, Any] = {
    "transport/unicast/max_sessions": 10_000,
    "transport/unicast/accept_pending": 2_000,
    "transport/unicast/accept_timeout": 60_000,
    "transport/shared_memory/enabled": False,
    "scouting/delay": 0,
}


def router_limits(conf: zenoh.Config) -> dict[str, Any]:
    """Apply :data:`ROUTER_SETTINGS` to a router's ``conf`` where it keeps Zenoh's defaults
    (a value the user's configuration file changed is left alone).

    Returns
    -------
    dict
        The settings in force, by key.
    """
    default = zenoh.Config()
    out = {}
    for key, want in ROUTER_SETTINGS.items():
        have = json.loads(conf.get_json(key))
        if have == json.loads(default.get_json(key)):
            conf.insert_json5(key, json.dumps(want))
            have = want
        out[key] = have
    return out


class Mail(NamedTuple):
    """One item of a :class:`Mailbox`: a sample's key, payload and arrival wall time.

    ``alive`` is 0 for a sample, +1 for a liveliness token that appeared on ``key`` and -1
    for one that went away (then ``payload`` is empty).
    """

    key: str
    payload: bytes
    arrival: float
    alive: int = 0


#: What :meth:`Mailbox.wake` queues: a waiting :meth:`Mailbox.get` returns None for it.
_WAKE = Mail("", b"", 0.0)

#: Samples a pulled subscription (:meth:`Mailbox.subscribe`) holds before Zenoh's receive
#: thread waits for its owner: far more than a second of any fleet's samples.
PULL_CAPACITY = 1 << 20


class Mailbox:
    """A never-blocking sink for Zenoh samples and liveliness events, drained by its owner.

    The callbacks (:meth:`__call__` for subscribers, :meth:`liveliness` for liveliness
    subscribers) only append a :class:`Mail` and return: blocking or Zenoh calls inside a
    callback back-pressure the session. The owning thread takes them with :meth:`get` and
    :meth:`drain`.

    A subscription made with :meth:`subscribe` and ``pull=True`` has no callback at all:
    Zenoh's receive thread puts its samples in a channel of its own, and :meth:`get` and
    :meth:`drain` take them from there, before the called-back items. That saves the
    Python thread Zenoh otherwise wakes (and hands the interpreter lock to) for every
    sample; such samples never wake a waiting :meth:`get`, so it suits keys read on the
    owner's own schedule (a realtime agent's inbox at each period, the recorder's states).
    """

    def __init__(self, wakes: Callable[[str], bool] | None = None) -> None:
        self._items: queue.SimpleQueue[Mail] = queue.SimpleQueue()
        #: with ``wakes``: an item whose key it refuses waits quietly for the next one it
        #: accepts (or the owner's timeout) instead of waking a :meth:`get` (a wake-up
        #: costs tens of microseconds of CPU here; a lockstep agent needs only its grant)
        self._wakes = wakes
        self._bell = threading.Event()
        self._pulls: list[Any] = []  # pulled subscribers (zenoh.Subscriber[Handler])
        #: items taken from the pulled channels (and called-back ones behind them), in order
        self._ready: collections.deque[Mail] = collections.deque()

    def subscribe(self, session: zenoh.Session, key: str, *, pull: bool = False,
                  history: int = 0) -> Any:
        """Declare a subscriber on ``key`` feeding this mailbox; undeclare it (or use it in
        a ``with`` block) when done.

        ``pull``: its samples wait in a Zenoh channel until the owner's next :meth:`get` or
        :meth:`drain` (their :attr:`Mail.arrival` is then the time they were taken).
        ``history > 0``: a Zenoh advanced subscriber that asks each publisher's cache
        (:func:`declare_state_publisher`) for up to that many samples it did not hear:
        those of a publisher already there when it starts, and those put while the two were
        cut apart (a router's death, this process's restart).
        """
        handler = zenoh.handlers.FifoChannel(PULL_CAPACITY) if pull else self
        if history > 0:
            import zenoh.ext as zext

            sub = zext.declare_advanced_subscriber(
                session, key, handler,
                history=zext.HistoryConfig(detect_late_publishers=True,
                                           max_samples=int(history)))
        else:
            sub = session.declare_subscriber(key, handler)
        if pull:
            self._pulls.append(sub)
        return sub

    def _collect(self) -> None:
        """Move what the pulled subscriptions hold into the owner's queue."""
        if not self._pulls:
            return
        now = time.time()
        for sub in list(self._pulls):
            try:
                while (sample := sub.try_recv()) is not None:
                    self._ready.append(Mail(str(sample.key_expr), sample.payload.to_bytes(),
                                            now))
            except zenoh.ZError:  # undeclared: nothing more will come
                self._pulls.remove(sub)

    def __call__(self, sample: zenoh.Sample) -> None:
        """Subscriber callback: copy the key and payload out and return at once."""
        self._put(Mail(str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    def liveliness(self, sample: zenoh.Sample) -> None:
        """Liveliness-subscriber callback: a token appeared (+1) or went away (-1)."""
        alive = 1 if sample.kind == zenoh.SampleKind.PUT else -1
        self._put(Mail(str(sample.key_expr), b"", time.time(), alive))

    def put(self, mail: Mail) -> None:
        """Queue an item by hand (a test, or a process feeding itself)."""
        self._put(mail)

    def wake(self) -> None:
        """End a waiting :meth:`get` now: it returns None, as when its timeout runs out.

        A stop (:meth:`nhfleet.net.lifecycle.StopFlag.on_set`) is then seen at once, so a
        wait need not wake on a short timeout only to look at the stop flag. Safe from a
        signal handler for a mailbox without ``wakes`` (:meth:`queue.SimpleQueue.put` is
        reentrant); one with ``wakes`` rings its bell too, a :class:`threading.Event`
        whose lock the interrupted thread may hold: wake that one from another thread."""
        self._items.put(_WAKE)
        if self._wakes is not None:
            self._bell.set()

    def _put(self, mail: Mail) -> None:
        self._items.put(mail)
        if self._wakes is not None and (mail.alive or self._wakes(mail.key)):
            self._bell.set()

    def get(self, timeout: float | None = None) -> Mail | None:
        """Next item, or None after ``timeout`` s (``0``: do not wait)."""
        self._collect()
        if self._ready:
            return self._ready.popleft()
        try:
            if self._wakes is not None:
                item = self._get_rung(timeout)
            elif timeout is None:
                item = self._items.get()
            elif timeout <= 0:
                item = self._items.get_nowait()
            else:
                item = self._items.get(timeout=timeout)
        except queue.Empty:
            self._collect()  # what the pulled subscriptions took in meanwhile
            return self._ready.popleft() if self._ready else None
        if item is _WAKE:
            return None
        if not self._pulls:
            return item
        # samples pulled in while it waited may be older than the item that woke it: they
        # go first (a delivery before the neighbour's "lost" that followed it)
        self._collect()
        if not self._ready:
            return item
        self._ready.append(item)
        return self._ready.popleft()

    def _get_rung(self, timeout: float | None) -> Mail:
        """:meth:`get` when only some keys wake: an item at once, else wait for the bell."""
        try:
            return self._items.get_nowait()
        except queue.Empty:
            pass
        if timeout is None or timeout > 0:
            # the bell may ring between the look above and this wait: it stays set, so
            # the wait returns at once; it is cleared only before the queue is looked at
            if self._bell.wait(timeout):
                self._bell.clear()
        return self._items.get_nowait()

    def backlog(self) -> int:
        """Items waiting (approximate, as :meth:`queue.SimpleQueue.qsize`; pulled samples
        as of the last :meth:`get` or :meth:`drain`)."""
        return self._items.qsize() + len(self._ready)

    def drain(self) -> Iterable[Mail]:
        """Every queued item, without waiting.

        With pulled subscriptions: the called-back items queued now are set aside, then the
        pulled samples (all that came before those items, and maybe a few after) go first,
        then the items set aside, then whatever is called back meanwhile.
        """
        if self._pulls:
            called = []
            while True:
                try:
                    item = self._items.get_nowait()
                except queue.Empty:
                    break
                if item is not _WAKE:  # never in _ready: get returns what it holds
                    called.append(item)
            self._collect()
            self._ready.extend(called)
        ready = self._ready
        while ready:
            yield ready.popleft()
        while True:
            try:
                item = self._items.get_nowait()
            except queue.Empty:
                return
            if item is not _WAKE:
                yield item

