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

Networked runs add ``received`` (T, N), ``saturated`` (T, N) and ``publish_wall_s`` (T, N),
and ``DIR/recording.sqlite`` (:data:`RECORDING_DB`), the recorder's crash-safe journal from
which ``nhfleet recover DIR`` rebuilds both files (see :mod:`nhfleet.recorder`).

``DIR/summary.json``: the resolved config and the figures of :func:`summarize`, as strict
JSON (RFC 8259): a non-finite number is written as ``null``, never as a bare ``NaN`` or
``Infinity`` token that most JSON parsers refuse.

Writing: :func:`write_run` (and :func:`write_summary`). Reading: :func:`load_run` gives a
:class:`RunData`, the one loaded run every tool (report, compare, paper) works on;
:func:`read_trajectory` and :func:`read_summary` give the raw files.
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nhfleet.agents.chained import singular_margins
from nhfleet.agents.errors import RunFileError
from nhfleet.agents.law import consensus_components
from nhfleet.net.config.scenario import Scenario

__all__ = ["SCHEMA_VERSION", "RECORDING_DB", "OMEGA_PERIOD_S", "summarize", "last_complete_row",
           "write_run", "write_summary", "to_json", "read_trajectory", "read_summary", "RunData",
           "load_run"]

Array = NDArray[np.float64]

#: Version of the run directory schema; bumped on any incompatible change.
SCHEMA_VERSION = 1
#: The networked recorder's crash-safe journal in a run directory (SQLite).
RECORDING_DB = "recording.sqlite"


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


#: The period of ``omega = rho sin t`` (Eq. 3), s: the window of ``final_period_spread``.
OMEGA_PERIOD_S = 2.0 * np.pi


def summarize(
    scenario: Scenario, t: Array, z: Array, q: Array, nu: Array
) -> dict[str, Any]:
    """Figures of merit of a run: consensus, distance to zero, margins, actuator demand.

    Returns a JSON-ready mapping with ``final_spread`` and ``final_abs_max`` per ``z``
    component at the last sample, ``final_period_spread`` (the largest spread over the last
    period of ``omega = rho sin t``, 2 pi s, or the whole run if shorter: z2 and z3 swing
    with ``omega`` as they converge, so one instant's spread may fall on a crossing),
    ``consensus`` (predicted vs reached ``c1, c4, c5``),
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
    window = z[(t >= t[last] - OMEGA_PERIOD_S) & (np.arange(t.size) <= last)]
    window = window[np.all(np.isfinite(window), axis=(1, 2))]
    out["final_period_spread"] = {f"z{c + 1}": float(np.max(np.ptp(window[:, :, c], axis=1)))
                                  for c in range(5)}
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


# --- one loaded run, for the tools -------------------------------------------------------

#: Arrays of ``trajectory.npz`` that hold one row per sample time, as floats.
_FLOAT_KEYS = ("z", "q", "nu", "u", "margin", "publish_wall_s")
#: Per-sample flags of a networked run, kept as recorded (bool).
_FLAG_KEYS = ("received", "saturated")
#: The last dimension of the per-robot state and input arrays.
_WIDTHS = {"z": 5, "q": 5, "u": 3, "nu": 3}
#: Every array :class:`RunData` names; any other array of the file goes to ``extra``.
_NAMED_KEYS = ("t", *_FLOAT_KEYS, *_FLAG_KEYS, "robots")


def _lookup(d: Any, *keys: str) -> Any:
    """``d[k1][k2]...``, or None where a level is missing or not a mapping."""
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return d


@dataclass(frozen=True, eq=False)  # eq=False: arrays have no single truth value
class RunData:
    """One run directory, loaded once: the arrays, the summary and what is derived from them.

    Made by :func:`load_run`. The optional arrays are ``None`` when ``trajectory.npz`` does
    not hold them, so a tool says what is missing instead of failing.

    Attributes
    ----------
    path : Path
        The run directory.
    t : ndarray, shape (T,)
        Sample times, s.
    z, q, nu, u, margin : ndarray or None
        ``(T, N, 5)``, ``(T, N, 5)``, ``(T, N, 3)``, ``(T, N, 3)``, ``(T, N, 2)``; see the
        module's schema. ``margin`` is the stored one; :attr:`margins` falls back on ``q``.
    robots : ndarray or None
        The stored robot numbers; :attr:`robot_numbers` checks them against the data.
    received, saturated : ndarray of bool or None
        ``(T, N)``, networked runs only.
    publish_wall_s : ndarray or None
        ``(T, N)`` wall-clock publication times, networked runs only.
    extra : mapping of str to ndarray
        Every other array of ``trajectory.npz``, as stored.
    summary : dict
        ``summary.json``; ``{}`` if it is missing or not a JSON object (see ``notes``).
    notes : tuple of str
        Sentences on what could not be read (a missing or invalid ``summary.json``).
    """

    path: Path
    t: Array
    z: Array | None = None
    q: Array | None = None
    nu: Array | None = None
    u: Array | None = None
    margin: Array | None = None
    robots: NDArray[Any] | None = None
    received: NDArray[np.bool_] | None = None
    saturated: NDArray[np.bool_] | None = None
    publish_wall_s: Array | None = None
    extra: Mapping[str, NDArray[Any]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def trajectory_file(self) -> Path:
        """``path / "trajectory.npz"``, the file that error messages name."""
        return self.path / "trajectory.npz"

    @cached_property
    def n(self) -> int:
        """Number of robots: the second axis of ``z``, ``q`` or ``nu``, else of ``robots``."""
        for a in (self.z, self.q, self.nu):
            if a is not None and a.ndim == 3:
                return int(a.shape[1])
        return int(self.robots.size) if self.robots is not None else 0

    @cached_property
    def robot_numbers(self) -> list[int]:
        """The recorded robot numbers, or ``1..N`` if missing or not one per robot."""
        robots = [] if self.robots is None else [int(r) for r in self.robots.ravel()]
        return robots if len(robots) == self.n else list(range(1, self.n + 1))

    @property
    def barred(self) -> bool:
        """Whether ``z`` is the formation's barred state (Eq. 34) rather than ``z`` itself."""
        return bool(self.summary.get("formation") or self.get("config", "formation"))

    @cached_property
    def offsets(self) -> Array | None:
        """The formation offsets ``(N, 2)`` in m, from the summary or its config; else None."""
        off = self.get("formation", "offsets_m") or self.get("config", "formation", "offsets_m")
        try:
            a = np.asarray(off, dtype=float)
        except (TypeError, ValueError):
            return None
        return a if a.ndim == 2 and a.shape[1] == 2 else None

    @cached_property
    def margins(self) -> Array | None:
        """The two singular margins ``(T, N, 2)``: stored, else computed from ``q``; or None."""
        if self.margin is not None:
            return self.margin
        if self.q is None:
            return None
        # a run written before `margin` was in the schema, or trimmed by hand: same formula
        # as write_run, so both paths agree
        return np.stack(singular_margins(self.q), axis=-1)

    def get(self, *keys: str) -> Any:
        """``summary[k1][k2]...``, or None where a level is missing or not a mapping."""
        return _lookup(self.summary, *keys)

    def nonfinite_notes(self, keys: Sequence[str] = ("z", "q", "nu", "u")) -> list[str]:
        """One sentence per array of ``keys`` that has a non-finite sample.

        A sample is one robot at one time; the sentence gives the count and the first
        (time, robot), so a reader finds the singular point in the figures.
        """
        notes = []
        for key in keys:
            a = getattr(self, key)
            if a is None or a.ndim != 3:
                continue
            bad = ~np.isfinite(a).all(axis=-1)  # (T, N)
            if bad.any():
                k, i = np.argwhere(bad)[0]
                count = int(bad.sum())
                notes.append(f"`{key}` has {count} non-finite sample{'s' * (count != 1)} "
                             f"(first at t = {float(self.t[k]):.4g} s, robot "
                             f"{self.robot_numbers[i]}): a singular point; shown as gaps.")
        return notes


def _load_arrays(npz: Path) -> dict[str, NDArray[Any]]:
    """Every array of ``npz``; a file that is not an ``.npz`` archive is a ValueError."""
    try:
        data = np.load(npz, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):  # a bare .npy under the npz's name
            raise RunFileError("a single array, not an archive of named arrays")
        with data:
            return {k: np.asarray(data[k]) for k in data.files}
    except (ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        # numpy's own message ("contains pickled data", "not a zip file") does not say
        # which file; a directory passed by mistake must be named
        raise RunFileError(f"{npz}: not a readable .npz archive ({exc})") from exc


def _load_summary(run: Path) -> tuple[dict[str, Any], list[str]]:
    """``summary.json`` and notes; a missing or unreadable summary is ``{}`` and a note."""
    try:
        summary = json.loads((run / "summary.json").read_text())
    except FileNotFoundError:
        return {}, ["`summary.json` is missing: no tables, no predicted consensus."]
    except json.JSONDecodeError as exc:
        return {}, [f"`summary.json` is not valid JSON ({exc}): no tables."]
    if not isinstance(summary, dict):
        return {}, ["`summary.json` is not a JSON object: no tables."]
    return summary, []


def load_run(run_dir: str | Path) -> RunData:
    """Load a run directory (reference or networked) into a :class:`RunData`.

    Parameters
    ----------
    run_dir : str or Path
        Directory with ``trajectory.npz`` (required, with a time array ``t``) and
        ``summary.json`` (optional: its absence is a note, not an error).

    Returns
    -------
    RunData
        The arrays, the summary and the notes on what was missing.

    Raises
    ------
    FileNotFoundError
        If ``run_dir/trajectory.npz`` does not exist.
    ValueError
        If ``trajectory.npz`` is not an ``.npz`` archive, has no ``t``, or has an array
        that is not numeric or not one row per sample time; the message names the file.
    """
    run = Path(run_dir)
    npz = run / "trajectory.npz"
    if not npz.is_file():
        raise FileNotFoundError(f"{npz}: no trajectory; is {run} a run directory?")
    arrays = _load_arrays(npz)
    if "t" not in arrays:
        raise RunFileError(f"{npz} has no time array 't'")
    named: dict[str, Any] = {}
    for key in ("t", *_FLOAT_KEYS):
        if key not in arrays:
            continue
        try:
            named[key] = np.asarray(arrays[key], dtype=float)
        except (TypeError, ValueError) as exc:
            raise RunFileError(f"{npz}: array '{key}' is not numeric ({exc})") from exc
    t = named["t"]
    if t.ndim != 1 or t.size == 0:
        raise RunFileError(f"{npz}: time array 't' has shape {t.shape}, expected (T,) with "
                           "T >= 1 samples")
    for key in (*_FLOAT_KEYS, *_FLAG_KEYS):
        if key in arrays:
            a = named.setdefault(key, arrays[key])
            # one row per sample: anything else would fail deep inside a figure instead
            width = _WIDTHS.get(key)
            if a.ndim < 2 or a.shape[0] != t.size or (
                    width is not None and (a.ndim != 3 or a.shape[2] != width)):
                shown = f"({t.size}, N, {width})" if width else f"({t.size}, N, ...)"
                raise RunFileError(f"{npz}: array '{key}' has shape {a.shape}, expected "
                                   f"{shown} to match 't'")
    if "robots" in arrays:
        named["robots"] = arrays["robots"]
    summary, notes = _load_summary(run)
    extra = {k: v for k, v in arrays.items() if k not in _NAMED_KEYS}
    return RunData(path=run, extra=extra, summary=summary, notes=tuple(notes), **named)
