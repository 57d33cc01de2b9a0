"""The ``[runtime]`` and ``[network]`` tables of a scenario: how a networked run is run.

Layout (every field optional; the CLI flags of ``nhfleet run`` override ``[runtime]``)::

    [runtime]
    clock = "lockstep"          # "lockstep" (deterministic) or "realtime" (wall clock)
    time_scale = 1.0            # realtime: simulated seconds per wall second
    hold = "foh"                # "zoh" or "foh": how neighbour values are held
    period_s = 0.02             # control period, s
    prefix = "nhfleet/<name>"   # key prefix of this fleet
    connect = ["tcp/127.0.0.1:7447"]   # endpoints the processes connect to
    listen = ["tcp/127.0.0.1:7447"]    # endpoints the embedded router listens on
    zenoh_config = ""           # optional Zenoh JSON5 file (TLS, auth, ...)
    security_dir = ""           # `nhfleet secure init` output: TLS, usrpwd, access control
    rtol = 1e-10                # agent plant integration tolerances
    atol = 1e-11
    start_timeout_s = 60.0      # how long processes wait for each other at start

    [network]
    loss_probability = 0.0      # independent loss per message, in [0, 1]
    jitter_s = 0.0              # delay + uniform(-jitter, +jitter), clipped at >= 0
    stats_interval_s = 1.0      # how often the emulator publishes its statistics (wall s)
    [network.gilbert_elliott]   # bursty loss: two-state Markov chain per link
    p_good_to_bad = 0.0         # per message
    p_bad_to_good = 1.0
    loss_good = 0.0
    loss_bad = 1.0
    [[network.outages]]         # link j -> i down for start_s <= t < end_s (sim time)
    sender = 1
    receiver = 2
    start_s = 5.0
    end_s = 7.0

Delays are not here: they are the scenario's ``[delay]`` table, resolved into the per-link
matrix ``scenario.law.tau``.

Security (off unless ``security_dir`` or ``--secure DIR`` is given): ``DIR`` is what
``nhfleet secure init`` wrote, a CA, certificates, usrpwd credentials and the router's
access-control rules for one fleet (its prefix and robots). Every endpoint becomes ``tls/``
and every process connects with its own identity's Zenoh configuration
(``DIR/<identity>/zenoh.json5``: ``robot-<i>``, ``bridge-<i>``, ``emulator``,
``recorder``, ``launcher``, ``operator``); :func:`resolve_run` puts that file in
``zenoh_config`` and its name in ``identity``. A relative ``security_dir`` is relative to
the working directory, as ``zenoh_config`` is. The directory's layout and the identities
are :mod:`nhfleet.net.config.security`'s (every name re-exported here).
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from nhfleet.agents.errors import ConfigError
from nhfleet.net.config import flags
from nhfleet.net.config.fields import Table, config_error, endpoint_problem
from nhfleet.net.config.preflight import check_run
from nhfleet.net.config.scenario import (
    KNOWN_TABLES,
    Scenario,
    load_scenario,
    resolve_scenario_path,
)
from nhfleet.net.config.security import (
    _SECURE_FIX,
    CA_CERTIFICATE,
    IDENTITY_CERTIFICATE,
    IDENTITY_CONFIG,
    IDENTITY_KEY,
    ROUTER_IDENTITY,
    ROUTER_USERS,
    SECURITY_MANIFEST,
    SERVICE_IDENTITIES,
    bridge_identity,
    check_identity_files,
    identity_config_path,
    process_identity,
    read_security_manifest,
    robot_identity,
    secure_endpoint,
)
from nhfleet.net.config.sizes import whole_periods

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "DEFAULT_PREFIX_ROOT",
    "validate_prefix",
    "CLOCKS",
    "HOLDS",
    "RUNTIME_KEYS",
    "NETWORK_KEYS",
    "GilbertElliott",
    "Outage",
    "NetworkConfig",
    "RuntimeConfig",
    "load_runtime",
    "default_prefix",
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
    "process_identity",
]

#: Where the embedded router listens, and every process connects, unless told otherwise.
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
#: First chunk of the default prefix: ``nhfleet/<scenario name>``.
DEFAULT_PREFIX_ROOT = "nhfleet"


_PREFIX_RE = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")


def validate_prefix(prefix: str) -> str:
    """Return ``prefix`` if it is a usable key prefix (no wildcards, no empty chunks)."""
    if not isinstance(prefix, str) or not _PREFIX_RE.match(prefix):
        raise ValueError(
            f"key prefix {prefix!r} must be chunks of letters, digits, '_', '-', '.' "
            "separated by '/', without wildcards or a trailing '/'"
        )
    return prefix


#: The two clocks of a networked run.
CLOCKS: tuple[str, str] = ("lockstep", "realtime")
#: How an agent holds neighbour values between samples (:mod:`nhfleet.agents.sampled`).
HOLDS: tuple[str, str] = ("zoh", "foh")

# The field names live with the scenario loader, which refuses a typo on load.
RUNTIME_KEYS = KNOWN_TABLES["runtime"]
NETWORK_KEYS = KNOWN_TABLES["network"]
_GE_KEYS = {"p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"}
_OUTAGE_KEYS = {"sender", "receiver", "start_s", "end_s"}


@dataclass(frozen=True)
class GilbertElliott:
    """Bursty loss: a good/bad Markov chain per link, stepped once per message."""

    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0


@dataclass(frozen=True)
class Outage:
    """Link ``sender -> receiver`` is down for ``start_s <= t < end_s`` (sample time)."""

    sender: int
    receiver: int
    start_s: float
    end_s: float


@dataclass(frozen=True)
class NetworkConfig:
    """What the network emulator does to each message besides the configured delay."""

    loss_probability: float = 0.0
    jitter_s: float = 0.0
    stats_interval_s: float = 1.0
    gilbert_elliott: GilbertElliott | None = None
    outages: tuple[Outage, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "loss_probability": self.loss_probability,
            "jitter_s": self.jitter_s,
            "stats_interval_s": self.stats_interval_s,
            "gilbert_elliott": None if self.gilbert_elliott is None
            else vars(self.gilbert_elliott).copy(),
            "outages": [vars(o).copy() for o in self.outages],
        }


@dataclass(frozen=True)
class RuntimeConfig:
    """How a networked run is run; see the module docstring for the fields."""

    clock: str = "lockstep"
    time_scale: float = 1.0
    hold: str = "foh"
    period_s: float = 0.02
    prefix: str = ""
    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    zenoh_config: str | None = None
    security_dir: str | None = None
    identity: str | None = None
    rtol: float = 1e-10
    atol: float = 1e-11
    start_timeout_s: float = 60.0
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def with_overrides(self, **kw: Any) -> RuntimeConfig:
        """A copy with every non-None keyword applied, re-validated."""
        given = {k: v for k, v in kw.items() if v is not None}
        if "connect" in given:
            given["connect"] = tuple(given["connect"])
        if "listen" in given:
            given["listen"] = tuple(given["listen"])
        out = replace(self, **given)
        _validate(out, "command line")
        return out

    def steps(self, duration: float) -> int:
        """Number of control periods in ``duration`` (which must be a whole number of them)."""
        k = whole_periods(duration, self.period_s)
        if k is None:
            raise ConfigError(
                f"[runtime] period_s: the duration {duration} s is not a whole number of "
                f"control periods of {self.period_s} s"
            )
        return k

    def to_json(self) -> dict[str, Any]:
        return {
            "clock": self.clock, "time_scale": self.time_scale, "hold": self.hold,
            "period_s": self.period_s, "prefix": self.prefix, "connect": list(self.connect),
            "listen": list(self.listen), "zenoh_config": self.zenoh_config,
            "security_dir": self.security_dir, "identity": self.identity,
            "rtol": self.rtol, "atol": self.atol, "start_timeout_s": self.start_timeout_s,
            "network": self.network.to_json(),
        }


def default_prefix(scenario: Scenario) -> str:
    """``nhfleet/<scenario name>`` with characters a key chunk cannot hold replaced."""
    # ASCII only: str.isalnum() is true for '²' or 'é', which a key chunk cannot hold
    name = "".join(c if (c.isascii() and c.isalnum()) or c in "_-." else "_"
                   for c in scenario.name) or "fleet"
    return f"{DEFAULT_PREFIX_ROOT}/{name}"


def _validate(rc: RuntimeConfig, source: str) -> None:
    """Check a whole :class:`RuntimeConfig` (after the command line's overrides too)."""
    t = Table(source, "[runtime]", {
        name: getattr(rc, name) for name in ("clock", "hold", "time_scale", "period_s",
                                             "rtol", "atol", "start_timeout_s")})
    t.string("clock", choices=CLOCKS)
    t.string("hold", choices=HOLDS)
    for name in ("time_scale", "period_s", "rtol", "atol", "start_timeout_s"):
        t.number(name, positive=True)
    try:
        validate_prefix(rc.prefix)
    except ValueError as exc:
        raise config_error(source, "[runtime] prefix", str(exc)) from None
    for name in ("connect", "listen"):  # the command line's too (its flags check them first)
        for e in getattr(rc, name):
            problem = endpoint_problem(e)
            if problem is not None:
                raise config_error(source, f"[runtime] {name}", problem)
    if rc.security_dir is not None:
        read_security_manifest(rc.security_dir, source=source)
        # with security on, zenoh_config is the identity's own file (set by secure_runtime)
        own = None if rc.identity is None else identity_config_path(rc.security_dir,
                                                                    rc.identity)
        if rc.zenoh_config is not None and (own is None or Path(rc.zenoh_config) != own):
            raise config_error(source, "[runtime] zenoh_config",
                               "cannot be combined with security_dir (--secure): each "
                               f"identity's configuration is {rc.security_dir}/<identity>/"
                               f"{IDENTITY_CONFIG}; edit that file instead")


def secure_runtime(rc: RuntimeConfig, scenario: Scenario, identity: str | None,
                   source: str = "command line") -> RuntimeConfig:
    """``rc`` made to use its security directory: ``tls/`` endpoints and, for a process
    that connects (``identity`` given), that identity's Zenoh configuration.

    Raises
    ------
    ConfigError
        If the directory was written for another prefix or number of robots, or lacks the
        identity's files; the message names ``[runtime] security_dir`` and the fix.
    """
    if rc.security_dir is None:
        return rc
    where = "[runtime] security_dir"
    manifest = read_security_manifest(rc.security_dir, where, source)
    if manifest["prefix"] != rc.prefix or manifest["robots"] != scenario.n:
        raise config_error(source, where, (
            f"{rc.security_dir} was written for prefix {manifest['prefix']!r} and "
            f"{manifest['robots']} robots, this run has prefix {rc.prefix!r} and "
            f"{scenario.n} robots: write one for this fleet with `nhfleet secure init "
            f"CONFIG --out DIR --prefix {rc.prefix}`"))
    config = None
    if identity is not None:
        if identity not in manifest["identities"]:
            raise config_error(source, where, (
                f"{rc.security_dir} has no identity {identity!r} (it has "
                f"{', '.join(map(str, manifest['identities']))}); give --identity one of them, "
                f"or {_SECURE_FIX}"))
        config = str(check_identity_files(rc.security_dir, identity, where, source))
    out = replace(rc, identity=identity, zenoh_config=config,
                  connect=tuple(secure_endpoint(e) for e in rc.connect),
                  listen=tuple(secure_endpoint(e) for e in rc.listen))
    _validate(out, source)
    return out


def _network(t: Table, scenario: Scenario) -> NetworkConfig:
    # Unknown fields of [network] were refused when the scenario was loaded (KNOWN_TABLES).
    loss = t.number("loss_probability", 0.0, lo=0.0, hi=1.0)
    jitter = t.number("jitter_s", 0.0, lo=0.0)
    interval = t.number("stats_interval_s", 1.0, positive=True)
    ge = None
    if "gilbert_elliott" in t:
        g = t.sub("gilbert_elliott")
        g.refuse_unknown(_GE_KEYS)
        ge = GilbertElliott(
            p_good_to_bad=g.number("p_good_to_bad", 0.0, lo=0.0, hi=1.0),
            p_bad_to_good=g.number("p_bad_to_good", 1.0, lo=0.0, hi=1.0),
            loss_good=g.number("loss_good", 0.0, lo=0.0, hi=1.0),
            loss_bad=g.number("loss_bad", 1.0, lo=0.0, hi=1.0),
        )
    outages: list[Outage] = []
    raw_out = t.data.get("outages", [])
    if not isinstance(raw_out, list):
        raise config_error(t.source, "[[network.outages]]", "must be an array of tables")
    n = scenario.n
    links: set[tuple[int, int]] = set()
    if raw_out:
        li, lj, _ = link_arrays(scenario.law)
        links = set(zip((li + 1).tolist(), (lj + 1).tolist(), strict=True))
    for idx, o in enumerate(raw_out):
        where = f"[[network.outages]] #{idx + 1}"
        if not isinstance(o, dict):
            raise config_error(t.source, where,
                               "must be a table {sender, receiver, start_s, end_s}")
        ot = Table(t.source, where, o)
        bad = sorted(set(o) - _OUTAGE_KEYS)
        missing = sorted(_OUTAGE_KEYS - set(o))
        if bad or missing:
            raise ot.error((bad or missing)[0],
                           f"{'unknown' if bad else 'missing'} field; need {sorted(_OUTAGE_KEYS)}")
        sender = ot.integer("sender", lo=1, hi=n) if type(o["sender"]) is int else None
        receiver = ot.integer("receiver", lo=1, hi=n) if type(o["receiver"]) is int else None
        for key, v in (("sender", sender), ("receiver", receiver)):
            if v is None:
                raise ot.error(key, f"must be a robot number 1..{n}, got {o[key]!r}")
        assert sender is not None and receiver is not None
        if (receiver, sender) not in links:
            raise ot.error("sender", f"the graph has no link {sender} -> {receiver} "
                           f"(a_{receiver}{sender} = 0)")
        start = ot.number("start_s", 0.0, lo=0.0)
        end = ot.number("end_s", 0.0, lo=0.0)
        if not end > start:
            raise ot.error("end_s", f"must be > start_s ({start}), got {end}")
        outages.append(Outage(sender, receiver, start, end))
    return NetworkConfig(loss, jitter, interval, ge, tuple(outages))


def load_runtime(scenario: Scenario, check_files: bool = True) -> RuntimeConfig:
    """Validate the scenario's ``[runtime]`` and ``[network]`` tables.

    Parameters
    ----------
    scenario : Scenario
        The loaded scenario (its ``raw`` tables are read).
    check_files : bool
        Check that ``security_dir`` holds a security directory (``nhfleet secure init``,
        which writes it, does not).

    Raises
    ------
    ConfigError
        Naming the field, e.g. ``[network] loss_probability: must be in [0.0, 1.0]``.
    """
    source = scenario.source or scenario.name
    rt = Table.of(source, scenario.raw, "runtime")
    net = _network(Table.of(source, scenario.raw, "network"), scenario)
    rc = RuntimeConfig(
        clock=rt.string("clock", "lockstep"),
        time_scale=rt.number("time_scale", 1.0, positive=True),
        hold=rt.string("hold", "foh"),
        period_s=rt.number("period_s", 0.02, positive=True),
        prefix=rt.string("prefix", default_prefix(scenario)),
        connect=rt.endpoints("connect", (DEFAULT_ROUTER_ENDPOINT,)),
        listen=rt.endpoints("listen", (DEFAULT_ROUTER_ENDPOINT,)),
        zenoh_config=rt.string("zenoh_config", "") or None,
        security_dir=rt.string("security_dir", "") or None,
        rtol=rt.number("rtol", 1e-10, positive=True),
        atol=rt.number("atol", 1e-11, positive=True),
        start_timeout_s=rt.number("start_timeout_s", 60.0, positive=True),
        network=net,
    )
    _validate(rc if check_files else replace(rc, security_dir=None, zenoh_config=None),
              source)
    return rc


def min_link_delay(scenario: Scenario, network: NetworkConfig) -> float:
    """The smallest delay any message can see (``inf`` without links): the lookahead."""
    _, _, tau = link_arrays(scenario.law)
    if not tau.size:
        return math.inf
    return max(0.0, float(tau.min()) - network.jitter_s)


#: Above this many robots the links are read from the law's sparse matrices.
DENSE_LINKS_MAX = 2000


def link_arrays(law: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(i, j, tau_ij)`` of every link ``a_ij > 0``, 0-based, in row-major order.

    Small fleets read the dense matrices; large ones the sparse ones (no ``N x N`` array).
    """
    if law.n <= DENSE_LINKS_MAX:
        A = law.adjacency
        i, j = np.nonzero(A > 0)
        return i, j, law.tau[i, j]
    A = law.adjacency_sparse
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    keep = A.data > 0
    return rows[keep], A.indices[keep], np.asarray(law.tau_sparse.data)[keep]


def with_duration(scenario: Scenario, duration: float) -> Scenario:
    """The scenario run for ``duration`` s instead (a shorter test run of a paper case)."""
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration}")
    raw = dict(scenario.raw)
    raw["scenario"] = {**raw.get("scenario", {}), "duration_s": float(duration)}
    return replace(scenario, duration=float(duration), raw=raw)


def add_run_arguments(parser: argparse.ArgumentParser, *, config: bool = True) -> None:
    """The options every networked process shares (they must agree across a fleet)."""
    if config:
        parser.add_argument("config", help="scenario TOML file")
    parser.add_argument("--clock", choices=CLOCKS, default=None,
                        help="lockstep (deterministic, default) or realtime (wall clock)")
    parser.add_argument("--time-scale", type=flags.positive, default=None,
                        help="realtime: simulated seconds per wall-clock second")
    parser.add_argument("--hold", choices=HOLDS, default=None,
                        help="zoh: hold values and input; foh: extrapolate neighbours (default)")
    parser.add_argument("--period", type=flags.positive, default=None, metavar="SECONDS",
                        help="control period, s (default 0.02)")
    parser.add_argument("--duration", type=flags.positive, default=None, metavar="SECONDS",
                        help="run for this long instead of the scenario's duration_s")
    parser.add_argument("--prefix", default=None, help="key prefix of this fleet")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        type=flags.endpoint,
                        help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="Zenoh JSON5 configuration to start from (TLS, auth, ...)")
    parser.add_argument("--secure", default=None, metavar="DIR",
                        help="use the TLS certificates, credentials and access rules of DIR "
                        "(`nhfleet secure init`); default: [runtime] security_dir, else off")
    parser.add_argument("--identity", default=None, metavar="NAME",
                        help="with --secure: the identity to connect as (default: robot-<i> "
                        "for an agent, else the process's role)")
    parser.add_argument("--allow-unproven", action="store_true",
                        help="run even if the graph or gains break the law's theorem")


def resolve_run(args: argparse.Namespace, scenario: Scenario | None = None
                ) -> tuple[Scenario, RuntimeConfig]:
    """Scenario and runtime configuration from the shared options of :func:`add_run_arguments`.

    ``scenario``: the scenario already loaded from ``args.config`` (with
    ``args.allow_unproven``), as a fork server hands its children (loaded once, shared);
    ``--duration`` and the runtime options are still applied here.
    """
    if scenario is None:
        scenario = load_scenario(args.config, allow_unproven=args.allow_unproven)
    if args.duration is not None:
        scenario = with_duration(scenario, args.duration)
    secure = getattr(args, "secure", None)
    rc = load_runtime(scenario).with_overrides(
        clock=args.clock, time_scale=args.time_scale, hold=args.hold, period_s=args.period,
        prefix=args.prefix, connect=args.connect, zenoh_config=args.zenoh_config,
        listen=getattr(args, "listen", None),
        security_dir=None if secure is None else str(Path(secure).resolve()),
    )
    check_run(scenario, rc, duration_flag=args.duration is not None,
              period_flag=args.period is not None)
    if rc.security_dir is not None:
        rc = secure_runtime(replace(rc, security_dir=str(Path(rc.security_dir).resolve())),
                            scenario, process_identity(args),
                            "command line" if secure is not None else scenario.source)
    return scenario, rc


def run_arguments_of(args: argparse.Namespace) -> list[str]:
    """The command-line form of the shared options, to hand to child processes."""
    out = [str(resolve_scenario_path(args.config).resolve())]
    for flag, value in (("--clock", args.clock), ("--time-scale", args.time_scale),
                        ("--hold", args.hold), ("--period", args.period),
                        ("--duration", args.duration), ("--prefix", args.prefix),
                        ("--zenoh-config", args.zenoh_config),
                        ("--secure", None if getattr(args, "secure", None) is None
                         else str(Path(args.secure).resolve()))):
        if value is not None:
            out += [flag, repr(value) if isinstance(value, float) else str(value)]
    for ep in args.connect or ():
        out += ["--connect", ep]
    if args.allow_unproven:
        out.append("--allow-unproven")
    return out


__all__ += ["min_link_delay", "link_arrays", "DENSE_LINKS_MAX", "with_duration",
            "add_run_arguments", "resolve_run",
            "run_arguments_of", "secure_runtime", "check_identity_files"]
