"""``nhfleet secure init CONFIG --out DIR``: certificates, credentials and access rules.

Security is off unless asked for; this writes everything one fleet (one scenario, one key
prefix) needs to run with Zenoh's own mechanisms, nothing home-made:

* **mutual TLS**: a certificate authority (``ca.pem``; its key is not kept), a certificate
  for the router and one per identity, each with ``localhost`` / ``127.0.0.1`` (and every
  ``--host``) as subject alternative names and the identity as common name;
* **usrpwd**: a random password per identity, in that identity's Zenoh configuration, and
  the router's dictionary of them (``router/users.txt``);
* **access control** on the router, default deny, one subject per identity (its certificate
  common name *and* its user name) and one policy each (:func:`access_control`);
* one Zenoh JSON5 configuration per identity (``<identity>/zenoh.json5``, what
  ``zenoh.Config.from_file`` reads), the router's included.

Identities: ``robot-<i>`` (robot i's agent), ``bridge-<i>`` (robot i's MAVLink bridge),
``emulator``, ``recorder``, ``launcher`` (``nhfleet run``'s own session) and ``operator`` (a
person's tool: watch, stop, the emergency stop). Files that
hold a private key or a password are mode 0600. ``nhfleet run --secure DIR`` (or
``[runtime] security_dir = DIR``) then runs the fleet with them.

Layout::

    DIR/README.txt, fleet.json (prefix, robots, identities), ca.pem
    DIR/router/    cert.pem key.pem users.txt zenoh.json5
    DIR/<identity>/cert.pem key.pem zenoh.json5
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nhfleet.net.config import flags
from nhfleet.net.config.runtime import (
    CA_CERTIFICATE,
    DEFAULT_ROUTER_ENDPOINT,
    IDENTITY_CERTIFICATE,
    IDENTITY_CONFIG,
    IDENTITY_KEY,
    ROUTER_IDENTITY,
    ROUTER_USERS,
    SECURITY_MANIFEST,
    SERVICE_IDENTITIES,
    bridge_identity,
    load_runtime,
    robot_identity,
    secure_endpoint,
    validate_prefix,
)
from nhfleet.net.config.scenario import load_scenario

__all__ = ["identities", "access_control", "init_security", "add_arguments", "run"]

#: What every file written says produced it.
PRODUCER = "nhfleet secure init"
#: Subject alternative names every certificate carries.
DEFAULT_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")


def identities(robots: int) -> list[str]:
    """Every identity of a fleet of ``robots`` robots: the agents, their bridges, then the
    services."""
    return ([robot_identity(i) for i in range(1, robots + 1)]
            + [bridge_identity(i) for i in range(1, robots + 1)] + list(SERVICE_IDENTITIES))


def access_control(prefix: str, robots: int) -> dict[str, Any]:
    """The router's ``access_control`` section for one fleet: default deny, one policy per
    identity.

    Zenoh checks each message at the router, on the way in from a session (``ingress``) and
    on the way out to one (``egress``); a key expression is allowed only if the rule's key
    expressions include it. What each identity may do, ``P`` the prefix:

    * ``robot-<i>``: put ``P/robot/<i>/state`` and ``/status``; subscribe to and receive
      ``P/robot/<i>/inbox`` (its bundles), ``/clock`` and its vehicle's ``/bridge/pose``
      (the agent's ``--feedback``); hold the liveliness token ``P/robot/<i>/alive``; keep
      the cache of its recent states that Zenoh's advanced publisher declares under
      ``P/robot/<i>/state/@adv/**`` (its token, its queryable; the replies, each on
      ``P/robot/<i>/state``).
    * ``bridge-<i>``: put ``P/robot/<i>/bridge/status`` and ``/bridge/pose``; subscribe to
      and receive ``P/robot/<i>/state``, ``/clock``, ``P/control/stop`` and
      ``P/control/estop``; hold ``P/robot/<i>/bridge/alive``; ask the fleet (the emulator,
      the other bridges) for a latched emergency stop and answer it (query, queryable and
      reply on ``P/control/estop`` only).
    * ``emulator``: put ``P/robot/*/inbox``, ``P/robot/*/clock`` and ``P/emulator/*``;
      subscribe to and receive ``P/robot/*/state``, ``P/control/stop`` and
      ``P/control/estop``; hold ``P/emulator/alive``; watch the tokens ``P/robot/*/alive``
      and ``P/recorder/alive``; ask and answer for the estop latch, as the bridges do;
      answer a restarted recorder's query for the robots' recent states
      (``P/emulator/states/*``: queryable and reply).
    * ``recorder``: put ``P/recorder/*``; subscribe to and receive ``P/**``; hold
      ``P/recorder/alive``; ask and answer for the estop latch, as the bridges do; ask
      the emulator for the states it missed while restarting (query ``P/emulator/states/*``),
      and the robots' caches (watch and query ``P/robot/*/state/@adv/**``).
    * ``launcher``, ``operator``: subscribe to and receive ``P/**``; put ``P/control/stop``
      (the operator also ``P/control/estop``, and may query it: who holds the latch); query
      and watch the liveliness tokens of ``P/**`` (the launcher asks before a run whether a
      fleet holds the prefix).
    * everyone: learn of the subscribers declared under ``P/**`` (egress
      ``declare_subscriber``): a publisher whose session hears of no subscriber sends
      nothing, so without it no put would leave its session. It carries no payload.

    Nothing else, in particular nothing outside ``P``, and no query or queryable but the
    bridges', the emulator's, the recorder's and the operator's (a query only) on
    ``P/control/estop``, the emulator's recent states and the robots' state caches for
    the recorder.

    Parameters
    ----------
    prefix : str
        The fleet's key prefix.
    robots : int
        Number of robots (identities ``robot-1`` .. ``robot-<robots>``).

    Returns
    -------
    dict
        ``{enabled, default_permission, rules, subjects, policies}``.
    """
    validate_prefix(prefix)
    p = prefix
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, messages: Sequence[str], flow: str, keys: Sequence[str]) -> str:
        rules.append({"id": rid, "messages": list(messages), "flows": [flow],
                      "permission": "allow", "key_exprs": list(keys)})
        return rid

    learn = rule("all-learn-subscribers", ["declare_subscriber"], "egress", [f"{p}/**"])

    def policy(identity: str, ids: list[str]) -> None:
        policies.append({"id": f"{identity}-policy", "rules": [learn, *ids],
                         "subjects": [identity]})

    estop = f"{p}/control/estop"
    # a starting bridge asks the running ones whether the estop is latched: the query and
    # its reply on their way in (from a session) and out (to one), shared by every bridge
    latch = [rule(f"estop-latch-{flow}", ["query", "declare_queryable", "reply"],
                  flow, [estop]) for flow in ("ingress", "egress")]
    for i in range(1, robots + 1):
        me, r = robot_identity(i), f"{p}/robot/{i}"
        heard_by_agent = [f"{r}/inbox", f"{r}/clock", f"{r}/bridge/pose"]
        policy(me, [
            rule(f"{me}-put", ["put"], "ingress", [f"{r}/state", f"{r}/status"]),
            rule(f"{me}-subscribe", ["declare_subscriber"], "ingress", heard_by_agent),
            rule(f"{me}-receive", ["put"], "egress", heard_by_agent),
            rule(f"{me}-alive", ["liveliness_token"], "ingress", [f"{r}/alive"]),
            # its realtime state cache (nhfleet.net.session.declare_state_publisher)
            rule(f"{me}-cache", ["liveliness_token", "declare_queryable", "reply"], "ingress",
                 [f"{r}/state/@adv/**"]),
            rule(f"{me}-cache-reply", ["reply"], "ingress", [f"{r}/state"]),  # each sample's key
            rule(f"{me}-cache-asked", ["query"], "egress", [f"{r}/state/@adv/**"]),
        ])
        me = bridge_identity(i)
        heard_by_bridge = [f"{r}/state", f"{r}/clock", f"{p}/control/stop", estop]
        policy(me, [
            rule(f"{me}-put", ["put"], "ingress", [f"{r}/bridge/status", f"{r}/bridge/pose"]),
            rule(f"{me}-subscribe", ["declare_subscriber"], "ingress", heard_by_bridge),
            # a bridge started after the go asks the emulator for it on its clock key
            rule(f"{me}-go-ask", ["query"], "ingress", [f"{r}/clock"]),
            rule(f"{me}-go-answer", ["reply", "declare_queryable"], "egress", [f"{r}/clock"]),
            rule(f"{me}-receive", ["put"], "egress", heard_by_bridge),
            rule(f"{me}-alive", ["liveliness_token"], "ingress", [f"{r}/bridge/alive"]),
            *latch,
        ])
    heard = [f"{p}/robot/*/state", f"{p}/control/stop", estop]
    states = [f"{p}/emulator/states/*"]  # a restarted recorder asks for what it missed
    watched = [f"{p}/robot/*/alive", f"{p}/recorder/alive"]
    policy("emulator", [
        *latch,  # the emulator holds the estop latch for bridges started later
        rule("emulator-put", ["put"], "ingress",
             [f"{p}/robot/*/inbox", f"{p}/robot/*/clock", f"{p}/emulator/*"]),
        rule("emulator-subscribe", ["declare_subscriber"], "ingress", heard),
        rule("emulator-receive", ["put"], "egress", heard),
        rule("emulator-alive", ["liveliness_token"], "ingress", [f"{p}/emulator/alive"]),
        rule("emulator-watch", ["declare_liveliness_subscriber"], "ingress", watched),
        rule("emulator-watch-receive", ["liveliness_token"], "egress", watched),
        rule("emulator-states", ["declare_queryable", "reply"], "ingress", states),
        rule("emulator-states-asked", ["query"], "egress", states),
        rule("emulator-go", ["declare_queryable", "reply"], "ingress", [f"{p}/robot/*/clock"]),
        rule("emulator-go-asked", ["query"], "egress", [f"{p}/robot/*/clock"]),
    ])
    policy("recorder", [
        rule("recorder-put", ["put"], "ingress", [f"{p}/recorder/*"]),
        rule("recorder-subscribe", ["declare_subscriber"], "ingress", [f"{p}/**"]),
        rule("recorder-receive", ["put"], "egress", [f"{p}/**"]),
        rule("recorder-alive", ["liveliness_token"], "ingress", [f"{p}/recorder/alive"]),
        *latch,  # the recorder holds the estop latch too: a restarted emulator asks it
        rule("recorder-states-ask", ["query"], "ingress", states),
        rule("recorder-states-answer", ["reply"], "egress", states),
        # the robots' state caches: what it missed across a router restart or its own
        rule("recorder-caches", ["declare_liveliness_subscriber", "liveliness_query", "query"],
             "ingress", [f"{p}/robot/*/state/@adv/**"]),
        rule("recorder-caches-answer", ["liveliness_token", "reply"], "egress",
             [f"{p}/robot/*/state/@adv/**", f"{p}/robot/*/state"]),
    ])
    # the operator's tool asks who holds what it put
    ask = [rule("operator-estop-ask", ["query"], "ingress", [estop]),
           rule("operator-estop-answer", ["reply"], "egress", [estop])]
    for who in ("launcher", "operator"):
        policy(who, [
            *(ask if who == "operator" else []),
            rule(f"{who}-subscribe", ["declare_subscriber"], "ingress", [f"{p}/**"]),
            rule(f"{who}-receive", ["put"], "egress", [f"{p}/**"]),
            rule(f"{who}-stop", ["put"], "ingress",
                 [f"{p}/control/stop", *([estop] if who == "operator" else [])]),
            rule(f"{who}-watch", ["liveliness_query", "declare_liveliness_subscriber"],
                 "ingress", [f"{p}/**"]),
            rule(f"{who}-watch-receive", ["liveliness_token"], "egress", [f"{p}/**"]),
        ])
    subjects = [{"id": who, "cert_common_names": [who], "usernames": [who]}
                for who in identities(robots)]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ------------------------------------------------------------------ certificates


def _crypto() -> Any:
    """The ``cryptography`` modules (imported only by ``nhfleet secure``)."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - a dependency of the project
        raise SystemExit("nhfleet secure: the `cryptography` package is missing: "
                         "pip install cryptography") from None
    return argparse.Namespace(x509=x509, hashes=hashes, serialization=serialization, ec=ec,
                              EKU=ExtendedKeyUsageOID, NameOID=NameOID)


def _alt_name(c: Any, host: str) -> Any:
    try:
        return c.x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return c.x509.DNSName(host)


def _key_usage(c: Any, *, ca: bool) -> Any:
    return c.x509.KeyUsage(digital_signature=True, content_commitment=False,
                           key_encipherment=False, data_encipherment=False, key_agreement=False,
                           key_cert_sign=ca, crl_sign=ca, encipher_only=False,
                           decipher_only=False)


def _certificate(c: Any, subject: str, key: Any, issuer: Any | None, issuer_key: Any,
                 days: int, hosts: Sequence[str]) -> Any:
    """A certificate for ``key``: a CA's (``issuer`` None: self-signed) or a leaf's."""
    x509 = c.x509
    now = datetime.datetime.now(datetime.UTC)
    name = x509.Name([x509.NameAttribute(c.NameOID.COMMON_NAME, subject)])
    b = (x509.CertificateBuilder()
         .subject_name(name)
         .issuer_name(name if issuer is None else issuer.subject)
         .public_key(key.public_key())
         .serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5))
         .not_valid_after(now + datetime.timedelta(days=days))
         .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                        critical=False))
    if issuer is None:
        b = (b.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
             .add_extension(_key_usage(c, ca=True), critical=True))
    else:
        b = (b.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(_key_usage(c, ca=False), critical=True)
             .add_extension(x509.ExtendedKeyUsage([c.EKU.SERVER_AUTH, c.EKU.CLIENT_AUTH]),
                            critical=False)
             .add_extension(x509.SubjectAlternativeName([_alt_name(c, h) for h in hosts]),
                            critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                 issuer_key.public_key()), critical=False))
    return b.sign(issuer_key, c.hashes.SHA256())


def _pem(c: Any, cert: Any) -> bytes:
    return cert.public_bytes(c.serialization.Encoding.PEM)


def _key_pem(c: Any, key: Any) -> bytes:
    s = c.serialization
    return key.private_bytes(s.Encoding.PEM, s.PrivateFormat.PKCS8, s.NoEncryption())


# ------------------------------------------------------------------ files


def _write(path: Path, data: str | bytes, private: bool = False) -> None:
    """Write ``path``; a private one is created with mode 0600 (never readable by others)."""
    raw = data.encode() if isinstance(data, str) else data
    mode = 0o600 if private else 0o644
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)  # an existing file keeps its mode through O_CREAT
        os.write(fd, raw)
    finally:
        os.close(fd)


def _json5(header: str, doc: dict[str, Any]) -> str:
    """A JSON5 file: a comment line, then ``doc`` (JSON is JSON5)."""
    return f"// {header}\n{json.dumps(doc, indent=2)}\n"


def _client_config(out: Path, identity: str, password: str, prefix: str,
                   endpoint: str) -> dict[str, Any]:
    folder = out / identity
    files = {"transport/link/tls/root_ca_certificate": f"../{CA_CERTIFICATE}",
             "transport/link/tls/connect_certificate": IDENTITY_CERTIFICATE,
             "transport/link/tls/connect_private_key": IDENTITY_KEY}
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"], "tls": {
                "root_ca_certificate": str(out / CA_CERTIFICATE),
                "connect_certificate": str(folder / IDENTITY_CERTIFICATE),
                "connect_private_key": str(folder / IDENTITY_KEY),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            }},
            "auth": {"usrpwd": {"user": identity, "password": password}},
        },
        "metadata": {"nhfleet": {"identity": identity, "prefix": prefix, "files": files}},
    }


def _router_config(out: Path, prefix: str, robots: int, endpoint: str) -> dict[str, Any]:
    folder = out / ROUTER_IDENTITY
    files = {"transport/link/tls/root_ca_certificate": f"../{CA_CERTIFICATE}",
             "transport/link/tls/listen_certificate": IDENTITY_CERTIFICATE,
             "transport/link/tls/listen_private_key": IDENTITY_KEY,
             "transport/auth/usrpwd/dictionary_file": ROUTER_USERS}
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"], "tls": {
                "root_ca_certificate": str(out / CA_CERTIFICATE),
                "listen_certificate": str(folder / IDENTITY_CERTIFICATE),
                "listen_private_key": str(folder / IDENTITY_KEY),
                "enable_mtls": True,
            }},
            "auth": {"usrpwd": {"dictionary_file": str(folder / ROUTER_USERS)}},
        },
        "access_control": access_control(prefix, robots),
        "metadata": {"nhfleet": {"identity": ROUTER_IDENTITY, "prefix": prefix,
                                 "files": files}},
    }


def _readme(manifest: dict[str, Any]) -> str:
    p = manifest["prefix"]
    return f"""Security files of the fleet {p!r} ({manifest['robots']} robots), written by
`{PRODUCER}` on {manifest['created']}.

Use them:   nhfleet run CONFIG --out RUN --secure {manifest['dir']}
   or put   [runtime] security_dir = "{manifest['dir']}"   in the scenario.
Every process then connects over mutual TLS (tls/ endpoints) with its own identity's
zenoh.json5; the router (router/zenoh.json5) checks the certificate, the usrpwd password
(router/users.txt) and its access-control rules (default deny, in router/zenoh.json5).

Identities: {', '.join(manifest['identities'])}.
  robot-<i>  puts {p}/robot/<i>/state and /status only; receives only its own
             {p}/robot/<i>/inbox, /clock and /bridge/pose; holds the token
             {p}/robot/<i>/alive
  bridge-<i> puts {p}/robot/<i>/bridge/status and /pose only; hears robot i's state
             and clock, the stop and the emergency stop; asks the fleet (emulator,
             bridges) for a latched emergency stop and answers it; holds
             {p}/robot/<i>/bridge/alive
  emulator   puts the inboxes, the clocks and {p}/emulator/*; hears the states and
             the emergency stop, and holds its latch as the bridges do
  recorder   puts {p}/recorder/*; hears everything of the fleet; holds the
             emergency stop's latch; asks the emulator for the states it missed
  launcher,  hear everything of the fleet, query its liveliness, put
  operator   {p}/control/stop (the operator also puts and queries {p}/control/estop:
             `python -m nhfleet.bridge.estop`; for your own tools, e.g. a stock client:
             zenoh.Config.from_file("{manifest['dir']}/operator/zenoh.json5"))

Keep the directory private: */key.pem, */zenoh.json5 and router/users.txt (mode 0600)
hold private keys and passwords. The CA's key was not kept: to add a robot or renew, run
`{PRODUCER}` again (--force) and restart the fleet. Certificates are valid for
{manifest['days']} days, for the hosts {', '.join(manifest['hosts'])}. To run processes on
several hosts, copy ca.pem, fleet.json and each host's identity folders there (the files'
paths are re-pointed at wherever the directory is), and give the router's host with --host.
"""


def init_security(out: str | Path, prefix: str, robots: int, *, scenario: str = "",
                  hosts: Sequence[str] = (), days: int = 365, force: bool = False,
                  endpoint: str = DEFAULT_ROUTER_ENDPOINT) -> dict[str, Any]:
    """Write a fleet's security directory (see the module docstring for the layout).

    Parameters
    ----------
    out : str or Path
        The directory to write (created; an existing one that is not empty is refused
        unless ``force``).
    prefix : str
        The fleet's key prefix: the access rules name its keys.
    robots : int
        Number of robots.
    scenario : str
        The scenario's name, for the manifest.
    hosts : sequence of str
        Extra host names or IP addresses for the certificates (``localhost`` and
        ``127.0.0.1`` are always there).
    days : int
        Validity of the certificates.
    force : bool
        Overwrite an existing security directory.
    endpoint : str
        Where the generated configurations listen / connect (``tcp/`` becomes ``tls/``);
        nhfleet's processes replace it with their own ``--listen`` / ``--connect``.

    Returns
    -------
    dict
        The manifest written to ``fleet.json``.
    """
    validate_prefix(prefix)
    if robots < 1:
        raise ValueError(f"a fleet has at least one robot, got {robots}")
    if days < 1:
        raise ValueError(f"--days must be at least 1, got {days}")
    d = Path(out).resolve()
    if d.exists() and any(d.iterdir()):
        if not force:
            raise FileExistsError(f"{d} exists and is not empty; give --force to replace "
                                  "its security files")
        _remove_previous(d)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    c = _crypto()
    all_hosts = list(dict.fromkeys([*DEFAULT_HOSTS, *hosts]))
    ca_key = c.ec.generate_private_key(c.ec.SECP256R1())
    ca = _certificate(c, f"nhfleet CA {prefix}", ca_key, None, ca_key, days, all_hosts)
    _write(d / CA_CERTIFICATE, _pem(c, ca))
    tls_endpoint = secure_endpoint(endpoint)
    names = identities(robots)
    passwords = {who: secrets.token_urlsafe(24) for who in names}
    for who in [ROUTER_IDENTITY, *names]:
        folder = d / who
        folder.mkdir(exist_ok=True)
        os.chmod(folder, 0o700)
        key = c.ec.generate_private_key(c.ec.SECP256R1())
        cert = _certificate(c, who, key, ca, ca_key, days, all_hosts)
        _write(folder / IDENTITY_CERTIFICATE, _pem(c, cert))
        _write(folder / IDENTITY_KEY, _key_pem(c, key), private=True)
        if who == ROUTER_IDENTITY:
            _write(folder / ROUTER_USERS,
                   "".join(f"{u}:{pw}\n" for u, pw in passwords.items()), private=True)
            doc = _router_config(d, prefix, robots, tls_endpoint)
            header = f"{PRODUCER}: the router of fleet {prefix}"
        else:
            doc = _client_config(d, who, passwords[who], prefix, tls_endpoint)
            header = f"{PRODUCER}: identity {who} of fleet {prefix}"
        _write(folder / IDENTITY_CONFIG, _json5(header, doc), private=True)
    manifest = {
        "v": 1, "producer": PRODUCER, "prefix": prefix, "robots": int(robots),
        "scenario": scenario, "identities": names, "hosts": all_hosts, "days": int(days),
        "created": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "dir": str(d),
    }
    _write(d / SECURITY_MANIFEST, json.dumps(manifest, indent=2) + "\n")
    _write(d / "README.txt", _readme(manifest))
    return manifest


def _remove_previous(d: Path) -> None:
    """Remove what an earlier ``init`` wrote in ``d`` (only the files of its layout)."""
    try:
        old = json.loads((d / SECURITY_MANIFEST).read_text())
        folders = [ROUTER_IDENTITY, *[str(x) for x in old.get("identities", [])]]
    except (OSError, ValueError, AttributeError):
        folders = []
    for name in folders:
        folder = d / name
        if name and "/" not in name and folder.is_dir():
            shutil.rmtree(folder)
    for name in (SECURITY_MANIFEST, CA_CERTIFICATE, "README.txt"):
        (d / name).unlink(missing_ok=True)


# ------------------------------------------------------------------ command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet secure``."""
    parser.add_argument("action", choices=("init",),
                        help="init: write a CA, certificates, credentials, access rules and "
                        "one Zenoh configuration per identity")
    parser.add_argument("config", help="scenario TOML file (its robots and key prefix)")
    parser.add_argument("--out", default=None, metavar="DIR", type=flags.out_dir,
                        help="directory to write (default: the scenario's [runtime] "
                        "security_dir)")
    parser.add_argument("--prefix", default=None,
                        help="key prefix of the fleet (default: the scenario's)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME",
                        help="another host name or IP address of the router for the "
                        "certificates (repeatable; localhost and 127.0.0.1 are always in)")
    parser.add_argument("--days", type=flags.integer(1, 36500), default=365,
                        help="validity of the certificates, days (default 365)")
    parser.add_argument("--force", action="store_true",
                        help="replace the security files of an existing directory")
    parser.add_argument("--allow-unproven", action="store_true",
                        help="accept a scenario whose graph or gains break the law's theorem")


def run(args: argparse.Namespace) -> int:
    """``nhfleet secure init``: write the directory, say what is where."""
    scenario = load_scenario(args.config, allow_unproven=args.allow_unproven)
    rc = load_runtime(scenario, check_files=False)
    out = args.out or rc.security_dir
    if not out:
        print("nhfleet secure: give --out DIR (the scenario has no [runtime] security_dir)",
              file=sys.stderr)
        return 2
    prefix = args.prefix or rc.prefix
    try:
        validate_prefix(prefix)
        m = init_security(out, prefix, scenario.n, scenario=scenario.name, hosts=args.host,
                          days=args.days, force=args.force)
    except (ValueError, FileExistsError) as exc:
        print(f"nhfleet secure: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {m['dir']}: CA, router and {len(m['identities'])} identities "
          f"({m['identities'][0]} .. {m['identities'][-1]}) for prefix {prefix}; run with "
          f"`nhfleet run {args.config} --out DIR --secure {m['dir']}` (see "
          f"{m['dir']}/README.txt)")
    return 0
