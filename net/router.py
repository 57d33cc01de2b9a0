"""The embedded Zenoh router: ``python -m nhfleet.net.router [--listen EP] [--connect EP]``.

A zenoh-python session opened in ``mode: "router"`` routes between the fleet's clients
(agents, emulator, recorder, launcher, outside tools). It listens on
``tcp/127.0.0.1:7447`` unless told otherwise, can join other routers (``--connect``), and
takes a Zenoh JSON5 file (``--zenoh-config``) for TLS, authentication and access control.
``--secure DIR`` (what ``nhfleet secure init`` wrote) starts it with ``DIR/router/zenoh.json5``
instead: mutual TLS, the usrpwd dictionary and the fleet's access-control rules; it then
listens on ``tls/127.0.0.1:7447`` unless told otherwise, and a ``tcp/`` endpoint given is
turned into ``tls/``. It runs until SIGINT/SIGTERM or until the launching parent exits;
with ``--exit-after-fleet PREFIX`` also until the fleet under ``PREFIX`` has come and gone
(its recorder's liveliness token was seen, then no token is left under the prefix), so a
router that no launcher stops (a Compose service, a split fleet's site) ends with its fleet.
Routers mesh by connecting to each other (``--connect tcp/OTHER:7447``): each site has its
own router and its processes connect to the nearest one; Zenoh routes between them.
Its transport limits are raised for fleets of thousands of processes
(:func:`nhfleet.net.session.router_limits`) unless its configuration file sets them.
"""

from __future__ import annotations

import argparse
import sys
import threading

import zenoh
from nhfleet.net.config import flags
from nhfleet.net.config.fields import config_error
from nhfleet.net.config.runtime import (
    DEFAULT_ROUTER_ENDPOINT,
    IDENTITY_CONFIG,
    ROUTER_IDENTITY,
    ROUTER_USERS,
    check_identity_files,
    identity_config_path,
    read_security_manifest,
    secure_endpoint,
)
from nhfleet.net.lifecycle import StopFlag, process_main
from nhfleet.net.session import router_limits, zenoh_config

__all__ = ["add_arguments", "run", "main", "listen_endpoints", "router_config_file",
           "FleetWatch"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet router`` / ``python -m nhfleet.net.router``."""
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        type=flags.endpoint, help="endpoint to listen on (repeatable; default "
                        f"{DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        type=flags.endpoint, help="other router or peer to connect to (repeatable)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="Zenoh JSON5 configuration to start from")
    parser.add_argument("--secure", default=None, metavar="DIR",
                        help="TLS, usrpwd and access control of DIR (`nhfleet secure init`)")
    parser.add_argument("--exit-after-fleet", default=None, metavar="PREFIX",
                        help="exit once the fleet under PREFIX has ended (its recorder was "
                        "seen, then no process of it is left)")


class FleetWatch:
    """Liveliness of one fleet's processes, seen from the router's own session.

    ``done`` is true once the recorder's token has been seen and no token under the prefix
    is left: every process of the fleet has ended (or died: the link lease removes a hung
    one's tokens within seconds).
    """

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._recorder = f"{prefix}/recorder/alive"
        self._seen_recorder = False
        self._sub = session.liveliness().declare_subscriber(f"{prefix}/**", self._event,
                                                            history=True)

    def _event(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:  # a set update only: nothing blocking inside a Zenoh callback
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
                self._seen_recorder |= key == self._recorder
            else:
                self._alive.discard(key)

    @property
    def done(self) -> bool:
        with self._lock:
            return self._seen_recorder and not self._alive

    def close(self) -> None:
        self._sub.undeclare()  # a declared subscriber can keep the interpreter from exiting


def listen_endpoints(args: argparse.Namespace) -> list[str]:
    """Where the router listens: ``--listen`` or the default, ``tls/`` when secured."""
    listen = list(getattr(args, "listen", None) or [DEFAULT_ROUTER_ENDPOINT])
    if getattr(args, "secure", None):
        listen = [secure_endpoint(e) for e in listen]
    return listen


def router_config_file(args: argparse.Namespace) -> str | None:
    """The Zenoh file the router starts from: ``DIR/router/zenoh.json5`` when secured.

    Raises
    ------
    ConfigError
        If ``--secure`` is combined with ``--zenoh-config`` or its directory lacks the
        router's files (the message names ``nhfleet secure init`` as the fix).
    """
    if not getattr(args, "secure", None):
        return args.zenoh_config
    where = "--secure"
    if args.zenoh_config:
        raise config_error("command line", where, (
            "cannot be combined with --zenoh-config (the router's configuration is "
            f"{args.secure}/{ROUTER_IDENTITY}/{IDENTITY_CONFIG}; edit that file instead)"))
    read_security_manifest(args.secure, where)
    config = check_identity_files(args.secure, ROUTER_IDENTITY, where)
    if not (config.parent / ROUTER_USERS).is_file():
        raise config_error("command line", where, (
            f"{args.secure} has no {ROUTER_IDENTITY}/{ROUTER_USERS}; write one with "
            "`nhfleet secure init CONFIG --out DIR`"))
    return str(config)


def run(args: argparse.Namespace) -> int:
    """Open the router session and keep it until told to stop."""
    stop = StopFlag()
    listen = listen_endpoints(args)
    conf = zenoh_config("router", args.connect or (), listen,
                        config_file=router_config_file(args))
    router_limits(conf)  # sessions of a thousand-robot fleet, accepted together
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"router: cannot open a router on {listen}: {exc}", file=sys.stderr, flush=True)
        return 1
    with session:
        print(f"router listening on {', '.join(listen)}", flush=True)
        prefix = getattr(args, "exit_after_fleet", None)
        watcher = _watch_session(args, listen) if prefix else None
        watch = FleetWatch(watcher or session, prefix) if prefix else None
        while not stop.wait(0.5):
            if watch is not None and watch.done:
                print(f"router: the fleet {prefix} has ended; exiting", flush=True)
                break
        if watch is not None:
            watch.close()
        if watcher is not None:
            watcher.close()
    return 0


def _watch_session(args: argparse.Namespace, listen: list[str]) -> zenoh.Session | None:
    """With access control on (``--secure``), a client session as ``operator``, the identity
    that may watch the fleet's liveliness: the router's own session is no identity of the
    rules and hears no token. None (use the router's session) otherwise."""
    if not getattr(args, "secure", None):
        return None
    endpoint = listen[0]
    for wild in ("0.0.0.0", "[::]"):  # the router's own address, from inside its host
        endpoint = endpoint.replace(f"/{wild}:", "/127.0.0.1:")
    conf = zenoh_config("client", [endpoint],
                        config_file=str(identity_config_path(args.secure, "operator")))
    return zenoh.open(conf)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.net.router``."""
    return process_main("python -m nhfleet.net.router", "The fleet's Zenoh router.",
                        add_arguments, run, argv,
                        title=lambda a: " ".join(["nhfleet router", *listen_endpoints(a)]))


if __name__ == "__main__":
    sys.exit(main())
