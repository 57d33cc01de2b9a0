"""The fleet-wide emergency stop from a shell: ``python -m bridge.estop CONFIG [--clear]``.

Puts one :class:`net.wire.Estop` on ``<prefix>/control/estop``: every bridge of the fleet
sends a zero velocity and HOLD at once and stays stopped until ``--clear``.
"""

from __future__ import annotations

import argparse
import sys

from net.config.runtime import add_run_arguments, resolve_run
from net.lifecycle import process_main
from net.session import open_session, put_options
from net.wire import Estop, Keys

__all__ = ["add_arguments", "run", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m bridge.estop``."""
    add_run_arguments(parser)
    parser.add_argument("--clear", action="store_true", help="release the emergency stop")
    parser.add_argument("--reason", default="operator", help="why (shown by every bridge)")


def run(args: argparse.Namespace) -> int:
    """Put the estop (or its clear) once."""
    _, rc = resolve_run(args)
    with open_session(rc.connect, rc.zenoh_config) as session:
        session.put(Keys(rc.prefix).control_estop,
                    Estop(engaged=not args.clear, reason=args.reason).to_wire(), **put_options())
    print(f"{'cleared' if args.clear else 'engaged'} the emergency stop of {rc.prefix}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m bridge.estop``."""
    return process_main("python -m bridge.estop", "Engage or clear the fleet's emergency stop.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
