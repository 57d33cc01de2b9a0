"""The image's health check: ``python3 /opt/nhfleet/healthcheck.py``.

The router is healthy once it accepts TCP connections on the port of its ``--listen``
endpoint (what its clients need: a Zenoh client that starts before the router listens dies
with ``Unable to connect``); any other fleet process is healthy while it runs. Exit 0
healthy, 1 not.
"""

from __future__ import annotations

import itertools
import socket
import sys
from pathlib import Path

__all__ = ["fleet_commands", "listen_port", "main"]


def fleet_commands() -> list[list[str]]:
    """Command lines of the container's ``nhfleet`` processes (not zombies)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if state != "Z" and any(a.endswith("nhfleet") for a in args[:2]) \
                and "healthcheck" not in " ".join(args):
            out.append(args)
    return out


def listen_port(args: list[str]) -> int | None:
    """The TCP/TLS port of a router command's first ``--listen``."""
    for flag, value in itertools.pairwise(args):
        if flag == "--listen" and value.split("/", 1)[0] in ("tcp", "tls"):
            try:
                return int(value.split("#")[0].rsplit(":", 1)[1])
            except (IndexError, ValueError):
                return None
    return None


def main() -> int:
    """Exit 0 if the container's fleet process is healthy."""
    commands = fleet_commands()
    if not commands:
        return 1
    for args in commands:
        if "router" in args[1:3]:
            port = listen_port(args) or 7447
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                    return 0
            except OSError:
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
