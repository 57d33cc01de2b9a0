"""``nhfleet scenario``: write a scenario of N robots whose graph meets the law's assumptions.

::

    nhfleet scenario --robots N --graph ring|ring-chords|random|complete|star|line
                     [--degree D] [--seed S] [--law 17|22|27|31] [--delay T]
                     [--formation circle|line|grid] [--duration S] --out FILE

What is generated, and why it meets each theorem's assumption:

* **Laws (17), (22): Assumption 1** (a directed spanning tree, and balanced,
  ``1^T L = 0``). The graphs are directed, information flowing one way along each link,
  and balanced by construction: ``ring`` is the directed cycle (robot ``i`` hears robot
  ``i - 1``); ``ring-chords`` a directed circulant (robot ``i`` hears ``i - s`` for ``D``
  offsets ``s`` spread over ``1..N-1``, offset 1 among them); ``random`` the union of
  ``D`` random directed Hamiltonian cycles (each gives every robot in- and out-degree one,
  so the union is balanced and strongly connected; a link drawn twice carries both
  weights); ``complete`` every ordered pair. A directed ``star`` (the hub broadcasting)
  or ``line`` (a chain) has a spanning tree but is **not** balanced, and is balanced only
  if every link is matched by the reverse link of the same weight, i.e. bidirectional:
  that is Assumption 2's graph, so those requests are refused with the way out (law 27
  without ``--delay`` is law 17 on a bidirectional graph; law 31 is law 22).
* **Laws (27), (31): Assumption 2** (bidirectional with ``a_ij = a_ji``, strongly
  connected). ``ring``: the undirected cycle; ``ring-chords``: the symmetric circulant
  with ``D / 2`` offsets (``D`` even); ``random``: a random spanning tree plus random
  extra links up to ``N D / 2`` undirected links (mean degree ``D``; ``D >= 2 (N - 1) / N``
  for a connected graph); ``complete``, ``star`` (hub robot 1), ``line`` (path 1 - 2 - ...).
* **Weights**: one weight on every link, ``1 / (mean in-degree)``, so every graph has a
  mean in-degree of 1 (the paper's ``A1`` has in-degrees 1, 1, 1, 0.5): the consensus
  time scale stays that of the paper whatever ``N`` and ``D``.
* **Pinning** (22), (31): ``p_i = q_i = k_i = 1 /s`` on robots 1, 11, 21, ... (every
  tenth robot, at least one: the sums of Theorems 2 and 4 are > 0); (17), (27): none.
* **Delay**: ``--delay T`` writes the common delay ``[delay] tau_s = T`` (the paper's Case
  2), only for (27), (31); with (17), (22) it is refused, naming law 27 / 31.
* **Initial state**: ``z_i(0)`` uniform in ``[-1, 1]^5`` from ``--seed``, rounded to three
  decimals, each robot redrawn until both singular margins of the transformation (3),
  ``|sin(beta2 - beta1)|`` and ``|sin beta1 sin beta2|``, are at least
  :data:`MIN_MARGIN` (so ``|z(0)| <= 1`` and the state is well away from both singular
  sets). With ``--formation`` they are the barred coordinates (34) of the offsets.
* **Formation** offsets (Section 4): ``circle`` (radius ``max(1.5, N / pi)`` m: about
  2 m between neighbours), ``line`` (2 m apart along x), ``grid`` (``ceil(sqrt N)``
  columns, 2 m apart), all centred on the origin.
* **Size**: up to :data:`DENSE_MAX` robots the graph is the dense ``adjacency_per_s``
  matrix; above, ``[graph] robots`` and ``edges`` (linear in the links). The output grid
  spacing grows with ``N`` (:func:`output_step`) so that the recorded arrays stay below
  about :data:`MAX_SAMPLES` robot-samples. ``complete`` is refused above
  :data:`COMPLETE_MAX` robots (``N (N - 1)`` links).

Everything is reproducible from ``--seed`` (graph and initial state; it is also the
scenario's ``[scenario] seed``). :func:`generate_data` gives the scenario as the mapping
:func:`nhfleet.net.config.scenario.parse_scenario` reads (in memory, no file); :func:`generate`
the same as commented TOML text; both check that the result loads and meets its theorem.
A combination that cannot be made to meet it raises :class:`GenerateError`, and the command
exits with status 2 and the reason.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from nhfleet.agents.chained import Transform, singular_margins, z_to_q
from nhfleet.agents.errors import ConfigError
from nhfleet.agents.law import EQUATIONS
from nhfleet.net.config import flags
from nhfleet.net.config.preflight import check_run
from nhfleet.net.config.runtime import RuntimeConfig, load_runtime
from nhfleet.net.config.sizes import nearest_whole, whole_periods

__all__ = ["GRAPHS", "FORMATIONS", "LAWS", "DENSE_MAX", "COMPLETE_MAX", "MIN_MARGIN",
           "MAX_SAMPLES", "PIN_EVERY", "PIN_GAIN", "GenerateError", "output_step",
           "generate_data", "generate", "add_arguments", "run"]

Array = NDArray[np.float64]
Index = NDArray[np.int64]

#: Graph kinds of ``--graph``.
GRAPHS: tuple[str, ...] = ("ring", "ring-chords", "random", "complete", "star", "line")
#: Formation shapes of ``--formation``.
FORMATIONS: tuple[str, ...] = ("circle", "line", "grid")
#: The printed laws ``--law`` accepts.
LAWS: tuple[int, ...] = tuple(sorted(EQUATIONS))
#: Up to this many robots the graph is written as a dense matrix, above as an edge list.
DENSE_MAX = 30
#: Largest complete graph generated (``N (N - 1)`` links).
COMPLETE_MAX = 200
#: Smallest singular margin of a generated initial state.
MIN_MARGIN = 0.1
#: Bound on ``samples x robots`` of the recorded grid (``output_dt_s`` grows with N).
MAX_SAMPLES = 3_200_000
#: Every how many robots one is pinned under (22), (31), and with which gain (1/s).
PIN_EVERY = 10
PIN_GAIN = 1.0
#: Default ``--degree`` of ``random`` and ``ring-chords``.
DEFAULT_DEGREE = 4
_STEPS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class GenerateError(ConfigError):
    """A request the generator cannot turn into a scenario meeting its theorem."""


# ---------------------------------------------------------------------------- graphs
def _directed_law(law: int) -> bool:
    """Assumption 1 (17, 22): directed graphs; Assumption 2 (27, 31): bidirectional."""
    return EQUATIONS[law].assumption == 1


def _circulant(n: int, offsets: list[int], directed: bool) -> tuple[Index, Index]:
    """Robot ``i`` hears ``i - s`` (and ``i + s`` if bidirectional) for each offset."""
    shifts = list(offsets) + ([] if directed else [-s for s in offsets])
    i = np.tile(np.arange(n), len(shifts))
    j = np.concatenate([(np.arange(n) - s) % n for s in shifts])
    return i, j


def _chord_offsets(n: int, degree: int, directed: bool) -> list[int]:
    if directed:
        if not 2 <= degree <= n - 1:
            raise GenerateError(
                f"ring-chords under a directed law needs 2 <= --degree <= N - 1 = {n - 1} "
                f"(the ring plus at least one chord per robot), got {degree}; "
                "use --graph ring for the plain ring")
        return sorted({int(v) for v in np.round(np.linspace(1, n - 1, degree))})
    half = (n - 1) // 2
    if degree % 2 or not 4 <= degree <= 2 * half:
        raise GenerateError(
            f"ring-chords under a bidirectional law (Assumption 2) needs an even --degree "
            f"(each chord both ways) with 4 <= D <= {2 * half} for {n} robots, got {degree}; "
            "use --graph ring for the plain ring")
    m = degree // 2
    offs = sorted({int(v) for v in np.round(np.linspace(1, half, m))})
    return offs if len(offs) == m else list(range(1, m + 1))


def _random_directed(n: int, degree: int, rng: np.random.Generator) -> tuple[Index, Index]:
    """``degree`` random directed Hamiltonian cycles: balanced and strongly connected."""
    if not 1 <= degree <= n - 1:
        raise GenerateError(f"--degree must be in 1..{n - 1} for {n} robots, got {degree}")
    rows, cols = [], []
    for _ in range(degree):
        perm = rng.permutation(n)
        rows.append(np.roll(perm, -1))  # perm[m + 1] hears perm[m]
        cols.append(perm)
    return np.concatenate(rows), np.concatenate(cols)


def _random_bidirectional(n: int, degree: int,
                          rng: np.random.Generator) -> tuple[Index, Index]:
    """A random spanning tree plus random extra links: ``round(N D / 2)`` undirected links."""
    total = round(n * degree / 2)
    most = n * (n - 1) // 2
    if total < n - 1:
        raise GenerateError(
            f"a connected bidirectional graph of {n} robots needs at least N - 1 = {n - 1} "
            f"links, i.e. a mean degree >= 2 (N - 1) / N = {2 * (n - 1) / n:.3g}; "
            f"--degree {degree} gives {total}; use --degree 2 or more")
    if total > most:
        raise GenerateError(f"--degree {degree} asks for {total} links but {n} robots have "
                            f"only {most} pairs; use --degree <= {n - 1} or --graph complete")
    order = rng.permutation(n)
    parent = order[(rng.random(n - 1) * np.arange(1, n)).astype(np.int64)]
    a, b = order[1:], parent
    keys = set((np.minimum(a, b) * n + np.maximum(a, b)).tolist())
    need = total - len(keys)
    if need > 0 and total > most // 2:  # dense: draw among all free pairs
        iu, ju = np.triu_indices(n, 1)
        free = np.setdiff1d(iu.astype(np.int64) * n + ju, np.fromiter(keys, np.int64))
        keys.update(rng.choice(free, size=need, replace=False).tolist())
    while len(keys) < total:
        k = max(64, 2 * (total - len(keys)))
        x, y = rng.integers(0, n, k), rng.integers(0, n, k)
        for key in (np.minimum(x, y) * n + np.maximum(x, y))[x != y].tolist():
            if len(keys) >= total:
                break
            keys.add(key)
    arr = np.array(sorted(keys), dtype=np.int64)
    lo, hi = arr // n, arr % n
    return np.concatenate([lo, hi]), np.concatenate([hi, lo])


def _graph(kind: str, n: int, law: int, degree: int | None,
           rng: np.random.Generator) -> tuple[sp.csr_matrix, str]:
    """The adjacency (CSR, weights ``1 / mean in-degree``) and a sentence on why it meets
    the law's assumption."""
    directed = _directed_law(law)
    spec = EQUATIONS[law]
    takes_degree = kind in ("random", "ring-chords")
    if degree is not None and not takes_degree:
        raise GenerateError(f"--degree applies to --graph random and ring-chords only; "
                            f"a {kind} graph has a fixed degree")
    d = DEFAULT_DEGREE if degree is None else int(degree)
    if kind in ("star", "line") and directed:
        shape = ("a star broadcasting from hub robot 1" if kind == "star"
                 else "a chain 1 -> 2 -> ... -> N")
        ends = ("the hub hears no one but is heard by N - 1 robots"
                if kind == "star" else "robot 1 hears no one and robot N is heard by no one")
        raise GenerateError(
            f"law ({law}) relies on {spec.theorem}, Assumption 1 (a directed spanning tree "
            f"and balanced, 1^T L = 0): {shape} has a spanning tree but is not balanced "
            f"({ends}); a {kind} is balanced only if every link is matched by the reverse "
            f"link of the same weight, i.e. bidirectional, which is Assumption 2's graph: "
            f"use --law {27 if law == 17 else 31} (without --delay it is law {law} on a "
            "bidirectional graph), or --graph ring / ring-chords / random for a directed one")
    if kind == "ring":
        i, j = _circulant(n, [1], directed)
        why = ("the directed cycle: strongly connected (a spanning tree from every robot), "
               "every robot hears one and is heard by one (balanced)" if directed else
               "the undirected cycle: a_ij = a_ji, strongly connected")
    elif kind == "ring-chords":
        offs = _chord_offsets(n, d, directed)
        i, j = _circulant(n, offs, directed)
        why = (f"a directed circulant, robot i hears i - s for s in {offs}: offset 1 makes "
               "it strongly connected, every robot hears and is heard by the same number "
               "(balanced)" if directed else
               f"a symmetric circulant, robot i hears i +- s for s in {offs}: a_ij = a_ji, "
               "strongly connected through the ring")
    elif kind == "random":
        if directed:
            i, j = _random_directed(n, d, rng)
            why = (f"the union of {d} random directed Hamiltonian cycles: each gives every "
                   "robot in- and out-degree one (balanced), each alone is strongly connected")
        else:
            i, j = _random_bidirectional(n, d, rng)
            why = (f"a random spanning tree plus random links, mean degree {d}, every link "
                   "both ways with a_ij = a_ji: bidirectional and strongly connected")
    elif kind == "complete":
        if n > COMPLETE_MAX:
            raise GenerateError(
                f"a complete graph of {n} robots has N (N - 1) = {n * (n - 1)} links; "
                f"complete graphs are generated up to {COMPLETE_MAX} robots: use --graph "
                "random --degree D (or ring-chords) for a large fleet")
        i, j = np.nonzero(~np.eye(n, dtype=bool))
        why = "every ordered pair: a_ij = a_ji, strongly connected and balanced"
    elif kind == "star":
        leaves = np.arange(1, n)
        i = np.concatenate([np.zeros(n - 1, dtype=np.int64), leaves])
        j = np.concatenate([leaves, np.zeros(n - 1, dtype=np.int64)])
        why = "hub robot 1 and every leaf hear each other with a_ij = a_ji: connected"
    elif kind == "line":
        a = np.arange(n - 1)
        i, j = np.concatenate([a, a + 1]), np.concatenate([a + 1, a])
        why = "the path 1 - 2 - ... - N, every link both ways with a_ij = a_ji: connected"
    else:
        raise GenerateError(f"--graph must be one of {', '.join(GRAPHS)}, got {kind!r}")
    ones = np.ones(len(i))
    A = sp.csr_matrix((ones, (np.asarray(i), np.asarray(j))), shape=(n, n))
    A.sum_duplicates()
    A.sort_indices()
    weight = n / float(A.data.sum())  # 1 / mean in-degree, counting a double link twice
    A.data *= weight
    return A, why


# ---------------------------------------------------------------------------- the rest
def _formation(kind: str, n: int) -> Array:
    k = np.arange(n)
    if kind == "circle":
        r = max(1.5, n / math.pi)
        ang = 2 * math.pi * k / n
        off = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    elif kind == "line":
        off = np.column_stack([2.0 * (k - (n - 1) / 2), np.zeros(n)])
    elif kind == "grid":
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        off = np.column_stack([2.0 * (k % cols - (cols - 1) / 2),
                               2.0 * ((rows - 1) / 2 - k // cols)])
    else:
        raise GenerateError(f"--formation must be one of {', '.join(FORMATIONS)}, got {kind!r}")
    return np.round(off, 6) + 0.0


def _initial_z(n: int, rng: np.random.Generator, tf: Transform) -> Array:
    """``z(0)`` in ``[-1, 1]^5`` (three decimals), every robot at least :data:`MIN_MARGIN`
    from both singular sets of the transformation (3)."""
    z = np.round(rng.uniform(-1.0, 1.0, (n, 5)), 3) + 0.0
    for _ in range(1000):
        A = -(z[:, 3] + z[:, 2]) / (2 * tf.l_r)  # omega(0) = 0
        bad = np.abs(A) < 1e-3
        ok = ~bad
        if np.any(ok):
            with np.errstate(all="ignore"):
                q = z_to_q(z[ok], 0.0, tf)
            m1, m2 = singular_margins(q)
            bad[np.flatnonzero(ok)[(m1 < MIN_MARGIN) | (m2 < MIN_MARGIN)]] = True
        if not np.any(bad):
            return z
        z[bad] = np.round(rng.uniform(-1.0, 1.0, (int(bad.sum()), 5)), 3) + 0.0
    raise GenerateError("could not draw a regular initial state")  # pragma: no cover


def output_step(n: int, duration: float) -> float:
    """The output grid spacing: 0.01 s unless ``samples x robots`` would pass
    :data:`MAX_SAMPLES`, then the smallest of 0.02, 0.05, 0.1, ... s that keeps below it."""
    for dt in _STEPS:
        if (duration / dt + 1) * n <= MAX_SAMPLES:
            return dt
    return _STEPS[-1]


def _build(
    robots: int,
    graph: str = "ring",
    *,
    degree: int | None = None,
    seed: int = 0,
    law: int = 22,
    delay: float | None = None,
    formation: str | None = None,
    duration: float = 30.0,
    name: str | None = None,
    check: bool = True,
) -> tuple[dict[str, Any], str]:
    """:func:`generate_data` and the sentence on why its graph meets the assumption."""
    if isinstance(robots, bool) or int(robots) != robots or robots < 2:
        raise GenerateError(f"--robots must be an integer >= 2, got {robots!r}")
    n = int(robots)
    if law not in EQUATIONS:
        raise GenerateError(f"--law must be one of {', '.join(map(str, LAWS))}, got {law!r}")
    if graph not in GRAPHS:
        raise GenerateError(f"--graph must be one of {', '.join(GRAPHS)}, got {graph!r}")
    if not (math.isfinite(duration) and duration > 0):
        raise GenerateError(f"--duration must be a positive number of seconds, got {duration}")
    period = RuntimeConfig().period_s  # what `nhfleet run` will divide the duration by
    if whole_periods(duration, period) is None:
        raise GenerateError(f"--duration {duration:g} s is not a whole number of control "
                            f"periods of {period:g} s (the default [runtime] period_s): use "
                            f"{nearest_whole(duration, period)}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise GenerateError(f"--seed must be an integer >= 0, got {seed!r}")
    spec = EQUATIONS[law]
    if delay is not None:
        if not spec.delays:
            raise GenerateError(
                f"law ({law}) relies on {spec.theorem}, which assumes no communication "
                f"delay: use --law {27 if law == 17 else 31} for delayed links "
                f"({EQUATIONS[27 if law == 17 else 31].theorem}), or drop --delay")
        if not (math.isfinite(delay) and delay > 0):
            raise GenerateError(f"--delay must be a positive number of seconds, got {delay}")
    rng = np.random.default_rng(int(seed))
    A, why = _graph(graph, n, law, degree, rng)
    tf = Transform()
    z0 = _initial_z(n, rng, tf)
    tag = f"{graph}-n{n}-eq{law}" + (f"-tau{delay:g}" if delay else "") + (
        f"-{formation}" if formation else "")
    data: dict[str, Any] = {
        "scenario": {
            "name": name or f"generated-{tag}",
            "description": (f"Generated: law ({law}), {spec.theorem}, {n} robots, {graph} "
                            f"graph ({A.nnz} links)"
                            + (f", common delay {delay:g} s" if delay else "")
                            + (f", {formation} formation" if formation else "")),
            "duration_s": float(duration),
            "output_dt_s": output_step(n, float(duration)),
            "seed": int(seed),
        },
        "robot": {"l_r_m": tf.l_r},
        "transform": {"rho_rad_s": tf.rho, "gamma1_s": tf.gamma1, "gamma2_s": tf.gamma2},
        "law": {"equation": int(law)},
    }
    if spec.pinning:
        gains = np.zeros(n)
        gains[::PIN_EVERY] = PIN_GAIN
        for key in ("p_per_s", "q_per_s", "k_per_s"):
            data["law"][key] = gains.tolist()
    if n <= DENSE_MAX:
        data["graph"] = {"adjacency_per_s": A.toarray().tolist()}
    else:
        coo = A.tocoo()
        data["graph"] = {"robots": n, "edges": [
            [int(i) + 1, int(j) + 1, float(w)]
            for i, j, w in zip(coo.row, coo.col, coo.data, strict=True)]}
    if delay:
        data["delay"] = {"tau_s": float(delay), "history": "constant"}
    if formation is not None:
        data["formation"] = {"offsets_m": _formation(formation, n).tolist()}
    data["initial"] = {"z": z0.tolist()}
    if check:
        _check(data)
    return data, why


def generate_data(
    robots: int,
    graph: str = "ring",
    *,
    degree: int | None = None,
    seed: int = 0,
    law: int = 22,
    delay: float | None = None,
    formation: str | None = None,
    duration: float = 30.0,
    name: str | None = None,
    check: bool = True,
) -> dict[str, Any]:
    """The scenario as the mapping :func:`nhfleet.net.config.scenario.parse_scenario` reads.

    Parameters
    ----------
    robots : int
        N >= 2.
    graph : {"ring", "ring-chords", "random", "complete", "star", "line"}
        Graph kind; see the module docstring for what each is under each assumption.
    degree : int, optional
        Mean in-degree of ``random`` and ``ring-chords`` (default 4).
    seed : int
        Seed of the random graph and the initial state; also ``[scenario] seed``.
    law : {17, 22, 27, 31}
        The printed law (Theorems 1-4).
    delay : float, optional
        Common communication delay ``tau`` in s (laws 27 and 31 only).
    formation : {"circle", "line", "grid"}, optional
        Formation offsets (Section 4) instead of consensus / rendezvous.
    duration : float
        Simulated time, s.
    name : str, optional
        ``[scenario] name`` (default from the parameters).
    check : bool
        Parse the result and require ``law.violations() == []`` (default).

    Returns
    -------
    dict
        The TOML document as a mapping (what ``tomllib`` makes of :func:`generate`).

    Raises
    ------
    GenerateError
        For a combination that cannot meet the law's assumptions, or a bad parameter.
    """
    return _build(robots, graph, degree=degree, seed=seed, law=law, delay=delay,
                  formation=formation, duration=duration, name=name, check=check)[0]


def _check(data: dict[str, Any]) -> None:
    """Parse ``data`` as a scenario; it must load and meet its theorem."""
    from nhfleet.net.config.scenario import parse_scenario

    try:
        sc = parse_scenario(data, source="<generated>")
    except ConfigError as exc:  # pragma: no cover - a generator bug, not a user error
        raise GenerateError(f"the generated scenario does not load: {exc}") from None
    try:  # what `nhfleet check` and `nhfleet run` read besides: sizes, whole periods
        check_run(sc, load_runtime(sc, check_files=False))
    except ConfigError as exc:
        raise GenerateError(str(exc).replace("<generated>: ", "")) from None
    problems = sc.violations()
    if problems:  # pragma: no cover
        raise GenerateError("the generated scenario breaks its theorem: " + "; ".join(problems))


# ---------------------------------------------------------------------------- TOML text
def _num(x: float) -> str:
    return repr(float(x))  # the shortest text that reads back as the same float


def _row(values: Any) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def _wrapped(items: list[str], per_line: int, indent: str = "  ") -> str:
    lines = [indent + ", ".join(items[k:k + per_line]) + ","
             for k in range(0, len(items), per_line)]
    return "[\n" + "\n".join(lines) + "\n]"


def _vector(values: list[float]) -> str:
    if len(values) <= DENSE_MAX:
        return _row(values)
    return _wrapped([_num(v) for v in values], 16)


def generate(robots: int, graph: str = "ring", **kwargs: Any) -> str:
    """The scenario of :func:`generate_data` as commented TOML text (same arguments).

    ``tomllib.loads(generate(...)) == generate_data(...)``.
    """
    data, why = _build(robots, graph, **kwargs)
    sc, law_t = data["scenario"], data["law"]
    n = int(robots)
    eq = law_t["equation"]
    spec = EQUATIONS[eq]
    args = [f"--robots {n}", f"--graph {graph}"]
    for key, flag in (("degree", "--degree"), ("seed", "--seed"), ("law", "--law"),
                      ("delay", "--delay"), ("formation", "--formation"),
                      ("duration", "--duration")):
        if kwargs.get(key) is not None:
            args.append(f"{flag} {kwargs[key]}")
    out: list[str] = [
        f"# Generated by: nhfleet scenario {' '.join(args)}",
        f"# Law ({eq}), {spec.theorem}, Assumption {spec.assumption}"
        + (" (a directed spanning tree, balanced)." if spec.assumption == 1
           else " (bidirectional, strongly connected)."),
        f"# Graph: {why}.",
        "# Weights: one weight on every link, 1 / (mean in-degree): mean in-degree 1.",
        "",
        "[scenario]",
        f"name = \"{sc['name']}\"",
        f"description = \"{sc['description']}\"",
        f"duration_s = {_num(sc['duration_s'])}     # simulated time, s",
        f"output_dt_s = {_num(sc['output_dt_s'])}     # spacing of the recorded time grid, s",
        f"seed = {sc['seed']}                 # graph, initial state, network randomness",
        "",
        "[robot]",
        f"l_r_m = {_num(data['robot']['l_r_m'])}               # half-width of each robot, m",
        "",
        "[transform]",
        f"rho_rad_s = {_num(data['transform']['rho_rad_s'])}           # omega = rho sin t",
        f"gamma1_s = {_num(data['transform']['gamma1_s'])}            # gamma_1 of Eq. (3)",
        f"gamma2_s = {_num(data['transform']['gamma2_s'])}            # gamma_2 of Eq. (3)",
        "",
        "[law]",
        f"equation = {eq}             # {spec.theorem}",
    ]
    if spec.pinning:
        pinned = [str(i + 1) for i in range(0, n, PIN_EVERY)]
        shown = ", ".join(pinned[:6]) + (", ..." if len(pinned) > 6 else "")
        out.append(f"# pinning gains {_num(PIN_GAIN)} /s on robots {shown} (every "
                   f"{PIN_EVERY}th): the sums of Theorem {spec.theorem[-1]} are > 0")
        for key, what in (("p_per_s", "z1"), ("q_per_s", "z4"), ("k_per_s", "z5")):
            out.append(f"{key} = {_vector(law_t[key])}   # pinning of {what}, 1/s"
                       if n <= DENSE_MAX else f"{key} = {_vector(law_t[key])}")
    out += ["", "[graph]"]
    g = data["graph"]
    if "adjacency_per_s" in g:
        out.append("adjacency_per_s = [    # a_ij > 0 iff robot i hears robot j, 1/s")
        out += [f"  {_row(r)}," for r in g["adjacency_per_s"]]
        out.append("]")
    else:
        out.append(f"robots = {g['robots']}")
        out.append(f"# {len(g['edges'])} links [i, j, a_ij]: robot i hears robot j, a_ij in 1/s")
        items = [f"[{i}, {j}, {_num(w)}]" for i, j, w in g["edges"]]
        out.append("edges = " + _wrapped(items, 6))
    if "delay" in data:
        out += ["", "[delay]",
                f"tau_s = {_num(data['delay']['tau_s'])}             # common delay on "
                "every link, s",
                "history = \"constant\"     # z_j(s) = z_j(0) for s <= 0, as MATLAB dde23"]
    if "formation" in data:
        out += ["", "[formation]",
                f"offsets_m = [    # {kwargs.get('formation')}: (p_ix, p_iy), m (Section 4)"]
        out += [f"  {_row(r)}," for r in data["formation"]["offsets_m"]]
        out.append("]")
    out += ["", "[initial]",
            f"z = [    # z_i(0) in [-1, 1]^5, both singular margins >= {MIN_MARGIN}"
            + (" (barred, Eq. 34)" if "formation" in data else "")]
    out += [f"  {_row(r)}," + (f"   # robot {k + 1}" if n <= DENSE_MAX else "")
            for k, r in enumerate(data["initial"]["z"])]
    out.append("]")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet scenario``."""
    p.add_argument("--robots", type=flags.integer(2), required=True, metavar="N",
                   help="number of robots")
    p.add_argument("--graph", choices=GRAPHS, required=True, help="graph kind")
    p.add_argument("--degree", type=flags.integer(1), default=None, metavar="D",
                   help=f"mean in-degree of random / ring-chords (default {DEFAULT_DEGREE})")
    p.add_argument("--seed", type=flags.integer(0), default=0, metavar="S",
                   help="seed of the graph and the initial state (default 0)")
    p.add_argument("--law", type=int, choices=LAWS, default=22,
                   help="the paper's law: 17, 22 (Assumption 1), 27, 31 (Assumption 2)")
    p.add_argument("--delay", type=flags.positive, default=None, metavar="T",
                   help="common communication delay, s (laws 27 and 31 only)")
    p.add_argument("--formation", choices=FORMATIONS, default=None,
                   help="formation offsets (Section 4)")
    p.add_argument("--duration", type=flags.positive, default=30.0, metavar="S",
                   help="simulated time, s (default 30)")
    p.add_argument("--name", default=None, help="scenario name (default from the options)")
    p.add_argument("--out", required=True, metavar="FILE", type=flags.out_file(".toml"),
                   help="TOML file to write")


def run(args: argparse.Namespace) -> int:
    """Run ``nhfleet scenario``: write the file, or say why not (exit status 2)."""
    try:
        text = generate(args.robots, args.graph, degree=args.degree, seed=args.seed,
                        law=args.law, delay=args.delay, formation=args.formation,
                        duration=args.duration, name=args.name)
    except GenerateError as exc:
        print(f"nhfleet scenario: cannot generate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    spec = EQUATIONS[args.law]
    print(f"wrote {out}: {args.robots} robots, {args.graph} graph, law ({args.law}) "
          f"({spec.theorem}), meets Assumption {spec.assumption}")
    return 0
