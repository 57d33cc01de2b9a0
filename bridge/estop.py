"""The fleet-wide emergency stop from a shell: ``python -m nhfleet.bridge.estop CONFIG [--clear]``.

Puts one :class:`nhfleet.net.wire.Estop` on ``<prefix>/control/estop``: every bridge of the fleet
sends a zero velocity and HOLD at once and stays stopped until ``--clear``; then asks the
fleet's latch holders (:mod:`nhfleet.net.estop`: the emulator, every bridge) and says how many hold
it, exit 1 if none does (no fleet on that prefix: a bridge started later would not know).
"""

from __future__ import annotations

import argparse
import sys
import time

from nhfleet.net.config.runtime import add_run_arguments, resolve_run
from nhfleet.net.estop import ask_estop
from nhfleet.net.lifecycle import process_main
from nhfleet.net.session import open_session, put_options
from nhfleet.net.wire import Estop, Keys

__all__ = ["add_arguments", "run", "main", "CONFIRM_S"]

#: How long the tool waits for the fleet to hold (or release) what it put, s.
CONFIRM_S = 3.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m nhfleet.bridge.estop``."""
    add_run_arguments(parser)
    parser.add_argument("--clear", action="store_true", help="release the emergency stop")
    parser.add_argument("--reason", default="operator", help="why (shown by every bridge)")


def run(args: argparse.Namespace) -> int:
    """Put the estop (or its clear) once, then ask the fleet who holds it.

    Returns 0 once the latch is held (engage: by the emulator or a bridge; clear: by
    nobody), 1 if not within :data:`CONFIRM_S` (engaged with no fleet running: a bridge
    started later would not know of it).
    """
    _, rc = resolve_run(args)
    keys = Keys(rc.prefix)
    engage = not args.clear
    with open_session(rc.connect, rc.zenoh_config) as session:
        session.put(keys.control_estop, Estop(engaged=engage, reason=args.reason).to_wire(),
                    **put_options())
        deadline = time.monotonic() + CONFIRM_S
        while True:  # the holders take it in their own time: ask until they say so
            held = len(ask_estop(session, keys, timeout=0.5))
            if (held > 0) == engage or time.monotonic() > deadline:
                break
            time.sleep(0.1)
    if engage and held:
        print(f"engaged the emergency stop of {rc.prefix}: latched by {held} fleet "
              f"process{'es' if held > 1 else ''} (the emulator, the bridges)")
        return 0
    if engage:
        print(f"put the emergency stop of {rc.prefix}, but no emulator or bridge holds it: "
              f"no fleet runs on this prefix (check --prefix / --connect), and a bridge "
              f"started later will not know of it", file=sys.stderr)
        return 1
    if held:
        print(f"cleared the emergency stop of {rc.prefix}, but {held} process"
              f"{'es' if held > 1 else ''} still hold it engaged", file=sys.stderr)
        return 1
    print(f"cleared the emergency stop of {rc.prefix}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m nhfleet.bridge.estop``."""
    return process_main("python -m nhfleet.bridge.estop",
                        "Engage or clear the fleet's emergency stop.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
