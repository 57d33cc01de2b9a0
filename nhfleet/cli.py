"""The ``nhfleet`` command line: one sub-command per entry of :data:`nhfleet.commands.COMMANDS`.

Only the chosen command's module is imported (figures pull in matplotlib, the runtime pulls
in Zenoh), so ``nhfleet --help`` and every other command stay fast.

Whatever goes wrong is one line on stderr, never a traceback: a bad flag (exit 2, from
:class:`~nhfleet.net.config.flags.OneLineParser`), a bad configuration or run file (2), a
path that cannot be read or written (2; a full disk 1), a session Zenoh refuses (1), a
Ctrl-C at any moment, while the command's modules are still being imported too (130).
"""

from __future__ import annotations

from nhfleet.interrupt import finish, quiet_imports

quiet_imports()  # first of all: a Ctrl-C from here on waits for the import it falls in

import errno  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

from nhfleet.agents.errors import NhfleetError, SingularStateError  # noqa: E402
from nhfleet.commands import COMMANDS  # noqa: E402

if TYPE_CHECKING:
    import argparse

__all__ = ["main", "build_parser", "os_error_line"]


def _chosen_command(argv: Sequence[str] | None) -> str | None:
    args = sys.argv[1:] if argv is None else list(argv)
    return next((a for a in args if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``nhfleet`` (``argv`` selects which sub-command to build)."""
    # imported here, in main's reach: it loads numpy (the configuration's field reader),
    # and a Ctrl-C meanwhile must end the command quietly
    from nhfleet.net.config.flags import OneLineParser

    parser = OneLineParser(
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


def os_error_line(exc: OSError) -> str:
    """An OSError as one line naming the path: ``<path>: <reason>``."""
    reason = exc.strerror or str(exc)
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    return f"{' -> '.join(names)}: {reason}" if names else reason


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nhfleet`` console script."""
    quiet_imports()  # an in-process caller (tests) imported this module long ago
    code = 130
    try:
        code = _main(argv)
    finally:
        if finish():  # a Ctrl-C in an import that the command outran
            code = 130
    return code


def _main(argv: Sequence[str] | None) -> int:
    prog = "nhfleet"
    try:
        try:
            args = build_parser(argv).parse_args(argv)
        except SystemExit as exc:  # --help, or a bad flag (said in one line): its status
            return exc.code if isinstance(exc.code, int) else 2
        prog = f"nhfleet {_chosen_command(argv)}"  # args.command may be a flag's value
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # also while numpy, Zenoh or matplotlib are being imported
        return 130
    except SingularStateError as exc:
        print(f"{prog}: singular state: {exc}", file=sys.stderr)
        return 3
    except NhfleetError as exc:  # ConfigError, RunFileError: the message names the fix
        kind = "config error" if type(exc).__name__ == "ConfigError" else "error"
        print(f"{prog}: {kind}: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        what = f"{exc.filename}: no such file" if exc.filename else str(exc)
        print(f"{prog}: {what}", file=sys.stderr)
        return 2
    except OSError as exc:  # a directory for a file, no permission, a full disk
        print(f"{prog}: {os_error_line(exc)}", file=sys.stderr)
        return 1 if exc.errno in _DISK_ERRNOS else 2
    except Exception as exc:
        # a session Zenoh refuses (no router, wrong credentials) is one line naming it
        if type(exc).__name__ != "ZError":
            raise
        reason = re.sub(r" at /\S+\.rs:\d+\.?$", "", " ".join(str(exc).split()))
        print(f"{prog}: Zenoh refused the session: {reason} (is the router running? check "
              "--connect and --secure)", file=sys.stderr)
        return 1


#: Errors of the disk itself rather than of the path given (exit status 1, not 2).
_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EIO)


if __name__ == "__main__":
    sys.exit(main())
