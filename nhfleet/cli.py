"""The ``nhfleet`` command line: one sub-command per entry of :data:`nhfleet.commands.COMMANDS`.

Only the chosen command's module is imported (figures pull in matplotlib, the runtime pulls
in Zenoh), so ``nhfleet --help`` and every other command stay fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from nhfleet.agents.errors import ConfigError, SingularStateError
from nhfleet.commands import COMMANDS

__all__ = ["main", "build_parser"]


def _chosen_command(argv: Sequence[str] | None) -> str | None:
    args = sys.argv[1:] if argv is None else list(argv)
    return next((a for a in args if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``nhfleet`` (``argv`` selects which sub-command to build)."""
    parser = argparse.ArgumentParser(
        prog="nhfleet",
        description="Distributed cooperative control of type (1,2) nonholonomic robots.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = _chosen_command(argv)
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help)
        if cmd.name == chosen:
            add_arguments, run = cmd.load()
            add_arguments(p)
            p.set_defaults(func=run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nhfleet`` console script."""
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"nhfleet: config error: {exc}", file=sys.stderr)
        return 2
    except SingularStateError as exc:
        print(f"nhfleet: singular state: {exc}", file=sys.stderr)
        return 3
    except FileNotFoundError as exc:
        what = f"{exc.filename}: no such file" if exc.filename else str(exc)
        print(f"nhfleet: {what}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
