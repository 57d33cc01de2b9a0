"""The run directory schema shared by the reference solver and the networked recorder.

``DIR/trajectory.npz`` (uniform time grid, robots in order 1..N):

========== ============ =====================================================
key        shape        meaning
========== ============ =====================================================
t          (T,)         time, s
z          (T, N, 5)    chained-form state (barred, Eq. 34, for a formation)
q          (T, N, 5)    plant state (x m, y m, theta rad, beta1 rad, beta2 rad)
nu         (T, N, 3)    wheel inputs (nu1, nu2, nu3), rad/s
u          (T, N, 3)    chained-form inputs of the law
margin     (T, N, 2)    ``|sin(beta2-beta1)|`` and ``|sin beta1 sin beta2|``
robots     (N,)         robot numbers 1..N
========== ============ =====================================================

``DIR/summary.json``: the resolved config and the figures of :func:`summarize`, as strict
JSON (RFC 8259): a non-finite number is written as ``null``, never as a bare ``NaN`` or
``Infinity`` token that most JSON parsers refuse.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.chained import singular_margins
from agents.law import consensus_components
from net.config.scenario import Scenario

__all__ = ["SCHEMA_VERSION", "summarize", "last_complete_row", "write_run", "write_summary",
           "to_json", "read_trajectory", "read_summary"]

Array = NDArray[np.float64]

#: Version of the run directory schema; bumped on any incompatible change.
SCHEMA_VERSION = 1


def _finite_max(a: Array) -> float:
    """Largest ``|a|``, NaN (a sample not taken) ignored, inf kept; NaN if nothing is known."""
    a = np.abs(np.asarray(a, dtype=float))
    known = ~np.isnan(a)
    # a gap in a recording is NaN: it must not turn the peak into inf (nor into NaN)
    return float(np.max(a[known])) if known.any() else float("nan")


def _named(names: list[str], values: Array) -> dict[str, float]:
    return dict(zip(names, np.asarray(values).tolist(), strict=True))


def last_complete_row(z: Array, q: Array) -> int:
    """Index of the last row where every robot has a finite ``z`` and ``q`` sample.

    Raises
    ------
    ValueError
        If no row is complete (nothing to compute final figures on).
    """
    ok = np.isfinite(z).all(axis=(1, 2)) & np.isfinite(q).all(axis=(1, 2))
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        raise ValueError("no sample time at which every robot has a finite state")
    return int(rows[-1])


def summarize(
    scenario: Scenario, t: Array, z: Array, q: Array, nu: Array
) -> dict[str, Any]:
    """Figures of merit of a run: consensus, distance to zero, margins, actuator demand.

    Returns a JSON-ready mapping with ``final_spread`` and ``final_abs_max`` per ``z``
    component at the last sample, ``consensus`` (predicted vs reached ``c1, c4, c5``),
    ``singular_margin`` minima over the run, and ``peak_abs_nu`` per robot and component.

    The "final" figures are taken at the last row where every robot has a finite sample
    (the last row for a complete run); ``t_end_s`` is that row's time, so a run whose data
    stops early says so instead of quoting the scenario's end beside NaN figures.

    Raises
    ------
    ValueError
        If no row has a finite sample of every robot.
    """
    last = last_complete_row(z, q)
    zf = z[last]
    margins = np.stack(singular_margins(q), axis=-1)  # (T, N, 2)
    out: dict[str, Any] = {
        "t_end_s": float(t[last]),
        "samples": int(t.size),
        "final_spread": {f"z{c + 1}": float(np.ptp(zf[:, c])) for c in range(5)},
        "final_abs_max": {f"z{c + 1}": float(np.max(np.abs(zf[:, c]))) for c in range(5)},
    }
    predicted = scenario.law.predicted_consensus(scenario.z0)
    reached = zf[:, list(consensus_components)].mean(axis=0)
    names = [f"c{c + 1}" for c in consensus_components]
    out["consensus"] = {
        "predicted": None if predicted is None else _named(names, predicted),
        "reached_mean": _named(names, reached),
        "abs_error": None if predicted is None else _named(names, np.abs(reached - predicted)),
    }
    sm: dict[str, Any] = {}
    for k, key in enumerate(("sin_beta2_minus_beta1", "sin_beta1_sin_beta2")):
        m = margins[..., k]
        ti, ri = np.unravel_index(np.nanargmin(m), m.shape)
        sm[key] = {"min": float(m[ti, ri]), "t_s": float(t[ti]), "robot": int(ri) + 1}
    out["singular_margin"] = sm
    out["peak_abs_nu"] = {
        str(i + 1): {
            f"nu{c + 1}": float(_finite_max(nu[:, i, c])) for c in range(3)
        }
        | {"norm": float(_finite_max(np.linalg.norm(nu[:, i, :], axis=-1)))}
        for i in range(nu.shape[1])
    }
    if scenario.offsets is not None:
        err = np.linalg.norm(q[last, :, :2] - scenario.offsets, axis=-1)
        out["formation"] = {
            "offsets_m": scenario.offsets.tolist(),
            "final_position_m": q[last, :, :2].tolist(),
            "final_distance_to_offset_m": err.tolist(),
        }
    return out


def write_run(
    out_dir: str | Path,
    scenario: Scenario,
    t: Array,
    z: Array,
    q: Array,
    nu: Array,
    u: Array | None = None,
    extra_summary: dict[str, Any] | None = None,
    extra_arrays: dict[str, Array] | None = None,
) -> dict[str, Any]:
    """Write ``trajectory.npz`` and ``summary.json`` into ``out_dir``; return the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Array] = {
        "t": np.asarray(t, dtype=float),
        "z": np.asarray(z, dtype=float),
        "q": np.asarray(q, dtype=float),
        "nu": np.asarray(nu, dtype=float),
        "margin": np.stack(singular_margins(q), axis=-1),
        "robots": np.arange(1, scenario.n + 1),
    }
    if u is not None:
        arrays["u"] = np.asarray(u, dtype=float)
    arrays.update(extra_arrays or {})
    np.savez_compressed(out / "trajectory.npz", **arrays)
    summary = {
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario.name,
        "source": scenario.source,
        "config": scenario.raw,
        **summarize(scenario, arrays["t"], arrays["z"], arrays["q"], arrays["nu"]),
        **(extra_summary or {}),
    }
    write_summary(out, summary)
    return summary


def to_json(obj: Any) -> Any:
    """``obj`` as plain JSON data: non-finite floats become None, keys strings.

    NumPy arrays and scalars become lists and numbers; bytes and any other object their
    ``str`` (a summary also holds what other processes sent, which may be anything msgpack
    can carry, and must still be written).
    """
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return to_json(obj.tolist())
    if isinstance(obj, np.generic):
        return to_json(obj.item())
    if isinstance(obj, dict):
        return {k if isinstance(k, str) else str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_json(v) for v in obj]
    return str(obj)


def write_summary(out_dir: str | Path, summary: dict[str, Any]) -> None:
    """Write ``out_dir/summary.json`` as strict JSON (see :func:`to_json`)."""
    text = json.dumps(to_json(summary), indent=2, allow_nan=False)
    (Path(out_dir) / "summary.json").write_text(text)


def read_trajectory(run_dir: str | Path) -> dict[str, Array]:
    """Load every array of ``run_dir/trajectory.npz``."""
    with np.load(Path(run_dir) / "trajectory.npz") as data:
        return {k: data[k] for k in data.files}


def read_summary(run_dir: str | Path) -> dict[str, Any]:
    """Load ``run_dir/summary.json``."""
    return json.loads((Path(run_dir) / "summary.json").read_text())
