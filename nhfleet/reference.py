"""The centralized reference solver: the whole fleet's closed loop in one process.

* ``model="z"`` integrates the transformed closed loop (4) under the law (17), (22), (27)
  or (31) (the consensus systems (18), (23), (28)), as the paper did.
* ``model="plant"`` integrates every robot's plant (2), its input ``nu`` obtained from the
  law through the inverse feedback of (3) (:mod:`nhfleet.agents.plant_integrator`): the paper's
  claims tested on the robots themselves.

Without delay the loop is an ODE, solved by an adaptive Dormand-Prince 8(5,3) method.
With constant delays it is a DDE with the constant history ``z_j(s) = z_j(0)``, ``s <= 0``
(MATLAB ``dde23``'s default, which the paper used), solved exactly by the method of steps:
the time axis is cut at every breakpoint where the solution may lose smoothness (sums of
delays, up to :data:`BREAKPOINT_ORDER` terms) and at least every ``min tau``, so on each
segment the delayed arguments fall in already-solved segments, whose 7th-order dense
output serves as the history.

What scales (``model="z"``). The neighbour sums ``S_i = sum_j a_ij z_j(t - tau_ij)`` are
sparse products over the law's CSR graph (:attr:`nhfleet.agents.law.Law.adjacency_sparse`), the
links grouped by distinct delay value: per right-hand side, one history evaluation per
distinct delay, vectorised over the senders of that delay (all robots for a common delay,
each receiver group's neighbours for per-receiver delays), so a common delay costs one
dense-output evaluation of the fleet state, never one per link. The dense output is kept
only for the last ``max tau`` (the DDE's memory) and the output grid is filled segment by
segment, so time and memory are linear in robots and links (plus the output arrays,
``T x N x 5``: choose ``output_dt_s`` accordingly). Many distinct delays cost one group
each per evaluation; past :data:`MAX_BREAKPOINT_SUMS` delay sums the breakpoint order is
lowered (see :func:`breakpoints`). Up to :data:`DENSE_COUPLING_MAX` robots the sums are
formed with dense matrices instead, the arithmetic of earlier versions (``coupling=``
chooses), and BLAS is held at one thread during a solve
(:func:`nhfleet.blas.one_blas_thread`). The solved past is :mod:`nhfleet.dde_history`'s.

``model="plant"`` shares the sums but not the rest:
:func:`~nhfleet.agents.plant_integrator.integrate_plant` watches one chart event per robot, the
whole history is kept and the output is built sample by sample, so its cost grows faster
than N: it is meant for small fleets (tens of robots).
"""

from __future__ import annotations

import argparse
import bisect
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.integrate import DOP853

from nhfleet.agents.chained import chained_rhs, u_to_nu, z_to_q
from nhfleet.agents.law import Law
from nhfleet.agents.plant_integrator import DEFAULT_DELTA, ChartSegment, PlantState, integrate_plant
from nhfleet.blas import one_blas_thread
from nhfleet.dde_history import History, StepHistory, step_of
from nhfleet.net.config import flags
from nhfleet.net.config.scenario import Scenario, load_scenario, warn_unproven

__all__ = ["Model", "CouplingMode", "ReferenceResult", "solve_reference", "breakpoints",
           "BREAKPOINT_ORDER", "MAX_BREAKPOINT_SUMS", "DENSE_COUPLING_MAX", "run_reference",
           "add_arguments", "run"]

Array = NDArray[np.float64]
Index = NDArray[np.intp]
Model = Literal["z", "plant"]
CouplingMode = Literal["auto", "sparse", "dense"]

#: Highest number of delays summed into a breakpoint: the solution of a DDE with a
#: constant history gains one order of smoothness per delay crossed, so past a few
#: orders a kink no longer limits an 8th-order method at the tolerances used here.
BREAKPOINT_ORDER = 6
#: Most delay sums :func:`breakpoints` enumerates at one order; with many distinct delays
#: the order is lowered until the sums fit (the kinks left out are of higher order, and
#: the adaptive step control sees them).
MAX_BREAKPOINT_SUMS = 20_000
#: Largest fleet whose neighbour sums ``solve_reference(coupling="auto")`` forms with dense
#: matrices (the arithmetic of earlier versions); above it they are sparse.
DENSE_COUPLING_MAX = 32


@dataclass(frozen=True)
class ReferenceResult:
    """A reference solution on the scenario's uniform grid."""

    t: Array
    z: Array
    q: Array
    nu: Array
    u: Array
    model: str
    nfev: int


def _delay_sums(taus: Sequence[float], t_end: float, order: int,
                limit: int) -> set[float] | None:
    """Every ``sum_k n_k tau_k < t_end`` with ``1 <= sum_k n_k <= order`` (each sum added in
    ascending order of the delays), or ``None`` past ``limit`` sums."""
    out: set[float] = set()
    stack = [(0, 0.0, 0)]
    count = 0
    while stack:
        first, partial, depth = stack.pop()
        if depth == order:
            continue
        for k in range(first, len(taus)):
            total = partial + taus[k]
            if total >= t_end:
                break  # the delays ascend: every later one is past t_end too
            out.add(total)
            count += 1
            if count > limit:
                return None
            stack.append((k, total, depth + 1))
    return out


def breakpoints(delays: Array, t_end: float, order: int = BREAKPOINT_ORDER) -> list[float]:
    """Times ``sum_k n_k tau_k < t_end`` with ``sum_k n_k <= order``, with 0 and ``t_end``,
    refined so that no segment is longer than the smallest positive delay.

    ``delays`` may hold any number of values (e.g. the per-link delays); only the distinct
    positive ones count. If more than :data:`MAX_BREAKPOINT_SUMS` sums fall before
    ``t_end`` the order is lowered until they fit (down to 0: the ``min tau`` grid alone).
    """
    taus = sorted({float(x) for x in np.ravel(delays) if x > 0})
    points = {0.0, float(t_end)}
    if taus:
        for r in range(order, -1, -1):
            sums = _delay_sums(taus, float(t_end), r, MAX_BREAKPOINT_SUMS)
            if sums is not None:
                points |= sums
                break
    grid = sorted(points)
    if not taus:
        return grid
    out = [grid[0]]
    for b in grid[1:]:
        pieces = int(np.ceil((b - out[-1]) / taus[0] - 1e-9))
        out.extend(np.linspace(out[-1], b, pieces + 1)[1:].tolist())
    tol = 1e-12 * max(1.0, t_end)
    merged = [out[0]]
    for b in out[1:]:
        if b - merged[-1] > tol:
            merged.append(b)
    merged[-1] = float(t_end)
    return merged


# ---------------------------------------------------------------------------- coupling
@dataclass(frozen=True)
class _Group:
    """The links of one delay value ``d``: ``S[rows] += M @ Z(t - d)[cols]``.

    ``rows`` / ``cols`` are ``None`` when they are every robot (no gather, no scatter);
    ``flat`` indexes the senders' five components in the flat fleet state. ``M`` is a CSR
    matrix, or a dense ``N x N`` array in the dense coupling.
    """

    d: float
    rows: Index | None
    cols: Index | None
    flat: Index | None
    M: Any


class _Coupling:
    """The delayed neighbour sums ``S_i = sum_j a_ij z_j(t - tau_ij)`` of the law, links
    grouped by exact delay value (ascending).

    ``dense=False``: sparse CSR blocks of the law's sparse graph, gathered on each group's
    senders and scattered on its receivers (linear in the links). ``dense=True``: one
    ``N x N`` matrix per delay, summed into ``S = 0 + sum_d A_d Z(t - d)`` exactly as the
    solver of earlier versions did (bit-identical results on small fleets).
    """

    def __init__(self, law: Law, dense: bool = False) -> None:
        A, tau = law.adjacency_sparse, law.tau_sparse.data
        n = law.n
        rows_all = np.repeat(np.arange(n), np.diff(A.indptr))
        self.n, self.dense = n, dense
        self.groups: list[_Group] = []
        for d in np.unique(tau):
            m = tau == d
            r, c, w = rows_all[m], A.indices[m], A.data[m]
            if dense:
                Md = np.zeros((n, n))
                Md[r, c] = w
                self.groups.append(_Group(float(d), None, None, None, Md))
                continue
            R, J = np.unique(r), np.unique(c)
            rows = None if R.size == n else R
            cols = None if J.size == n else J
            ri = r if rows is None else np.searchsorted(R, r)
            ci = c if cols is None else np.searchsorted(J, c)
            M = sp.csr_matrix((w, (ri, ci)), shape=(n if rows is None else R.size,
                                                     n if cols is None else J.size))
            M.sort_indices()
            flat = None if cols is None else (5 * cols[:, None] + np.arange(5)).ravel()
            self.groups.append(_Group(float(d), rows, cols, flat, M))
        self.delays = np.array([g.d for g in self.groups if g.d > 0])
        self.tau_max = float(self.delays.max()) if self.delays.size else 0.0

    def sums(self, t: Any, Z: Array, past: Callable[[Any, _Group], Array]) -> Array:
        """``S`` for the state ``Z`` (..., N, 5) at ``t`` (a float, or times (T, 1)
        matching ``Z``'s leading axis); ``past(s, group)`` gives ``Z(s)`` of the group's
        senders, shaped like ``Z[..., cols, :]``."""
        S: Array | None = np.zeros(Z.shape[:-2] + (self.n, 5)) if self.dense else None
        for g in self.groups:
            if g.d == 0.0:
                Zd = Z if g.cols is None else Z[..., g.cols, :]
            else:
                Zd = past(t - g.d, g)
            P = _product(g.M, Zd)
            if S is None and g.rows is None:
                S = P
                continue
            if S is None:
                S = np.zeros(Z.shape[:-2] + (self.n, 5))
            if g.rows is None:
                S += P
            else:
                S[..., g.rows, :] += P
        return np.zeros(Z.shape[:-2] + (self.n, 5)) if S is None else S


def _product(M: Any, Z: Array) -> Array:
    """``M @ Z`` for ``Z`` (J, 5) or, batched over time, (T, J, 5)."""
    if Z.ndim == 2:
        return np.asarray(M @ Z)
    if not sp.issparse(M):
        return np.stack([M @ Zt for Zt in Z])
    T, J, _ = Z.shape
    out = np.asarray(M @ Z.transpose(1, 0, 2).reshape(J, T * 5))
    return out.reshape(M.shape[0], T, 5).transpose(1, 0, 2)


# ---------------------------------------------------------------------------- the solver
def _solve_z(scenario: Scenario, coupling: _Coupling, grid: Array, cuts: list[float],
             rtol: float, atol: float) -> tuple[Array, Array, int]:
    """The closed loop (4) under the law by DOP853, segment by segment (method of steps);
    returns ``z`` (T, N, 5) and ``u`` (T, N, 3) on the grid and the evaluations used."""
    law, tf, n = scenario.law, scenario.transform, scenario.n
    delayed = coupling.delays.size > 0
    history = StepHistory(scenario.z0)

    def past(s: Any, g: _Group) -> Array:
        vals = history.at(s, g.flat)
        return vals.reshape(vals.shape[:-1] + (-1, 5))

    def rhs(t: float, xx: Array) -> Array:
        Z = xx.reshape(n, 5)
        u = law.fleet_input(t, Z, coupling.sums(t, Z, past), tf)
        return chained_rhs(Z, u, t, tf).reshape(-1)

    T = grid.size
    z = np.empty((T, n, 5))
    u = np.empty((T, n, 3))

    def fill(idx: Index, Zg: Array) -> None:
        """z and u at the grid points ``idx`` (their states ``Zg``, (len(idx), N, 5))."""
        s = grid[idx]
        z[idx] = Zg
        S = coupling.sums(s[:, None], Zg, lambda tt, g: past(tt[:, 0], g))
        u[idx] = law.fleet_input(s[:, None], Zg, S, tf)

    fill(np.array([0]), scenario.z0[None])  # s <= 0: the initial state itself
    done = 1  # grid points filled so far
    x = scenario.z0.reshape(-1).copy()
    nfev = 0
    for seg, (a, b) in enumerate(itertools.pairwise(cuts)):
        last = seg == len(cuts) - 2
        solver = DOP853(rhs, float(a), x, float(b), rtol=rtol, atol=atol)
        ts, steps = [float(a)], []
        while True:
            message = solver.step()
            if solver.status == "failed":
                raise RuntimeError(f"reference solver failed on [{a:.3f}, {b:.3f}] s: {message}")
            if delayed:
                steps.append(step_of(solver))
                ts.append(float(solver.t))
            else:
                # an ODE: the grid points of this step, (t_old, t], straight from its output
                hi = int(np.searchsorted(grid, solver.t, side="right"))
                if hi > done:
                    idx = np.arange(done, hi)
                    vals = step_of(solver).at(grid[idx], None)
                    fill(idx, vals.reshape(-1, n, 5))
                    done = hi
            if solver.status == "finished":
                break
        nfev += solver.nfev
        x = solver.y
        if delayed:
            history.add(ts, steps)
            # the grid points of this segment: a <= s < b (s <= b on the last one)
            hi = int(np.searchsorted(grid, b, side="right" if last else "left"))
            if hi > done:
                idx = np.arange(done, hi)
                fill(idx, history.at(grid[idx]).reshape(-1, n, 5))
                done = hi
            history.forget_before(float(b) - coupling.tau_max)
    if done < T:  # only if the grid ends past the last cut (it never does)
        raise RuntimeError("reference solver: the output grid was not filled")
    return z, u, nfev


def solve_reference(
    scenario: Scenario,
    model: Model = "z",
    rtol: float = 1e-11,
    atol: float = 1e-12,
    chart_delta: float = DEFAULT_DELTA,
    coupling: CouplingMode = "auto",
) -> ReferenceResult:
    """Integrate the scenario's closed loop accurately; see the module docstring.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    model : {"z", "plant"}
        Integrate the transformed system (4) (linear in robots and links) or the real
        plants (2) (small fleets).
    rtol, atol : float
        Tolerances of the adaptive solver.
    chart_delta : float
        Margin below which a plant leaves the ``beta`` chart near the blow-up point
        (:mod:`nhfleet.agents.plant_integrator`); 0 keeps every robot in the ``beta`` chart.
    coupling : {"auto", "sparse", "dense"}
        How the neighbour sums are formed: sparse products over the links, or one dense
        ``N x N`` matrix per delay value (the arithmetic of earlier versions, bit for bit).
        ``"auto"``: dense up to :data:`DENSE_COUPLING_MAX` robots, sparse above.

    Returns
    -------
    ReferenceResult
        ``t`` (T,), ``z`` (T, N, 5), ``q`` (T, N, 5), ``nu`` (T, N, 3), ``u`` (T, N, 3) on
        the scenario's grid, and ``nfev``, the right-hand-side evaluations used.
    """
    if model not in ("z", "plant"):
        raise ValueError(f"model must be 'z' or 'plant', got {model!r}")
    if coupling not in ("auto", "sparse", "dense"):
        raise ValueError(f"coupling must be 'auto', 'sparse' or 'dense', got {coupling!r}")
    tf, offsets = scenario.transform, scenario.offsets
    dense = coupling == "dense" or (coupling == "auto" and scenario.n <= DENSE_COUPLING_MAX)
    sums = _Coupling(scenario.law, dense=dense)
    grid = scenario.time_grid()
    cuts = breakpoints(sums.delays, float(grid[-1]))
    with one_blas_thread():
        if model == "z":
            z, u, nfev = _solve_z(scenario, sums, grid, cuts, rtol, atol)
            q = z_to_q(z, grid[:, None], tf, offsets)
        else:
            z, q, u, nfev = _solve_plant(scenario, sums, grid, cuts, rtol, atol, chart_delta)
    nu = u_to_nu(q, u, grid[:, None], tf, offsets)
    return ReferenceResult(t=grid, z=z, q=q, nu=nu, u=u, model=model, nfev=nfev)


def _solve_plant(scenario: Scenario, coupling: _Coupling, grid: Array, cuts: list[float],
                 rtol: float, atol: float,
                 chart_delta: float) -> tuple[Array, Array, Array, int]:
    """Every robot's plant (2) through the inverse feedback of (3), segment by segment."""
    law, tf, offsets = scenario.law, scenario.transform, scenario.offsets
    history = History(scenario.z0)

    def past(s: float, g: _Group) -> Array:
        Z = history(s)
        return Z if g.cols is None else Z[g.cols]

    def law_input(t: float, Z: Array) -> Array:
        return law.fleet_input(t, Z, coupling.sums(t, Z, past), tf)

    state = PlantState.from_q(scenario.q0)
    segments: list[ChartSegment] = []

    def keep(seg: ChartSegment) -> None:
        segments.append(seg)
        history.add(seg.t0, lambda s, g=seg: g.state(s).z(s, tf, offsets))

    def u_of(t: float, st: PlantState) -> Array:
        return law_input(t, st.z(t, tf, offsets))

    nfev = 0
    for a, b in itertools.pairwise(cuts):
        state, used = integrate_plant(state, a, b, u_of, tf, offsets, rtol=rtol, atol=atol,
                                      delta=chart_delta, on_segment=keep)
        nfev += used
    starts = [seg.t0 for seg in segments]
    states = [segments[max(0, bisect.bisect_right(starts, s) - 1)].state(s) if s > 0
              else PlantState.from_q(scenario.q0) for s in grid]
    q = np.stack([st.q() for st in states])
    z = np.stack([st.z(s, tf, offsets) for s, st in zip(grid, states, strict=True)])
    u = np.stack([law_input(s, zs) for s, zs in zip(grid, z, strict=True)])
    return z, q, u, nfev


# ---------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet reference``."""
    p.add_argument("config", help="scenario TOML file")
    p.add_argument("--out", required=True, type=flags.out_dir, help="output directory")
    p.add_argument("--model", choices=("z", "plant"), default="z",
                   help="integrate the transformed system (4) or the real plants (2)")
    p.add_argument("--rtol", type=flags.positive, default=1e-11, help="relative tolerance")
    p.add_argument("--atol", type=flags.positive, default=1e-12, help="absolute tolerance")
    p.add_argument("--allow-unproven", action="store_true",
                   help="run even if the graph or gains break the law's theorem")


def run_reference(
    config: str | Path,
    out: str | Path,
    *,
    model: str = "z",
    rtol: float = 1e-11,
    atol: float = 1e-12,
    allow_unproven: bool = False,
) -> tuple[Scenario, ReferenceResult, dict[str, Any]]:
    """Solve a scenario with the reference solver and write its run directory.

    Parameters
    ----------
    config : str or Path
        Scenario TOML file.
    out : str or Path
        Run directory to write (``trajectory.npz``, ``summary.json``).
    model : {"z", "plant"}
        Integrate the transformed system (4) or the real plants (2).
    rtol, atol : float
        Tolerances of the adaptive solver.
    allow_unproven : bool
        Run even if the graph or gains break the law's theorem.

    Returns
    -------
    tuple
        The scenario, the solver's result and the written summary.
    """
    from nhfleet.reference import solve_reference
    from nhfleet.runfiles import write_run

    scenario = load_scenario(config, allow_unproven=allow_unproven)
    warn_unproven(scenario)
    res = solve_reference(scenario, model=model, rtol=rtol, atol=atol)
    summary = write_run(
        out, scenario, res.t, res.z, res.q, res.nu, res.u,
        extra_summary={"producer": {"kind": "reference", "model": res.model, "nfev": res.nfev,
                                    "rtol": rtol, "atol": atol}},
    )
    return scenario, res, summary


def run(args: argparse.Namespace) -> int:
    """Run ``nhfleet reference``."""
    scenario, res, summary = run_reference(
        args.config, args.out, model=args.model, rtol=args.rtol, atol=args.atol,
        allow_unproven=args.allow_unproven)
    print(f"wrote {args.out}/trajectory.npz and summary.json "
          f"({res.t.size} samples, {scenario.n} robots, model {res.model})")
    print("final spread: " + ", ".join(f"{k} {v:.2e}" for k, v in summary["final_spread"].items()))
    return 0
