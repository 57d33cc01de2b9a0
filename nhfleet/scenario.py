"""Scenario files: TOML, every parameter named with its unit, validated on load.

A scenario fixes the fleet (robots, graph, delays, gains, offsets, initial state) and how
long to run it. The same file drives the reference solver and the networked run; runtime
and network options live in their own tables (``[runtime]``, ``[network]``) and are
validated by the modules that use them.

Layout (see ``configs/`` for complete examples)::

    [scenario]   name, description, duration_s, output_dt_s, seed
    [robot]      l_r_m, min_singular_margin, nu_limit_rad_s
    [transform]  rho_rad_s, gamma1_s, gamma2_s
    [law]        equation (17|22|27|31), p_per_s, q_per_s, k_per_s, enforce_assumptions
    [graph]      adjacency_per_s  (N x N, a_ij > 0 iff robot i hears robot j)
    [delay]      tau_s | tau_i_s | tau_ij_s, history = "constant"
    [initial]    z | q  (N x 5)
    [formation]  offsets_m  (N x 2)
"""

from __future__ import annotations

import copy
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.chained import SingularStateError, Transform, q_to_z, require_regular, z_to_q
from agents.law import EQUATIONS, AssumptionError, Law

__all__ = ["ConfigError", "Scenario", "load_scenario", "parse_scenario", "warn_unproven",
           "KNOWN_TABLES"]

Array = NDArray[np.float64]


class ConfigError(ValueError):
    """A scenario file is malformed; the message names the file, the field and the fix."""


#: Tables a scenario may hold, each with the keys it accepts. ``[runtime]`` and
#: ``[network]`` are read and validated by the networked run (``nhfleet.runtime_config``);
#: their field names are here so that every loader refuses a typo.
KNOWN_TABLES: dict[str, set[str]] = {
    "scenario": {"name", "description", "duration_s", "output_dt_s", "seed"},
    "robot": {"l_r_m", "min_singular_margin", "nu_limit_rad_s"},
    "transform": {"rho_rad_s", "gamma1_s", "gamma2_s"},
    "law": {"equation", "p_per_s", "q_per_s", "k_per_s", "enforce_assumptions"},
    "graph": {"adjacency_per_s"},
    "delay": {"tau_s", "tau_i_s", "tau_ij_s", "history"},
    "initial": {"z", "q"},
    "formation": {"offsets_m"},
    "runtime": {"clock", "time_scale", "hold", "period_s", "prefix", "connect", "listen",
                "zenoh_config", "rtol", "atol", "start_timeout_s"},
    "network": {"loss_probability", "jitter_s", "stats_interval_s", "gilbert_elliott",
                "outages"},
}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes
    ----------
    name : str
        Short name (used in reports).
    duration : float
        Simulated time, s.
    output_dt : float
        Spacing of the recorded uniform time grid, s.
    transform : Transform
        Constants of the transformation (3).
    law : Law
        The distributed law, its graph, delays, gains and offsets.
    z0, q0 : ndarray, shape (N, 5)
        Initial chained-form and plant states (each derived from the other).
    enforce_assumptions : bool
        Whether :meth:`Law.require_assumptions` was applied on load.
    nu_limit : ndarray, shape (3,)
        Actuator limits on ``|nu1|, |nu2|, |nu3|`` in rad/s (inf: none).
    min_singular_margin : float
        Smallest accepted distance to a singular set for the initial state.
    seed : int
        Seed of every random process of a run (loss, jitter).
    raw : dict
        The resolved configuration (defaults filled in), as written to ``summary.json``.
    """

    name: str
    description: str
    duration: float
    output_dt: float
    transform: Transform
    law: Law
    z0: Array
    q0: Array
    enforce_assumptions: bool
    nu_limit: Array
    min_singular_margin: float
    seed: int
    raw: dict[str, Any] = field(repr=False)
    source: str = ""

    @property
    def n(self) -> int:
        """Number of robots N."""
        return self.law.n

    @property
    def offsets(self) -> Array | None:
        """Formation offsets (N, 2) in m, or ``None``."""
        return self.law.offsets

    def time_grid(self) -> Array:
        """The uniform output grid ``0, dt, ..., duration``."""
        steps = round(self.duration / self.output_dt)
        return np.linspace(0.0, steps * self.output_dt, steps + 1)


class _Reader:
    """Reads typed fields from a TOML table with messages that name the field."""

    def __init__(self, source: str, data: dict[str, Any]) -> None:
        self.source = source
        self.data = data

    def error(self, where: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: {where}: {msg}")

    def table(self, name: str) -> dict[str, Any]:
        value = self.data.get(name, {})
        if not isinstance(value, dict):
            raise self.error(f"[{name}]", "must be a table")
        return value

    def number(
        self, table: str, key: str, default: float | None = None, *, positive: bool = False,
        nonneg: bool = False,
    ) -> float:
        t = self.table(table)
        where = f"[{table}] {key}"
        if key not in t:
            if default is None:
                raise self.error(where, "is required")
            return default
        value = t[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(where, f"must be a number, got {value!r}")
        value = float(value)
        if positive and not (math.isfinite(value) and value > 0):
            raise self.error(where, f"must be a positive finite number, got {value}")
        if nonneg and not (value >= 0):
            raise self.error(where, f"must be >= 0, got {value}")
        return value

    def matrix(self, table: str, key: str, shape: tuple[int | None, int | None]) -> Array:
        where = f"[{table}] {key}"
        value = self.table(table)[key]
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(where, "must be a rectangular array of numbers") from None
        fits = arr.ndim == len(shape) and all(
            want is None or got == want for got, want in zip(arr.shape, shape, strict=True)
        )
        if not fits:
            shown = " x ".join("N" if s is None else str(s) for s in shape)
            raise self.error(where, f"must be {shown} (got shape {arr.shape})")
        if not np.all(np.isfinite(arr)):
            raise self.error(where, "has a non-finite entry")
        return arr


def _gains(r: _Reader, name: str, n: int) -> Array:
    law = r.table("law")
    if name not in law:
        return np.zeros(n)
    value = law[name]
    if isinstance(value, int | float):
        arr = np.full(n, float(value))
    else:
        arr = r.matrix("law", name, (n,))
    if np.any(arr < 0):
        raise r.error(f"[law] {name}", "gains must be >= 0 (Theorems 2 and 4)")
    return arr


def _delays(r: _Reader, n: int) -> tuple[Array, dict[str, Any]]:
    d = r.table("delay")
    given = [k for k in ("tau_s", "tau_i_s", "tau_ij_s") if k in d]
    if len(given) > 1:
        raise r.error("[delay]", f"give only one of tau_s, tau_i_s, tau_ij_s (got {given})")
    history = d.get("history", "constant")
    if history != "constant":
        raise r.error(
            "[delay] history",
            f"only 'constant' (z_j(s) = z_j(0) for s <= 0, as dde23) is supported, got {history!r}",
        )
    if not given:
        tau = np.zeros((n, n))
    elif given[0] == "tau_s":
        tau = np.full((n, n), r.number("delay", "tau_s", nonneg=True))
    elif given[0] == "tau_i_s":
        tau = np.repeat(r.matrix("delay", "tau_i_s", (n,))[:, None], n, axis=1)
    else:
        tau = r.matrix("delay", "tau_ij_s", (n, n))
    if np.any(tau < 0):
        raise r.error(f"[delay] {given[0]}", "delays must be >= 0 s")
    return tau, {"history": history}


def parse_scenario(
    data: dict[str, Any], source: str = "<scenario>", *, allow_unproven: bool = False
) -> Scenario:
    """Validate a scenario given as a parsed TOML mapping.

    Parameters
    ----------
    data : dict
        The TOML document.
    source : str
        How errors name the document (usually its path).
    allow_unproven : bool
        Run a law even where its theorem's assumptions fail (same as
        ``law.enforce_assumptions = false``).

    Raises
    ------
    ConfigError
        For a malformed field, a state in a singular set or a broken assumption.
    """
    r = _Reader(source, data)
    for table, value in data.items():
        if table not in KNOWN_TABLES:
            raise r.error(f"[{table}]", f"unknown table; known: {sorted(KNOWN_TABLES)}")
        keys = KNOWN_TABLES[table]
        if isinstance(value, dict):
            unknown = sorted(set(value) - keys)
            if unknown:
                raise r.error(f"[{table}] {unknown[0]}", f"unknown field; known: {sorted(keys)}")

    sc = r.table("scenario")
    name = str(sc.get("name", Path(source).stem))
    duration = r.number("scenario", "duration_s", positive=True)
    output_dt = r.number("scenario", "output_dt_s", 0.01, positive=True)
    seed_f = r.number("scenario", "seed", 0, nonneg=True)
    if seed_f != int(seed_f):
        raise r.error("[scenario] seed", f"must be a non-negative integer, got {seed_f}")
    seed = int(seed_f)

    tf = Transform(
        l_r=r.number("robot", "l_r_m", 0.5, positive=True),
        rho=r.number("transform", "rho_rad_s", 1.0, positive=True),
        gamma1=r.number("transform", "gamma1_s", 1.0, positive=True),
        gamma2=r.number("transform", "gamma2_s", 1.0, positive=True),
    )
    min_margin = r.number("robot", "min_singular_margin", 1e-6, positive=True)
    nu_limit = np.full(3, np.inf)
    if "nu_limit_rad_s" in r.table("robot"):
        nu_limit = r.matrix("robot", "nu_limit_rad_s", (3,))
        if np.any(nu_limit <= 0):
            raise r.error("[robot] nu_limit_rad_s", "limits must be > 0 (use inf for none)")

    if "adjacency_per_s" not in r.table("graph"):
        raise r.error("[graph] adjacency_per_s", "is required (N x N weights)")
    A = r.matrix("graph", "adjacency_per_s", (None, None))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise r.error("[graph] adjacency_per_s", f"must be square N x N, got {A.shape}")
    n = A.shape[0]

    law_t = r.table("law")
    if "equation" not in law_t:
        raise r.error("[law] equation", f"is required: one of {sorted(EQUATIONS)}")
    equation = law_t["equation"]
    if isinstance(equation, bool) or equation not in EQUATIONS:
        raise r.error("[law] equation", f"must be one of {sorted(EQUATIONS)}, got {equation!r}")
    enforce = law_t.get("enforce_assumptions", True)
    if not isinstance(enforce, bool):
        raise r.error("[law] enforce_assumptions", f"must be true or false, got {enforce!r}")
    enforce = enforce and not allow_unproven

    tau, delay_extra = _delays(r, n)
    offsets = None
    if "offsets_m" in r.table("formation"):
        offsets = r.matrix("formation", "offsets_m", (n, 2))

    gains = {name[0]: _gains(r, name, n) for name in ("p_per_s", "q_per_s", "k_per_s")}
    try:
        law = Law(equation=int(equation), adjacency=A, tau=tau, offsets=offsets, **gains)
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    if enforce:
        try:
            law.require_assumptions()
        except AssumptionError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    init = r.table("initial")
    if ("z" in init) == ("q" in init):
        raise r.error("[initial]", "give exactly one of z (N x 5, as the paper) or q (N x 5)")
    try:
        if "z" in init:
            z0 = r.matrix("initial", "z", (n, 5))
            try:
                q0 = z_to_q(z0, 0.0, tf, offsets)
            except SingularStateError as exc:
                raise SingularStateError(f"[initial] z: {exc}") from None
        else:
            q0 = r.matrix("initial", "q", (n, 5))
            require_regular(q0, min_margin, what="[initial] q")
            z0 = q_to_z(q0, 0.0, tf, offsets)
        require_regular(q0, min_margin, what="[initial] z (mapped to q)")
    except SingularStateError as exc:
        raise ConfigError(f"{source}: {exc}") from None

    raw = copy.deepcopy(data)
    raw.setdefault("scenario", {}).update(
        name=name, duration_s=duration, output_dt_s=output_dt, seed=seed
    )
    raw.setdefault("robot", {}).update(l_r_m=tf.l_r, min_singular_margin=min_margin)
    raw.setdefault("transform", {}).update(
        rho_rad_s=tf.rho, gamma1_s=tf.gamma1, gamma2_s=tf.gamma2
    )
    raw["law"] = {
        "equation": law.equation,
        "theorem": law.theorem,
        "p_per_s": law.p.tolist(),
        "q_per_s": law.q.tolist(),
        "k_per_s": law.k.tolist(),
        "enforce_assumptions": enforce,
        "assumption_violations": law.violations(),
    }
    raw["delay"] = {"tau_ij_s": law.tau.tolist(), **delay_extra}
    raw["initial"] = {"z": z0.tolist(), "q": q0.tolist()}
    return Scenario(
        name=name,
        description=str(sc.get("description", "")),
        duration=duration,
        output_dt=output_dt,
        transform=tf,
        law=law,
        z0=z0,
        q0=q0,
        enforce_assumptions=enforce,
        nu_limit=nu_limit,
        min_singular_margin=min_margin,
        seed=seed,
        raw=raw,
        source=source,
    )


def load_scenario(path: str | Path, *, allow_unproven: bool = False) -> Scenario:
    """Read and validate a scenario TOML file (see :func:`parse_scenario`)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scenario file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(data, str(path), allow_unproven=allow_unproven)


def warn_unproven(scenario: Scenario, who: str = "nhfleet") -> None:
    """Say on stderr that a run goes ahead although its theorem's assumptions fail."""
    for problem in scenario.law.violations():
        print(f"{who}: warning: running anyway: {problem}", file=sys.stderr, flush=True)
