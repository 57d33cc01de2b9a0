"""Benchmarks of the reference solver: run times and agreement, measured side by side.

``nhfleet bench [CONFIG ...]`` prints, per scenario, the wall time of ``--model z`` and
``--model plant``, their largest disagreement in ``z``, and the same for a plant
integration that never leaves the ``beta`` chart (what a plain adaptive solver on
``dq/dt = plant(q, F(q)^-1 u)`` achieves). Timings on a shared machine are noisy: read the
ratios within one run, not the absolute figures across runs.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from net.config.scenario import load_scenario
from nhfleet.reference import solve_reference

__all__ = ["run_bench", "add_arguments", "run"]

DEFAULT_CONFIGS = (
    "configs/paper-case1-eq17.toml",
    "configs/paper-case1-eq22.toml",
    "configs/paper-case2-eq31-tau0.5.toml",
    "configs/paper-case2-eq31-tau2.5.toml",
    "configs/case2-eq27-tau0.5.toml",
)


def _timed(fn):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    try:
        out = fn()
    except Exception as exc:  # a failing variant is a measurement, not a crash
        return None, time.perf_counter() - t0, f"{type(exc).__name__}: {str(exc)[:60]}"
    return out, time.perf_counter() - t0, ""


def run_bench(configs: Sequence[str | Path]) -> list[dict[str, object]]:
    """Measure every scenario; return one row per scenario (also printed)."""
    rows = []
    header = (f"{'scenario':28s} {'z [s]':>7s} {'plant [s]':>9s} {'ratio':>6s} "
              f"{'|dz| plant':>11s} {'|dz| beta-only':>15s}")
    print(header)
    print("-" * len(header))
    for path in configs:
        sc = load_scenario(path)
        ref, tz, _ = _timed(lambda sc=sc: solve_reference(sc, "z"))
        plant, tp, _ = _timed(lambda sc=sc: solve_reference(sc, "plant"))
        # chart_delta = 0: the integrator never leaves the beta chart.
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # the failure is the finding
            naive, _, err = _timed(lambda sc=sc: solve_reference(sc, "plant", chart_delta=0.0))
        dz = float(np.abs(plant.z - ref.z).max()) if plant is not None else float("nan")
        dn = f"{np.abs(naive.z - ref.z).max():.2e}" if naive is not None else "failed"
        row = {"scenario": sc.name, "z_s": tz, "plant_s": tp, "dz_plant": dz,
               "dz_beta_only": dn, "beta_only_error": err}
        rows.append(row)
        print(f"{sc.name:28s} {tz:7.2f} {tp:9.2f} {tp / tz:6.1f} {dz:11.2e} {dn:>15s}")
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet bench``."""
    p.add_argument("configs", nargs="*", default=list(DEFAULT_CONFIGS),
                   help="scenario files (default: the paper's cases)")


def run(args: argparse.Namespace) -> int:
    """Run ``nhfleet bench``."""
    run_bench(args.configs)
    return 0
