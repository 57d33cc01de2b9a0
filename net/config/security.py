"""A secured fleet's security directory and identities (``nhfleet secure init`` writes it).

Every endpoint of a secured fleet is ``tls/`` and every process connects with its own
identity's Zenoh configuration (``DIR/<identity>/zenoh.json5``: ``robot-<i>``,
``bridge-<i>``, ``emulator``, ``recorder``, ``launcher``, ``operator``).
:mod:`nhfleet.net.config.runtime` re-exports every name and applies them to a run
(:func:`~nhfleet.net.config.runtime.secure_runtime`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from nhfleet.net.config.fields import config_error

__all__ = [
    "SERVICE_IDENTITIES",
    "ROUTER_IDENTITY",
    "SECURITY_MANIFEST",
    "CA_CERTIFICATE",
    "IDENTITY_CONFIG",
    "IDENTITY_CERTIFICATE",
    "IDENTITY_KEY",
    "ROUTER_USERS",
    "robot_identity",
    "bridge_identity",
    "secure_endpoint",
    "identity_config_path",
    "read_security_manifest",
    "check_identity_files",
    "process_identity",
]

# The layout of a security directory (``nhfleet secure init`` writes it, every process reads
# it): ``fleet.json`` and ``ca.pem`` at the top, one folder per identity holding ``cert.pem``,
# ``key.pem`` and ``zenoh.json5``; the router's folder also holds ``users.txt``.
#: The identities of a secured fleet besides the robots' ``robot-<i>``.
SERVICE_IDENTITIES: tuple[str, ...] = ("emulator", "recorder", "launcher", "operator")
#: The router's own folder of a security directory.
ROUTER_IDENTITY = "router"
#: What the security directory was made for (prefix, robots, identities), JSON.
SECURITY_MANIFEST = "fleet.json"
#: The fleet's certificate authority (its certificate only; the key is not kept).
CA_CERTIFICATE = "ca.pem"
#: An identity's Zenoh configuration (what ``zenoh.Config.from_file`` reads).
IDENTITY_CONFIG = "zenoh.json5"
#: An identity's certificate, signed by the fleet's CA.
IDENTITY_CERTIFICATE = "cert.pem"
#: An identity's private key (mode 0600).
IDENTITY_KEY = "key.pem"
#: The router's usrpwd dictionary, ``user:password`` per line (mode 0600).
ROUTER_USERS = "users.txt"
#: The fix every security-directory error names.
_SECURE_FIX = "write one with `nhfleet secure init CONFIG --out DIR`"
#: The identity of a fleet process, by ``nhfleet`` sub-command or by ``python -m`` module.
_ROLE_OF_COMMAND = {"run": "launcher", "emulator": "emulator", "recorder": "recorder"}
_ROLE_OF_MODULE = {"nhfleet.launcher": "launcher", "nhfleet.net.emulator": "emulator",
                   "nhfleet.recorder": "recorder", "nhfleet.bridge.estop": "operator"}
#: The processes that act for one robot but are not its agent: ``bridge-<i>``.
_BRIDGE_COMMAND, _BRIDGE_MODULE = "bridge", "nhfleet.bridge.process"


def robot_identity(i: int) -> str:
    """The identity of robot ``i``'s agent in a secured fleet: ``robot-<i>``."""
    return f"robot-{int(i)}"


def bridge_identity(i: int) -> str:
    """The identity of robot ``i``'s MAVLink bridge in a secured fleet: ``bridge-<i>``."""
    return f"bridge-{int(i)}"


def secure_endpoint(endpoint: str) -> str:
    """``endpoint`` with ``tcp/`` turned into ``tls/`` (other protocols unchanged)."""
    proto, sep, rest = endpoint.partition("/")
    return f"tls/{rest}" if sep and proto == "tcp" else endpoint


def identity_config_path(security_dir: str | Path, identity: str) -> Path:
    """``<security_dir>/<identity>/zenoh.json5``: the Zenoh configuration of ``identity``."""
    return Path(security_dir) / identity / IDENTITY_CONFIG


def read_security_manifest(security_dir: str | Path, where: str = "[runtime] security_dir",
                           source: str = "command line") -> dict[str, Any]:
    """The manifest of a security directory, checked: a directory holding ``fleet.json``
    (prefix, robots, identities) and ``ca.pem``.

    Raises
    ------
    ConfigError
        Naming ``where`` and ``nhfleet secure init`` as the fix.
    """
    d = Path(security_dir)
    if not d.is_dir():
        raise config_error(source, where, f"{d} is not a directory; {_SECURE_FIX}")
    try:
        manifest = json.loads((d / SECURITY_MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise config_error(source, where, f"{d / SECURITY_MANIFEST} is missing or unreadable "
                           f"({exc}); {_SECURE_FIX}") from None
    ok = (isinstance(manifest, dict) and isinstance(manifest.get("prefix"), str)
          and type(manifest.get("robots")) is int
          and isinstance(manifest.get("identities"), list))
    if not ok:
        raise config_error(source, where, f"{d / SECURITY_MANIFEST} is not a manifest of "
                           f"`nhfleet secure init`; {_SECURE_FIX}")
    if not (d / CA_CERTIFICATE).is_file():
        raise config_error(source, where, f"{d} has no {CA_CERTIFICATE}; {_SECURE_FIX}")
    return manifest


def check_identity_files(security_dir: str | Path, identity: str,
                         where: str = "[runtime] security_dir",
                         source: str = "command line") -> Path:
    """The Zenoh configuration of ``identity``, once its files are known to be there."""
    d = Path(security_dir) / identity
    for name in (IDENTITY_CONFIG, IDENTITY_CERTIFICATE, IDENTITY_KEY):
        if not (d / name).is_file():
            raise config_error(source, where, f"{security_dir} has no {identity}/{name}; "
                               f"{_SECURE_FIX}")
    return d / IDENTITY_CONFIG


def process_identity(args: argparse.Namespace) -> str | None:
    """The identity a fleet process connects as when security is on.

    ``--identity`` if given; else ``bridge-<i>`` for robot i's MAVLink bridge; else
    ``robot-<i>`` for an agent (``--robot i``); else the role of the ``nhfleet``
    sub-command or ``python -m`` module (``run``: ``launcher``, ``emulator``, ``recorder``,
    ``nhfleet.bridge.estop``: ``operator``); else None (a command that opens no session).
    """
    explicit = getattr(args, "identity", None)
    if explicit:
        return str(explicit)
    command = str(getattr(args, "command", "") or "")
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    module = str(getattr(spec, "name", "") or "")
    robot = getattr(args, "robot", None)
    if type(robot) is int:
        bridge = command == _BRIDGE_COMMAND or (not command and module == _BRIDGE_MODULE)
        return bridge_identity(robot) if bridge else robot_identity(robot)
    return _ROLE_OF_COMMAND.get(command) or _ROLE_OF_MODULE.get(module)
