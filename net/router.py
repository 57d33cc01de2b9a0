"""The embedded Zenoh router: ``python -m net.router [--listen ENDPOINT] [--connect ENDPOINT]``.

A zenoh-python session opened in ``mode: "router"`` routes between the fleet's clients
(agents, emulator, recorder, launcher, outside tools). It listens on
``tcp/127.0.0.1:7447`` unless told otherwise, can join other routers (``--connect``), and
takes a Zenoh JSON5 file (``--zenoh-config``) for TLS, authentication and access control.
It runs until SIGINT/SIGTERM or until the launching parent exits.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from net.config.runtime import DEFAULT_ROUTER_ENDPOINT
from net.lifecycle import StopFlag, process_main
from net.session import zenoh_config

__all__ = ["add_arguments", "run", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet router`` / ``python -m net.router``."""
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable; default "
                        f"{DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="other router or peer to connect to (repeatable)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="Zenoh JSON5 configuration to start from")


def run(args: argparse.Namespace) -> int:
    """Open the router session and keep it until told to stop."""
    stop = StopFlag()
    listen = args.listen or [DEFAULT_ROUTER_ENDPOINT]
    conf = zenoh_config("router", args.connect or (), listen, config_file=args.zenoh_config)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"router: cannot open a router on {listen}: {exc}", file=sys.stderr, flush=True)
        return 1
    with session:
        print(f"router listening on {', '.join(listen)}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m net.router``."""
    return process_main("python -m net.router", "The fleet's Zenoh router.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
