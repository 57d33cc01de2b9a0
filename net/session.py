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
  (:data:`ONE_THREAD_RUNTIME`) unless ``ZENOH_RUNTIME`` says otherwise.

Process life cycle (stop requests, dying with the launcher) is :mod:`nhfleet.net.lifecycle`; CPU
scheduling of realtime processes is :mod:`nhfleet.net.scheduling`.
"""

from __future__ import annotations

import collections
import json
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import zenoh
from nhfleet.agents.errors import ConfigError
from nhfleet.net.config.runtime import DEFAULT_ROUTER_ENDPOINT

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "LEASE_MS",
    "zenoh_config",
    "check_config_file",
    "open_session",
    "ONE_THREAD_RUNTIME",
    "relocate_security_files",
    "Mail",
    "Mailbox",
    "PULL_CAPACITY",
    "state_publisher_options",
    "put_options",
]


#: Link lease of every fleet session, ms: a hung process is noticed within about this long.
LEASE_MS = 2000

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
    lease_ms: int | None = LEASE_MS,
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
        ``None`` keeps the configuration file's (or Zenoh's) value.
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
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
        # keep-alives 4 per lease (Zenoh's ratio): a busy but live process is never dropped
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    return conf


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


def put_options() -> dict[str, Any]:
    """Options of a one-off ``session.put`` of a control or status message: blocking."""
    return {"congestion_control": zenoh.CongestionControl.BLOCK}


def open_session(connect: Sequence[str], config_file: str | None = None) -> zenoh.Session:
    """A client session of the fleet's router (use it in a ``with`` block).

    Parameters
    ----------
    connect : sequence of str
        The router's endpoints (``tls/...`` when secured).
    config_file : str, optional
        A Zenoh JSON5 file; with security on, the process's identity's
        ``DIR/<identity>/zenoh.json5`` (``RuntimeConfig.zenoh_config`` after
        :func:`nhfleet.net.config.runtime.resolve_run`).

    Raises
    ------
    zenoh.ZError
        If the router refuses the session (no or wrong credentials or certificate).
    """
    # read by Zenoh when it starts its runtimes, at the process's first session, and kept
    # for the process's life; a ZENOH_RUNTIME of the user's own wins. Set only for the
    # call: the processes this one starts (a router above all) keep Zenoh's default
    own = "ZENOH_RUNTIME" not in os.environ
    if own:
        os.environ["ZENOH_RUNTIME"] = ONE_THREAD_RUNTIME
    try:
        return zenoh.open(zenoh_config("client", connect, config_file=config_file))
    finally:
        if own:
            os.environ.pop("ZENOH_RUNTIME", None)


class Mail(NamedTuple):
    """One item of a :class:`Mailbox`: a sample's key, payload and arrival wall time.

    ``alive`` is 0 for a sample, +1 for a liveliness token that appeared on ``key`` and -1
    for one that went away (then ``payload`` is empty).
    """

    key: str
    payload: bytes
    arrival: float
    alive: int = 0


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

    def subscribe(self, session: zenoh.Session, key: str, *, pull: bool = False) -> Any:
        """Declare a subscriber on ``key`` feeding this mailbox; undeclare it (or use it in
        a ``with`` block) when done.

        ``pull``: its samples wait in a Zenoh channel until the owner's next :meth:`get` or
        :meth:`drain` (their :attr:`Mail.arrival` is then the time they were taken).
        """
        if not pull:
            return session.declare_subscriber(key, self)
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(PULL_CAPACITY))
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
                    called.append(self._items.get_nowait())
                except queue.Empty:
                    break
            self._collect()
            self._ready.extend(called)
        ready = self._ready
        while ready:
            yield ready.popleft()
        while True:
            try:
                yield self._items.get_nowait()
            except queue.Empty:
                return

