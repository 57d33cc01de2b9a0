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
                 | robots + edges  ([[i, j, a_ij], ...], robots 1..N: a sparse graph)
    [delay]      tau_s | tau_i_s | tau_ij_s, history = "constant"
    [initial]    z | q  (N x 5)
    [formation]  offsets_m  (N x 2)

Large fleets. With ``[graph] robots = N`` and ``edges`` for more than
:data:`nhfleet.net.graph.NUMPY_LIMIT` robots the graph is built directly as a sparse matrix
(:class:`nhfleet.agents.law.Law` keeps it sparse; ``scipy.sparse`` is imported for it) and nothing
of size ``N x N`` is formed on load: the assumption checks are linear in the links,
``[delay] tau_s`` (common) and ``tau_i_s`` (per receiver) are applied to the links alone;
for at most that many robots the edges fill a dense matrix (at most 2 MB), which
:class:`nhfleet.agents.law.Law` handles with numpy alone, as a dense ``adjacency_per_s`` (loading a
small scenario imports no scipy, whichever way its graph is given). In both cases the resolved
configuration (:attr:`Scenario.raw`, written to ``summary.json``) records the delays as
given (``tau_s``, or ``tau_i_s`` as N values) instead of an ``N x N`` ``tau_ij_s``; a
dense ``tau_ij_s`` given with an edge list (itself ``N x N`` in the file) is recorded per
edge, ``tau_per_edge_s``, in the order of ``edges``. A scenario with a dense
``adjacency_per_s`` records ``tau_ij_s`` as an ``N x N`` matrix, as before.

Per-robot values given once for all robots: the gains ``p_per_s``, ``q_per_s``,
``k_per_s`` and the per-receiver delays ``tau_i_s`` accept one number for every robot;
``nu_limit_rad_s`` is one triple for the whole fleet already. The formation offsets and
the initial state have no such form: one offset for every robot is a mere shift of the
rendezvous point and one initial state for every robot is not a fleet, so both stay
``N x 2`` and ``N x 5``.
"""

from __future__ import annotations

import copy
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from nhfleet.agents.chained import Transform, q_to_z, require_regular, z_to_q
from nhfleet.agents.errors import AssumptionError, ConfigError, SingularStateError
from nhfleet.agents.law import EQUATIONS, PARAMETERS, Law
from nhfleet.net.config.bridge import BRIDGE_KEYS, parse_bridges
from nhfleet.net.config.fields import Table, config_error
from nhfleet.net.config.sizes import require_fits
from nhfleet.net.graph import NUMPY_LIMIT
from numpy.typing import NDArray

__all__ = ["ConfigError", "Scenario", "load_scenario", "parse_scenario", "resolve_scenario_path",
           "warn_unproven",
           "KNOWN_TABLES", "LAW_FIELDS"]

Array = NDArray[np.float64]


#: Tables a scenario may hold, each with the keys it accepts. ``[runtime]`` and
#: ``[network]`` are read and validated by the networked run (``nhfleet.net.config.runtime``);
#: their field names are here so that every loader refuses a typo.
KNOWN_TABLES: dict[str, set[str]] = {
    "scenario": {"name", "description", "duration_s", "output_dt_s", "seed"},
    "robot": {"l_r_m", "min_singular_margin", "nu_limit_rad_s"},
    "transform": {"rho_rad_s", "gamma1_s", "gamma2_s"},
    "law": {"equation", "p_per_s", "q_per_s", "k_per_s", "enforce_assumptions"},
    "graph": {"adjacency_per_s", "edges", "robots"},
    "delay": {"tau_s", "tau_i_s", "tau_ij_s", "history"},
    "initial": {"z", "q"},
    "formation": {"offsets_m"},
    "faults": {"on_robot_lost", "lost_timeout_s"},
    "runtime": {"clock", "time_scale", "hold", "period_s", "prefix", "connect", "listen",
                "zenoh_config", "security_dir", "rtol", "atol", "start_timeout_s"},
    "network": {"loss_probability", "jitter_s", "stats_interval_s", "gilbert_elliott",
                "outages"},
    # [[bridge]]: an array of tables, validated by nhfleet.net.config.bridge on load
    "bridge": BRIDGE_KEYS,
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

    def violations(self) -> list[str]:
        """The law's broken assumptions, named by this file's fields (empty if none)."""
        return self.law.violations(LAW_FIELDS)

    def time_grid(self) -> Array:
        """The uniform output grid ``0, dt, ..., duration``."""
        steps = round(self.duration / self.output_dt)
        return np.linspace(0.0, steps * self.output_dt, steps + 1)


#: How configuration messages name the law's parameters: the scenario file's fields.
LAW_FIELDS: dict[str, str] = {
    "adjacency": "[graph] adjacency_per_s",
    "p": "[law] p_per_s",
    "q": "[law] q_per_s",
    "k": "[law] k_per_s",
    "tau": "[delay] delays",
    "offsets": "[formation] offsets_m",
}
#: What lifts the assumption checks, appended to a refusal.
OVERRIDE_HINT = ("To run it anyway, set [law] enforce_assumptions = false "
                 "(or pass --allow-unproven).")


def _gains(law: Table, name: str, n: int) -> Array:
    if name not in law:
        return np.zeros(n)
    arr = law.per_robot(name, n)
    if np.any(arr < 0):
        raise law.error(name, "gains must be >= 0 (Theorems 2 and 4)")
    return arr


def _adjacency(graph: Table) -> tuple[Any, Array | None]:
    """``[graph] adjacency_per_s`` (dense N x N) or ``edges`` (``[[i, j, a_ij], ...]``).

    Returns the adjacency and the edge list itself (``None`` for a dense matrix). The
    adjacency is a dense array for ``adjacency_per_s``, and for ``edges`` of at most
    :data:`nhfleet.net.graph.NUMPY_LIMIT` robots (numpy alone); for more robots a sparse CSR matrix
    built straight from the edge list, never dense (``scipy.sparse`` imported here).
    """
    given = [k for k in ("adjacency_per_s", "edges") if k in graph]
    if not given:
        raise graph.error("adjacency_per_s", "is required (N x N weights), or give robots = N "
                          "and edges = [[i, j, a_ij], ...] (robots 1..N)")
    if len(given) > 1:
        raise graph.error("edges", "give adjacency_per_s or edges, not both")
    if given[0] == "adjacency_per_s":
        A = graph.matrix("adjacency_per_s", (None, None))
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise graph.error("adjacency_per_s", f"must be square N x N, got {A.shape}")
        if "robots" in graph and graph.integer("robots", lo=2) != A.shape[0]:
            raise graph.error("robots", f"adjacency_per_s is {A.shape[0]} x {A.shape[0]}: "
                              f"give robots = {A.shape[0]}, or leave robots out")
        return A, None
    n = graph.integer("robots", lo=2)
    E = graph.matrix("edges", (None, 3))
    ij = E[:, :2]
    if np.any(ij != np.round(ij)) or np.any(ij < 1) or np.any(ij > n):
        raise graph.error("edges", f"robot numbers i, j must be integers in 1..{n}")
    if np.any(E[:, 2] <= 0):
        raise graph.error("edges", "every weight a_ij must be > 0 (leave a link out instead)")
    i, j = ij[:, 0].astype(np.int64) - 1, ij[:, 1].astype(np.int64) - 1
    pairs = i * n + j
    if np.unique(pairs).size != pairs.size:
        raise graph.error("edges", "a link [i, j] is listed twice")
    if n <= NUMPY_LIMIT:
        D = np.zeros((n, n))
        D[i, j] = E[:, 2]
        return D, E
    import scipy.sparse as sp  # a large fleet: the graph stays sparse

    return sp.csr_matrix((E[:, 2], (i, j)), shape=(n, n)), E


def _delays(d: Table, n: int) -> tuple[Any, str | None, dict[str, Any]]:
    """The ``[delay]`` table as what :class:`Law` accepts for ``tau``, without N x N unless
    the file gives ``tau_ij_s``: ``None``, a common delay, ``N`` per-receiver delays or the
    ``N x N`` matrix; with the field it came from and the resolved ``history``."""
    given = [k for k in ("tau_s", "tau_i_s", "tau_ij_s") if k in d]
    if len(given) > 1:
        raise d.error(None, f"give only one of tau_s, tau_i_s, tau_ij_s (got {given})")
    history = d.string("history", "constant")
    if history != "constant":
        raise d.error(
            "history",
            f"only 'constant' (z_j(s) = z_j(0) for s <= 0, as dde23) is supported, got {history!r}",
        )
    tau: Any
    if not given:
        return None, None, {"history": history}
    if given[0] == "tau_s":
        tau = d.number("tau_s", nonneg=True)
    elif given[0] == "tau_i_s":
        tau = d.per_robot("tau_i_s", n)
    else:
        tau = d.matrix("tau_ij_s", (n, n))
    if np.any(np.asarray(tau) < 0):
        raise d.error(given[0], "delays must be >= 0 s")
    return tau, given[0], {"history": history}


def _raw_delay(law: Law, tau: Any, key: str | None, edge_list: Array | None,
               extra: dict[str, Any]) -> dict[str, Any]:
    """``[delay]`` of the resolved configuration: ``tau_ij_s`` (N x N) for a dense graph, as
    given (or per edge) for an edge list, so that it grows with the links, not N^2."""
    if edge_list is None:
        return {"tau_ij_s": law.tau.tolist(), **extra}
    if key is None:
        return dict(extra)
    if key == "tau_s":
        return {"tau_s": float(tau), **extra}
    if key == "tau_i_s":
        return {"tau_i_s": np.asarray(tau, dtype=float).tolist(), **extra}
    i = edge_list[:, 0].astype(np.int64) - 1
    j = edge_list[:, 1].astype(np.int64) - 1
    return {"tau_per_edge_s": np.asarray(tau, dtype=float)[i, j].tolist(), **extra}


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
    for table, value in data.items():
        if table not in KNOWN_TABLES:
            raise config_error(source, f"[{table}]",
                               f"unknown table; known: {sorted(KNOWN_TABLES)}")
        if isinstance(value, dict):
            Table(source, f"[{table}]", value).refuse_unknown(KNOWN_TABLES[table])

    def table(name: str) -> Table:
        return Table.of(source, data, name)

    sc, robot, law_t = table("scenario"), table("robot"), table("law")
    name = sc.string("name", Path(source).stem)
    duration = sc.number("duration_s", positive=True)
    output_dt = sc.number("output_dt_s", 0.01, positive=True)
    seed = sc.integer("seed", 0, lo=0)

    tr = table("transform")
    tf = Transform(
        l_r=robot.number("l_r_m", 0.5, positive=True),
        rho=tr.number("rho_rad_s", 1.0, positive=True),
        gamma1=tr.number("gamma1_s", 1.0, positive=True),
        gamma2=tr.number("gamma2_s", 1.0, positive=True),
    )
    min_margin = robot.number("min_singular_margin", 1e-6, positive=True)
    nu_limit = np.full(3, np.inf)
    if "nu_limit_rad_s" in robot:
        nu_limit = robot.matrix("nu_limit_rad_s", (3,))
        if np.any(nu_limit <= 0):
            raise robot.error("nu_limit_rad_s", "limits must be > 0 (use inf for none)")

    A, edge_list = _adjacency(table("graph"))
    n = A.shape[0]
    # the reference's time grid, before anything allocates it (or rounds 1e308 / dt)
    require_fits(duration, output_dt, n, where=f"{source}: {sc.where('duration_s')}",
                 step_name="output_dt_s", what="output samples")
    parse_bridges(data.get("bridge"), source, n)  # [[bridge]] tables, refused on load

    if "equation" not in law_t:
        raise law_t.error("equation", f"is required: one of {sorted(EQUATIONS)}")
    equation = law_t.data["equation"]
    if isinstance(equation, bool) or not isinstance(equation, int | float) \
            or equation not in EQUATIONS:
        raise law_t.error("equation", f"must be one of {sorted(EQUATIONS)}, got {equation!r}")
    enforce = law_t.boolean("enforce_assumptions", True) and not allow_unproven

    tau, tau_key, delay_extra = _delays(table("delay"), n)
    formation = table("formation")
    offsets = formation.matrix("offsets_m", (n, 2)) if "offsets_m" in formation else None

    gains = {key[0]: _gains(law_t, key, n) for key in ("p_per_s", "q_per_s", "k_per_s")}
    try:
        law = Law(equation=int(equation), adjacency=A, tau=tau, offsets=offsets, **gains)
    except ValueError as exc:
        raise ConfigError(f"{source}: {_named(str(exc))}") from None
    if enforce:
        try:
            law.require_assumptions(LAW_FIELDS, OVERRIDE_HINT)
        except AssumptionError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    init = table("initial")
    if ("z" in init) == ("q" in init):
        raise init.error(None, "give exactly one of z (N x 5, as the paper) or q (N x 5)")
    try:
        if "z" in init:
            z0 = init.matrix("z", (n, 5))
            try:
                q0 = z_to_q(z0, 0.0, tf, offsets)
            except SingularStateError as exc:
                raise SingularStateError(f"[initial] z: {exc}") from None
        else:
            q0 = init.matrix("q", (n, 5))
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
        "assumption_violations": law.violations(LAW_FIELDS),
    }
    raw["delay"] = _raw_delay(law, tau, tau_key, edge_list, delay_extra)
    raw["initial"] = {"z": z0.tolist(), "q": q0.tolist()}
    return Scenario(
        name=name,
        description=sc.string("description", ""),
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


def _named(message: str) -> str:
    """A message of the math layer with its parameter names replaced by the file's fields."""
    for key, text in PARAMETERS.items():
        message = message.replace(text, LAW_FIELDS[key])
    return message


def resolve_scenario_path(path: str | Path) -> Path:
    """The scenario file ``path`` names: on disk if it exists, else a shipped scenario.

    A path that names no file is looked up by its file name among the scenarios shipped
    as package data (``nhfleet.configs``), so ``configs/paper-case1-eq22.toml`` (or just
    ``paper-case1-eq22.toml``) works from an installed wheel in any folder. Anything else is
    returned unchanged, for the caller's own "no such file" message.
    """
    path = Path(path)
    if path.exists() or path.suffix != ".toml":
        return path
    from importlib import resources

    try:
        shipped = resources.files("nhfleet.configs") / path.name
    except ModuleNotFoundError:  # pragma: no cover - a source tree without the package
        return path
    return Path(str(shipped)) if shipped.is_file() else path


def load_scenario(path: str | Path, *, allow_unproven: bool = False) -> Scenario:
    """Read and validate a scenario TOML file (see :func:`parse_scenario`).

    ``path`` is resolved by :func:`resolve_scenario_path` (a shipped scenario by name).
    """
    path = resolve_scenario_path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scenario file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory; give a scenario TOML file, e.g. "
                          "configs/paper-case1-eq22.toml") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file (byte {exc.start} is not UTF-8); a "
                          "scenario is TOML text") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(data, str(path), allow_unproven=allow_unproven)


def warn_unproven(scenario: Scenario, who: str = "nhfleet") -> None:
    """Say on stderr that a run goes ahead although its theorem's assumptions fail."""
    for problem in scenario.violations():
        print(f"{who}: warning: running anyway: {problem}", file=sys.stderr, flush=True)
