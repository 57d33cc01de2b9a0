"""The reference solver at scale: wall time per fleet size and law, on generated scenarios.

:func:`bench_reference` builds, per ``N``, a sparse random graph of mean degree 4 with
:func:`nhfleet.generate.generate_data` (in memory, no file) and times
:func:`nhfleet.reference.solve_reference` with ``model="z"`` (the transformed closed loop
(4)) under

* law (22) without delay (Theorem 2; the random graph is a union of directed Hamiltonian
  cycles, Assumption 1), and
* law (31) with the common delay ``tau = 0.5 s`` (Theorem 4; a random bidirectional
  graph, Assumption 2),

30 s simulated, recorded every :data:`OUTPUT_DT_S` for every N (so that the output arrays
grow like N too, and the rows compare the solver's cost alone). A row passes when the
solve takes at most :data:`LIMIT_S` seconds of wall time. The cost is about linear in the
number of links (sparse neighbour sums, one history evaluation per distinct delay; see
:mod:`nhfleet.reference`): the ``us/link/eval`` column stays roughly constant. Timings on a
shared machine are noisy: read them as orders of magnitude and ratios within one run.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Sequence
from typing import Any

from nhfleet.generate import generate_data
from nhfleet.net.config.scenario import parse_scenario
from nhfleet.reference import solve_reference

__all__ = ["bench_reference", "CASES", "LIMIT_S", "DEGREE", "DURATION_S", "OUTPUT_DT_S"]

#: The laws measured: (equation, common delay in s or None).
CASES: tuple[tuple[int, float | None], ...] = ((22, None), (31, 0.5))
#: A solve passes when its wall time is at most this, s.
LIMIT_S = 30.0
#: Mean degree of the random graphs.
DEGREE = 4
#: Simulated time, s (``quick=True``: :data:`QUICK_DURATION_S`).
DURATION_S = 30.0
QUICK_DURATION_S = 3.0
#: Spacing of the recorded grid, s, the same for every N.
OUTPUT_DT_S = 0.1
#: Largest N of a quick run.
QUICK_MAX_N = 1000


def bench_reference(ns: Sequence[int] = (10, 100, 1000, 10000), quick: bool = False,
                    *, seed: int = 1, echo: bool = True) -> list[dict[str, Any]]:
    """Time the reference solver for each fleet size in ``ns`` under laws (22) and (31).

    Parameters
    ----------
    ns : sequence of int
        Fleet sizes (each >= 5, for a random graph of mean degree 4).
    quick : bool
        Sizes capped at :data:`QUICK_MAX_N` and :data:`QUICK_DURATION_S` simulated
        (a few seconds in all).
    seed : int
        Seed of the generated graphs and initial states.
    echo : bool
        Print one line per measurement as it is made.

    Returns
    -------
    list of dict
        One row per ``N`` and law: ``n``, ``law``, ``tau_s`` (None without delay),
        ``links``, ``wall_s`` (the solve alone), ``nfev``, ``passed`` (``wall_s <=
        LIMIT_S``), and ``duration_s``, ``samples``, ``build_s`` (generating and
        validating the scenario), ``us_per_link_eval`` (``wall_s / (links nfev)`` in
        microseconds), ``model``.
    """
    duration = QUICK_DURATION_S if quick else DURATION_S
    sizes = list(dict.fromkeys(min(int(n), QUICK_MAX_N) if quick else int(n) for n in ns))
    rows: list[dict[str, Any]] = []
    if echo:
        print(f"{'N':>6s} {'law':>4s} {'tau [s]':>7s} {'links':>7s} {'wall [s]':>9s} "
              f"{'nfev':>6s} {'us/link/eval':>12s}  ok (limit {LIMIT_S:g} s, {duration:g} s "
              "simulated, model z)", flush=True)
    for n in sizes:
        for law, tau in CASES:
            t0 = time.perf_counter()
            data = generate_data(n, "random", degree=DEGREE, seed=seed, law=law, delay=tau,
                                 duration=duration, check=False)
            data["scenario"]["output_dt_s"] = OUTPUT_DT_S
            sc = parse_scenario(data, source=f"<generated N={n} law {law}>")
            t1 = time.perf_counter()
            res = solve_reference(sc, model="z")
            wall = time.perf_counter() - t1
            row = {"n": n, "law": law, "tau_s": tau, "links": sc.law.links,
                   "wall_s": wall, "nfev": res.nfev, "passed": wall <= LIMIT_S,
                   "duration_s": duration, "samples": int(res.t.size),
                   "build_s": t1 - t0,
                   "us_per_link_eval": 1e6 * wall / (sc.law.links * max(res.nfev, 1)),
                   "model": "z"}
            rows.append(row)
            if echo:
                print(f"{n:6d} {law:4d} {tau or 0:7g} {row['links']:7d} {wall:9.2f} "
                      f"{res.nfev:6d} {row['us_per_link_eval']:12.3f}  "
                      f"{'yes' if row['passed'] else 'NO'}", flush=True)
            del res, sc, data
            gc.collect()
    return rows


if __name__ == "__main__":  # python -m nhfleet.bench_reference [--quick]
    import sys

    bench_reference(quick="--quick" in sys.argv[1:])
