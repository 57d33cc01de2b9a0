"""The centralized reference solver: the whole fleet's closed loop in one process.

* ``model="z"`` integrates the transformed closed loop (4) under the law, as the paper did.
* ``model="plant"`` integrates every robot's plant (2), its input ``nu`` obtained from the
  law through the inverse feedback of (3) (:mod:`agents.plant_integrator`): the paper's
  claims tested on the robots themselves.

Without delay the loop is an ODE, solved by an adaptive Dormand-Prince 8(5,3) method.
With constant delays it is a DDE with the constant history ``z_j(s) = z_j(0)``, ``s <= 0``
(MATLAB ``dde23``'s default, which the paper used), solved exactly by the method of steps:
the time axis is cut at every breakpoint where the solution may lose smoothness (sums of
delays, up to :data:`BREAKPOINT_ORDER` terms) and at least every ``min tau``, so on each
segment the delayed arguments fall in already-solved segments, whose 7th-order dense
output serves as the history.
"""

from __future__ import annotations

import argparse
import bisect
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from agents.chained import chained_rhs, u_to_nu, z_to_q
from agents.plant_integrator import DEFAULT_DELTA, ChartSegment, PlantState, integrate_plant
from net.config.scenario import Scenario, load_scenario, warn_unproven

__all__ = ["Model", "ReferenceResult", "solve_reference", "breakpoints", "BREAKPOINT_ORDER",
           "run_reference", "add_arguments", "run"]

Array = NDArray[np.float64]
Model = Literal["z", "plant"]

#: Highest number of delays summed into a breakpoint: the solution of a DDE with a
#: constant history gains one order of smoothness per delay crossed, so past a few
#: orders a kink no longer limits an 8th-order method at the tolerances used here.
BREAKPOINT_ORDER = 6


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


def breakpoints(delays: Array, t_end: float, order: int = BREAKPOINT_ORDER) -> list[float]:
    """Times ``sum_k n_k tau_k < t_end`` with ``sum_k n_k <= order``, with 0 and ``t_end``,
    refined so that no segment is longer than the smallest positive delay."""
    taus = sorted({float(x) for x in np.ravel(delays) if x > 0})
    points = {0.0, float(t_end)}
    for r in range(1, order + 1 if taus else 1):
        for combo in itertools.combinations_with_replacement(taus, r):
            if sum(combo) < t_end:
                points.add(float(sum(combo)))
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


class _History:
    """Chained-form fleet state ``Z(s)`` from solved segments; ``Z(0)`` for ``s <= 0``."""

    def __init__(self, z0: Array) -> None:
        self.z0 = z0
        self.starts: list[float] = []
        self.evals: list[Callable[[float], Array]] = []

    def add(self, t0: float, z_at: Callable[[float], Array]) -> None:
        self.starts.append(t0)
        self.evals.append(z_at)

    def __call__(self, s: float) -> Array:
        if s <= 0.0 or not self.evals:
            return self.z0
        k = max(0, bisect.bisect_right(self.starts, s) - 1)
        return self.evals[k](s)


def solve_reference(
    scenario: Scenario,
    model: Model = "z",
    rtol: float = 1e-11,
    atol: float = 1e-12,
    chart_delta: float = DEFAULT_DELTA,
) -> ReferenceResult:
    """Integrate the scenario's closed loop accurately; see the module docstring.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    model : {"z", "plant"}
        Integrate the transformed system (4) or the real plants (2).
    rtol, atol : float
        Tolerances of the adaptive solver.
    chart_delta : float
        Margin below which a plant leaves the ``beta`` chart near the blow-up point
        (:mod:`agents.plant_integrator`); 0 keeps every robot in the ``beta`` chart.
    """
    if model not in ("z", "plant"):
        raise ValueError(f"model must be 'z' or 'plant', got {model!r}")
    law, tf, n, offsets = scenario.law, scenario.transform, scenario.n, scenario.offsets
    A, tau = law.adjacency, law.tau
    # Links grouped by delay: S = sum over delays d of (A on links of delay d) @ Z(t - d).
    groups = [(d, np.where(np.isclose(tau, d) & (A > 0), A, 0.0))
              for d in sorted({float(x) for x in tau[A > 0]})]
    history = _History(scenario.z0)

    def law_input(t: float, Z: Array) -> Array:
        S = np.zeros((n, 5))
        for d, Ad in groups:
            S += Ad @ (Z if d == 0.0 else history(t - d))
        return law.fleet_input(t, Z, S, tf)

    grid = scenario.time_grid()
    cuts = breakpoints(tau, float(grid[-1]))
    nfev = 0
    if model == "z":
        x = scenario.z0.reshape(-1).copy()

        def rhs(t: float, xx: Array) -> Array:
            Z = xx.reshape(n, 5)
            return chained_rhs(Z, law_input(t, Z), t, tf).reshape(-1)

        for a, b in itertools.pairwise(cuts):
            sol = solve_ivp(rhs, (a, b), x, method="DOP853", rtol=rtol, atol=atol,
                            dense_output=True)
            if not sol.success:
                raise RuntimeError(
                    f"reference solver failed on [{a:.3f}, {b:.3f}] s: {sol.message}"
                )
            nfev += sol.nfev
            history.add(a, lambda s, f=sol.sol: f(s).reshape(n, 5))
            x = sol.y[:, -1]
        z = np.stack([history(s) for s in grid])
        q = z_to_q(z, grid[:, None], tf, offsets)
    else:
        state = PlantState.from_q(scenario.q0)
        segments: list[ChartSegment] = []

        def keep(seg: ChartSegment) -> None:
            segments.append(seg)
            history.add(seg.t0, lambda s, g=seg: g.state(s).z(s, tf, offsets))

        def u_of(t: float, st: PlantState) -> Array:
            return law_input(t, st.z(t, tf, offsets))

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
    nu = u_to_nu(q, u, grid[:, None], tf, offsets)
    return ReferenceResult(t=grid, z=z, q=q, nu=nu, u=u, model=model, nfev=nfev)


# ---------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet reference``."""
    p.add_argument("config", help="scenario TOML file")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--model", choices=("z", "plant"), default="z",
                   help="integrate the transformed system (4) or the real plants (2)")
    p.add_argument("--rtol", type=float, default=1e-11, help="relative tolerance")
    p.add_argument("--atol", type=float, default=1e-12, help="absolute tolerance")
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
