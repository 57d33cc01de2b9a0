"""Figures and ``report.md`` of a run directory (``nhfleet report DIR``).

Reads the files of :mod:`nhfleet.runfiles` (reference and networked runs alike) and writes
into the same directory:

``z_profiles.png``
    ``z_i1 .. z_i5`` against time, one panel per component and one line per robot, as the
    paper's Figs. 3-7 (Case 1) and 9-13 (Case 2); dashed lines at the predicted consensus.
``paths.png``
    the robots' paths in the plane, start pose (hollow circle and heading arrow), end pose
    (filled square and heading arrow), formation offsets if any.
``actuation.png``
    the actuator demand ``|nu|`` per robot and the two singular margins
    ``|sin(beta2 - beta1)|`` and ``|sin beta1 sin beta2|`` (ERRATA sections 3-4), log scale.
``report.md``
    embeds the figures and tabulates ``summary.json``.

Missing optional arrays or summary keys and non-finite samples do not stop the report; it
says what is missing. Numbers in the tables are formatted with :func:`fmt` (``.4g``).

Several runs at once (same colours, axis labels and fonts):

:func:`write_comparison` (``nhfleet compare DIR1 DIR2 ... --labels A B ... --out DIR``)
    overlays the runs' ``z`` profiles as the paper's figures do: one colour per robot, one
    line style per run (solid, dash-dot, dashed, dotted, ...), ``<stem>_z1.png`` ..
    ``<stem>_z5.png`` and ``<stem>_z.png``, and ``<stem>.md`` with the final values.
:func:`write_paper` (``nhfleet paper --out DIR [--model z|plant]``)
    runs the paper's four configs and writes Figs. 3-7 and 9-13 and an index ``README.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

__all__ = [
    "FIGURES", "PAPER_CASES", "RUN_STYLES", "PaperCase", "add_compare_arguments",
    "add_paper_arguments", "compare_main", "default_configs_dir", "fmt", "paper_main",
    "write_comparison", "write_paper", "write_report",
]

Array = NDArray[np.float64]

#: File names of the figures, in the order ``report.md`` shows them.
FIGURES = ("z_profiles.png", "paths.png", "actuation.png")

DPI = 200
_KNOWN_KEYS = {
    "schema_version", "scenario", "source", "config", "t_end_s", "samples", "final_spread",
    "final_abs_max", "consensus", "singular_margin", "peak_abs_nu", "producer", "formation",
}
_CONSENSUS = {"c1": 0, "c4": 3, "c5": 4}  # consensus value name -> z component index
_MARGINS = (
    ("sin_beta2_minus_beta1", r"$|\sin(\beta_{i2}-\beta_{i1})|$"),
    ("sin_beta1_sin_beta2", r"$|\sin\beta_{i1}\,\sin\beta_{i2}|$"),
)


def fmt(value: Any) -> str:
    """Format a table cell: numbers with ``.4g``, ``None`` as an em dash."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return format(value, ".4g")
    if isinstance(value, list | tuple):
        return "(" + ", ".join(fmt(v) for v in value) + ")"
    return str(value)


def write_report(run_dir: str | Path) -> Path:
    """Write the figures and ``report.md`` of a run directory.

    Parameters
    ----------
    run_dir : str or Path
        Directory with ``trajectory.npz`` (required, with at least ``t``) and
        ``summary.json`` (optional; the report says so if it is missing).

    Returns
    -------
    Path
        The path of the written ``report.md``.
    """
    run = Path(run_dir)
    arrays, summary, notes = _load_run(run)
    t = arrays["t"].astype(float)
    n = _robot_count(arrays)
    robots = _robot_numbers(arrays, n)
    colors = _robot_colors(n)
    barred = _is_barred(summary)

    figures: list[str] = []
    if "z" in arrays:
        _save(_z_figure(t, arrays["z"], robots, colors, summary, barred), run / FIGURES[0])
        figures.append(FIGURES[0])
    else:
        notes.append("`trajectory.npz` has no `z`: no state profiles.")
    if "q" in arrays:
        _save(_paths_figure(arrays["q"], robots, colors, _offsets(summary)), run / FIGURES[1])
        figures.append(FIGURES[1])
    else:
        notes.append("`trajectory.npz` has no `q`: no paths, no singular margins.")
    if "nu" in arrays or "q" in arrays:
        _save(_actuation_figure(t, arrays, robots, colors, summary), run / FIGURES[2])
        figures.append(FIGURES[2])
    notes += _nonfinite_notes(t, arrays, robots)

    path = run / "report.md"
    path.write_text(_markdown(summary, figures, notes, n, t, barred))
    return path


# --- figures -----------------------------------------------------------------------------


def _z_figure(
    t: Array, z: Array, robots: list[int], colors: list[Any], summary: Mapping[str, Any],
    barred: bool,
) -> Figure:
    fig = Figure(figsize=(7.0, 9.0), layout="constrained")
    axes = fig.subplots(5, 1, sharex=True)
    predicted = _get(summary, "consensus", "predicted") or {}
    for c, ax in enumerate(axes):
        for i, r in enumerate(robots):
            ax.plot(t, z[:, i, c], color=colors[i], lw=1.3, label=f"robot {r}")
        for name, comp in _CONSENSUS.items():
            if comp == c and _is_number(predicted.get(name)):
                ax.axhline(predicted[name], color="0.35", ls="--", lw=1.0,
                           label="predicted consensus")
        ax.set_ylabel(_z_label(c, barred))
        ax.grid(True, alpha=0.3)
        ax.margins(x=0)
    axes[-1].set_xlabel("time [s]")
    _figure_legend(fig, axes)
    fig.suptitle(_title(summary, "state profiles"), fontsize=11)
    return fig


def _paths_figure(
    q: Array, robots: list[int], colors: list[Any], offsets: Array | None
) -> Figure:
    finite = np.isfinite(q[..., :3]).all(axis=-1)  # (T, N)
    pts = q[..., :2][finite]
    span = float(np.ptp(pts, axis=0).max()) if pts.size else 1.0
    span = span or 1.0
    ends = np.array([q[np.flatnonzero(finite[:, i])[-1], i, :2]
                     for i in range(q.shape[1]) if finite[:, i].any()])
    end_span = float(np.ptp(ends, axis=0).max()) if ends.size else span
    zoom = bool(ends.size) and end_span < 0.15 * span  # robots end close together
    fig = Figure(figsize=(11.0, 5.6) if zoom else (6.5, 6.5), layout="constrained")
    axes = fig.subplots(1, 2, width_ratios=(1.45, 1)) if zoom else [fig.add_subplot()]
    ax = axes[0]
    _draw_paths(ax, q, finite, colors, 0.07 * span, offsets)
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.08)
    if zoom:
        half = max(1.2 * end_span, 0.005 * span)
        centre = ends.mean(axis=0)
        ins = axes[1]
        _draw_paths(ins, q, finite, colors, 0.3 * half, offsets, ms=5.5)
        ins.set_xlim(centre[0] - half, centre[0] + half)
        ins.set_ylim(centre[1] - half, centre[1] + half)
        ins.set_aspect("equal", adjustable="box")
        ins.set_title("zoom on the end poses", fontsize=10)
        ins.text(0.03, 0.03, f"end positions within {fmt(end_span)} m", fontsize=8,
                 transform=ins.transAxes, bbox={"fc": "white", "ec": "0.7", "alpha": 0.9})
        ax.indicate_inset_zoom(ins, edgecolor="0.4")
    for a in axes:
        a.set_xlabel("x [m]")
        a.set_ylabel("y [m]")
        a.grid(True, alpha=0.3)

    handles = [Line2D([], [], color=c, lw=1.3, label=f"robot {r}")
               for c, r in zip(colors, robots, strict=True)]
    handles += [
        Line2D([], [], marker="o", ls="", mec="k", mfc="white", mew=1.6, label="start"),
        Line2D([], [], marker="s", ls="", mec="k", mfc="k", label="end"),
        Line2D([], [], marker=r"$\rightarrow$", ls="", color="k", ms=12, label="heading"),
    ]
    if offsets is not None:
        handles.append(Line2D([], [], marker="D", ls="", mec="k", mfc="none", ms=9, mew=1.2,
                              label=r"formation offset $(p_{ix}, p_{iy})$"))
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8,
               frameon=False)
    return fig


def _draw_paths(
    ax: Axes, q: Array, finite: NDArray[np.bool_], colors: list[Any], arrow: float,
    offsets: Array | None, ms: float = 7.0,
) -> None:
    """Paths, start pose (hollow circle + heading arrow), end pose (filled square + arrow)."""
    for i, c in enumerate(colors):
        ax.plot(q[:, i, 0], q[:, i, 1], color=c, lw=1.3)
        rows = np.flatnonzero(finite[:, i])
        if rows.size == 0:
            continue
        for k, filled in ((rows[0], False), (rows[-1], True)):
            x, y, th = q[k, i, 0], q[k, i, 1], q[k, i, 2]
            ax.annotate("", xy=(x + arrow * math.cos(th), y + arrow * math.sin(th)),
                        xytext=(x, y), arrowprops={"arrowstyle": "-|>", "color": c,
                                                   "lw": 1.4, "shrinkA": 0, "shrinkB": 0})
            ax.plot(x, y, "s" if filled else "o", ms=ms, mec=c, mfc=c if filled else "white",
                    mew=1.6, zorder=3)
    if offsets is not None:
        ax.plot(offsets[:, 0], offsets[:, 1], "D", mec="k", mfc="none", ms=14, mew=1.2,
                zorder=2)


def _actuation_figure(
    t: Array, arrays: Mapping[str, Array], robots: list[int], colors: list[Any],
    summary: Mapping[str, Any],
) -> Figure:
    fig = Figure(figsize=(7.0, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    nu = arrays.get("nu")
    if nu is not None:
        norm = np.linalg.norm(nu, axis=-1)
        _log_lines(axes[0], t, norm, robots, colors)
    else:
        _no_data(axes[0], "no nu in trajectory.npz")
    axes[0].set_ylabel(r"$\|\nu_i\|$ [rad/s]")
    margin = _margins(arrays)
    threshold = _get(summary, "config", "robot", "min_singular_margin")
    for k, (key, label) in enumerate(_MARGINS):
        ax = axes[k + 1]
        ax.set_ylabel(label)
        if margin is None:
            _no_data(ax, "no q or margin in trajectory.npz")
            continue
        _log_lines(ax, t, margin[..., k], robots, colors)
        if _is_number(threshold):
            ax.axhline(threshold, color="tab:red", ls=":", lw=1.2,
                       label=f"min_singular_margin = {fmt(threshold)}")
        low = _get(summary, "singular_margin", key) or {}
        if _is_number(low.get("min")) and _is_number(low.get("t_s")) and low["min"] > 0:
            ax.plot(low["t_s"], low["min"], "v", color="k", ms=7, zorder=4,
                    label=f"minimum {fmt(low['min'])} (robot {low.get('robot', '?')}, "
                          f"t = {fmt(low['t_s'])} s)")
    for ax in axes:
        ax.grid(True, which="major", alpha=0.3)
        ax.margins(x=0)
        extra = [h for h, lab in zip(*ax.get_legend_handles_labels(), strict=True)
                 if not lab.startswith("robot")]
        if extra:
            ax.legend(handles=extra, loc="lower right", fontsize=8, framealpha=0.9)
    axes[-1].set_xlabel("time [s]")
    _figure_legend(fig, axes)
    fig.suptitle(_title(summary, "actuator demand and singular margins"), fontsize=11)
    return fig


def _log_lines(ax: Axes, t: Array, y: Array, robots: list[int], colors: list[Any]) -> None:
    """Plot ``y[:, i]`` per robot on a log axis; non-positive and non-finite values are gaps."""
    y = np.where(np.isfinite(y) & (y > 0), y, np.nan)
    for i, r in enumerate(robots):
        ax.plot(t, y[:, i], color=colors[i], lw=1.1, label=f"robot {r}")
    if np.isfinite(y).any():
        ax.set_yscale("log")
    else:
        _no_data(ax, "no finite positive samples")


def _no_data(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _figure_legend(fig: Figure, axes: Sequence[Axes]) -> None:
    """One legend above all panels: the robots, then the other labelled lines of panel 1."""
    seen: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab.startswith("robot") or lab == "predicted consensus":
                seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen), loc="outside lower center",
               ncol=min(len(seen), 5), fontsize=9, frameon=False)


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)


def _robot_colors(n: int) -> list[Any]:
    """One colour per robot, the same in every figure (tab10, or tab20 / viridis if many)."""
    from matplotlib import colormaps

    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    if n <= 20:
        return [colormaps["tab20"](i) for i in range(n)]
    return [colormaps["viridis"](i / (n - 1)) for i in range(n)]


def _z_label(c: int, barred: bool) -> str:
    """Axis label of component ``c`` (0-based) of ``z`` (or of the barred ``z`` of Eq. 34)."""
    sym = r"\bar z" if barred else "z"
    unit = "rad" if c == 0 else "m"
    return rf"${sym}_{{i{c + 1}}}$ [{unit}]"


# --- data helpers ------------------------------------------------------------------------


def _load_run(run: Path) -> tuple[dict[str, Array], dict[str, Any], list[str]]:
    """The arrays of ``trajectory.npz`` (which must exist and hold ``t``), ``summary.json``
    (``{}`` if missing or unreadable) and notes saying what was missing."""
    npz = run / "trajectory.npz"
    if not npz.is_file():
        raise FileNotFoundError(f"{npz}: no trajectory; is {run} a run directory?")
    with np.load(npz) as data:
        arrays = {k: np.asarray(data[k]) for k in data.files}
    if "t" not in arrays:
        raise ValueError(f"{npz} has no time array 't'")
    notes: list[str] = []
    try:
        summary: dict[str, Any] = json.loads((run / "summary.json").read_text())
    except FileNotFoundError:
        summary = {}
        notes.append("`summary.json` is missing: no tables, no predicted consensus.")
    except json.JSONDecodeError as exc:
        summary = {}
        notes.append(f"`summary.json` is not valid JSON ({exc}): no tables.")
    if not isinstance(summary, dict):
        notes.append("`summary.json` is not a JSON object: no tables.")
        summary = {}
    return arrays, summary, notes


def _robot_numbers(arrays: Mapping[str, Array], n: int) -> list[int]:
    """The recorded robot numbers, or 1..n if they are missing or do not match the data."""
    robots = [int(r) for r in arrays.get("robots", [])]
    return robots if len(robots) == n else list(range(1, n + 1))


def _is_barred(summary: Mapping[str, Any]) -> bool:
    """Whether the run's ``z`` is the formation's barred state (Eq. 34)."""
    return bool(summary.get("formation") or _get(summary, "config", "formation"))


def _robot_count(arrays: Mapping[str, Array]) -> int:
    for key in ("z", "q", "nu"):
        if key in arrays and arrays[key].ndim == 3:
            return int(arrays[key].shape[1])
    return int(arrays["robots"].size) if "robots" in arrays else 0


def _margins(arrays: Mapping[str, Array]) -> Array | None:
    if "margin" in arrays:
        return arrays["margin"]
    if "q" not in arrays:
        return None
    b1, b2 = arrays["q"][..., 3], arrays["q"][..., 4]
    return np.stack([np.abs(np.sin(b2 - b1)), np.abs(np.sin(b1) * np.sin(b2))], axis=-1)


def _offsets(summary: Mapping[str, Any]) -> Array | None:
    off = _get(summary, "formation", "offsets_m") or _get(summary, "config", "formation",
                                                          "offsets_m")
    try:
        a = np.asarray(off, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == 2 and a.shape[1] == 2 else None


def _nonfinite_notes(t: Array, arrays: Mapping[str, Array], robots: list[int]) -> list[str]:
    notes = []
    for key in ("z", "q", "nu", "u"):
        a = arrays.get(key)
        if a is None or a.ndim != 3:
            continue
        bad = ~np.isfinite(a).all(axis=-1)  # (T, N)
        if bad.any():
            k, i = np.argwhere(bad)[0]
            count = int(bad.sum())
            notes.append(f"`{key}` has {count} non-finite sample{'s' * (count != 1)} (first at "
                         f"t = {fmt(float(t[k]))} s, robot {robots[i]}): a singular point; "
                         "shown as gaps.")
    return notes


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return d


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _title(summary: Mapping[str, Any], what: str) -> str:
    name = summary.get("scenario") or "run"
    eq = _get(summary, "config", "law", "equation")
    model = _get(summary, "producer", "model")
    return (f"{name}: {what}" + (f", law ({eq})" if eq is not None else "")
            + (f", model {model}" if model else ""))


# --- report.md ---------------------------------------------------------------------------


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table; ``|`` inside a cell is escaped."""
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    lines = [line(header), "|" + "---|" * len(header)]
    lines += [line([fmt(c) for c in row]) for row in rows]
    return "\n".join(lines)


def _missing(key: str) -> str:
    return f"_`{key}` is not in summary.json._"


def _overview(summary: Mapping[str, Any], n: int, t: Array) -> str:
    cfg = summary.get("config") if isinstance(summary.get("config"), Mapping) else {}
    law = cfg.get("law", {}) if isinstance(cfg.get("law"), Mapping) else {}
    prod = summary.get("producer")
    if isinstance(prod, Mapping):
        rest = ", ".join(f"{k} {fmt(v)}" for k, v in prod.items() if k not in ("kind", "model"))
        producer = f"{prod.get('kind', '?')}, model {prod.get('model', '?')}" + (
            f" ({rest})" if rest else "")
    else:
        producer = "not in summary.json"
    eq = law.get("equation")
    rows = [
        ("scenario", summary.get("scenario", "not in summary.json")),
        ("config", summary.get("source", "—")),
        ("law", f"Eq. ({eq}), {law.get('theorem', 'theorem not recorded')}"
         if eq is not None else "not in summary.json"),
        ("producer", producer),
        ("robots", n),
        ("delay", _delay_text(cfg)),
        ("time", f"0 .. {fmt(float(t[-1]))} s, {t.size} samples" if t.size else "empty"),
    ]
    desc = _get(cfg, "scenario", "description")
    return (f"{desc}\n\n" if desc else "") + _table(("", ""), rows)


def _delay_text(cfg: Mapping[str, Any]) -> str:
    tau = _get(cfg, "delay", "tau_ij_s")
    adj = _get(cfg, "graph", "adjacency_per_s")
    try:
        tau_a, adj_a = np.asarray(tau, dtype=float), np.asarray(adj, dtype=float)
        links = tau_a[adj_a > 0]
    except (TypeError, ValueError, IndexError):
        return "—"
    if links.size == 0 or np.all(links == 0):
        return "none"
    if np.all(links == links[0]):
        return f"{fmt(float(links[0]))} s on every link"
    return f"{fmt(float(links.min()))} .. {fmt(float(links.max()))} s per link"


def _summary_tables(summary: Mapping[str, Any]) -> list[str]:
    out = ["### Final state (last sample)"]
    spread, absmax = summary.get("final_spread"), summary.get("final_abs_max")
    if isinstance(spread, Mapping) or isinstance(absmax, Mapping):
        spread, absmax = spread or {}, absmax or {}
        comps = list(dict.fromkeys([*spread, *absmax]))
        out.append(_table(("component", "spread max_i - min_i", "max_i |z|"),
                          [(c, spread.get(c), absmax.get(c)) for c in comps]))
    else:
        out.append(_missing("final_spread") + " " + _missing("final_abs_max"))

    out.append("### Consensus")
    cons = summary.get("consensus")
    if isinstance(cons, Mapping):
        pred = cons.get("predicted") or {}
        reached = cons.get("reached_mean") or {}
        err = cons.get("abs_error") or {}
        names = list(dict.fromkeys([*pred, *reached]))
        out.append(_table(("value", "predicted", "reached (mean)", "abs error"),
                          [(c, pred.get(c), reached.get(c), err.get(c)) for c in names]))
        if not cons.get("predicted"):
            out.append("_No predicted value: the law's theorem gives none for this run "
                       "(e.g. delayed consensus depends on the history)._")
    else:
        out.append(_missing("consensus"))

    out.append("### Singular margins (minimum over the run)")
    sm = summary.get("singular_margin")
    if isinstance(sm, Mapping):
        out.append(_table(("margin", "min", "t [s]", "robot"),
                          [(k, v.get("min"), v.get("t_s"), v.get("robot"))
                           for k, v in sm.items() if isinstance(v, Mapping)]))
        limit = _get(summary, "config", "robot", "min_singular_margin")
        below = [k for k, v in sm.items() if isinstance(v, Mapping) and _is_number(limit)
                 and _is_number(v.get("min")) and v["min"] < limit]
        if below:
            out.append(f"**Below the configured `min_singular_margin` = {fmt(limit)}:** "
                       + ", ".join(f"`{k}`" for k in below) + ".")
    else:
        out.append(_missing("singular_margin"))

    out.append("### Peak actuator demand |nu| [rad/s]")
    peak = summary.get("peak_abs_nu")
    if isinstance(peak, Mapping):
        rows = [(r, *(v.get(c) for c in ("nu1", "nu2", "nu3", "norm")))
                for r, v in peak.items() if isinstance(v, Mapping)]
        out.append(_table(("robot", "nu1", "nu2", "nu3", "norm"), rows))
    else:
        out.append(_missing("peak_abs_nu"))

    form = summary.get("formation")
    if isinstance(form, Mapping):
        out.append("### Formation")
        cols = ("offsets_m", "final_position_m", "final_distance_to_offset_m")
        data = [form.get(c) or [] for c in cols]
        rows = [(i + 1, *(d[i] if i < len(d) else None for d in data))
                for i in range(max(len(d) for d in data))]
        out.append(_table(("robot", "offset [m]", "final position [m]", "distance [m]"), rows))
    out += _extra_tables(summary)
    return out


def _extra_tables(summary: Mapping[str, Any]) -> list[str]:
    """Unknown top-level entries (e.g. networked-run statistics), flattened if simple."""
    out: list[str] = []
    scalars = [(k, v) for k, v in summary.items()
               if k not in _KNOWN_KEYS and not isinstance(v, Mapping | list)]
    if scalars:
        out += ["### Other fields", _table(("field", "value"), scalars)]
    for key, value in summary.items():
        if key in _KNOWN_KEYS or not isinstance(value, Mapping | list):
            continue
        rows = _flatten(value)
        out.append(f"### {key}")
        out.append(_table(("field", "value"), rows) if rows is not None and 0 < len(rows) <= 40
                   else f"_`{key}`: not a simple table; see summary.json._")
    return out


def _flatten(value: Any, prefix: str = "", depth: int = 0) -> list[tuple[str, Any]] | None:
    if isinstance(value, Mapping):
        if depth > 2:
            return None
        rows: list[tuple[str, Any]] = []
        for k, v in value.items():
            sub = _flatten(v, f"{prefix}{k}.", depth + 1)
            if sub is None:
                return None
            rows += sub
        return rows
    if isinstance(value, list):
        if len(value) > 10 or any(isinstance(v, Mapping | list) for v in value):
            return None
    return [(prefix.rstrip("."), value)]


def _markdown(
    summary: Mapping[str, Any], figures: list[str], notes: list[str], n: int, t: Array,
    barred: bool = False,
) -> str:
    notes = list(notes)
    name = summary.get("scenario", "run")
    parts = [f"# Run report: {name}", _overview(summary, n, t)]
    captions = {
        "z_profiles.png": ("Formation (barred, Eq. 34) s" if barred else "S")
        + "tates z_i1 .. z_i5 against time (cf. the paper's Figs. 3-7 and 9-13); dashed: "
        "predicted consensus.",
        "paths.png": "Paths in the plane; circle and arrow: start pose, square and arrow: "
                     "end pose (heading theta).",
        "actuation.png": "Actuator demand |nu| and the distances to the two singular sets "
                         "of the transformation (log scale).",
    }
    parts.append("## Figures")
    for f in figures:
        parts.append(f"![{f.removesuffix('.png')}]({f})\n\n*{captions[f]}*")
    if summary:
        parts.append("## Summary")
        parts += _summary_tables(summary)
        missing = [k for k in ("final_spread", "final_abs_max", "consensus",
                               "singular_margin", "peak_abs_nu", "producer", "config")
                   if k not in summary]
        if missing:
            notes.append("missing from summary.json: " + ", ".join(f"`{k}`" for k in missing))
    if notes:
        parts += ["## Notes", "\n".join(f"- {s}" for s in notes)]
    return "\n\n".join(parts) + "\n"


# --- comparisons of several runs (``nhfleet compare``, ``nhfleet paper``) -----------------

#: Line style of each run of a comparison, in order, with its name for legends and tables.
#: The first two are the paper's: solid for its first simulation, dash-dot for its second.
RUN_STYLES: tuple[tuple[str, Any], ...] = (
    ("solid", "-"),
    ("dash-dot", (0, (6.0, 2.0, 1.2, 2.0))),
    ("dashed", (0, (5.0, 2.5))),
    ("dotted", (0, (1.0, 1.6))),
    ("dash-dot-dot", (0, (6.0, 1.8, 1.2, 1.8, 1.2, 1.8))),
    ("long dash", (0, (11.0, 3.0))),
)
_LW = 1.3  # line width of every state profile, as in z_profiles.png


@dataclass(frozen=True)
class _Run:
    """One run of a comparison, as read from its directory."""

    label: str
    path: Path
    t: Array
    z: Array  # (T, N, 5)
    robots: list[int]
    summary: dict[str, Any]
    notes: list[str]


def _load_compared(path: Path, label: str) -> _Run:
    arrays, summary, notes = _load_run(path)
    z = arrays.get("z")
    if z is None or z.ndim != 3 or z.shape[-1] != 5:
        raise ValueError(f"{path / 'trajectory.npz'}: no z array of shape (T, N, 5) to compare")
    t = arrays["t"].astype(float)
    robots = _robot_numbers(arrays, int(z.shape[1]))
    notes = notes + _nonfinite_notes(t, {"z": z}, robots)
    return _Run(label, path, t, z.astype(float), robots, summary, notes)


def write_comparison(
    run_dirs: Sequence[Path],
    labels: Sequence[str],
    out_dir: Path,
    title: str,
    stem: str,
    *,
    figure_numbers: Sequence[int] | None = None,
) -> list[Path]:
    """Overlay the ``z`` profiles of several runs in the style of the paper's figures.

    Every robot keeps its colour of :func:`write_report` across the runs; every run has its
    own line style (:data:`RUN_STYLES`: solid, dash-dot, dashed, dotted, ...), so the first
    two runs are drawn as the paper draws its two simulations.

    Parameters
    ----------
    run_dirs : sequence of Path
        Run directories (:mod:`nhfleet.runfiles`), each with ``trajectory.npz`` holding
        ``t`` and ``z``; ``summary.json`` is read for the tables if present.
    labels : sequence of str
        Legend label of each run, in the order of ``run_dirs``.
    out_dir : Path
        Directory of the written files (created if needed).
    title : str
        Title of the figures and of the markdown file.
    stem : str
        Common prefix of the written file names.
    figure_numbers : sequence of 5 int, optional
        The paper's figure numbers of ``z_i1 .. z_i5``; they head the figure titles.

    Returns
    -------
    list of Path
        ``<stem>_z1.png .. <stem>_z5.png`` (one component each, as the paper's individual
        figures), ``<stem>_z.png`` (all five components) and ``<stem>.md`` (the figures and
        each run's final spread and final ``max_i |z_ic|`` per component from summary.json).

    Raises
    ------
    ValueError
        If the labels do not match the runs, there are more runs than line styles, a run
        has no ``z``, or ``stem`` is not a plain file name.
    FileNotFoundError
        If a run directory has no ``trajectory.npz``.
    """
    if not run_dirs:
        raise ValueError("no run to compare")
    if len(labels) != len(run_dirs):
        raise ValueError(f"{len(run_dirs)} runs but {len(labels)} labels")
    if len(run_dirs) > len(RUN_STYLES):
        raise ValueError(f"at most {len(RUN_STYLES)} runs can be told apart by line style, "
                         f"got {len(run_dirs)}")
    if figure_numbers is not None and len(figure_numbers) != 5:
        raise ValueError(f"figure_numbers needs one number per z component, got "
                         f"{list(figure_numbers)}")
    if not stem or Path(stem).name != stem:
        raise ValueError(f"stem must be a plain file name, got {stem!r}")
    runs = [_load_compared(Path(d), str(lab)) for d, lab in zip(run_dirs, labels, strict=True)]
    # Colours by robot number over the union of the runs, so robot r has one colour even if
    # the runs have different fleets.
    numbers = sorted({r for run in runs for r in run.robots})
    colors = dict(zip(numbers, _robot_colors(len(numbers)), strict=True))
    barred = all(_is_barred(run.summary) for run in runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    paths: list[Path] = []
    titles: list[str] = []
    for c in range(5):
        head = f"Paper Fig. {figure_numbers[c]}: " if figure_numbers is not None else ""
        titles.append(head + title)
        fig = Figure(figsize=(6.4, 4.2), layout="constrained")
        ax = fig.add_subplot()
        _plot_component(ax, runs, c, colors)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(_z_label(c, barred))
        _comparison_legend(fig, runs, colors)
        fig.suptitle(titles[-1], fontsize=11)
        paths.append(out / f"{stem}_z{c + 1}.png")
        _save(fig, paths[-1])

    fig = Figure(figsize=(7.0, 9.0), layout="constrained")
    axes = fig.subplots(5, 1, sharex=True)
    for c, ax in enumerate(axes):
        _plot_component(ax, runs, c, colors)
        ax.set_ylabel(_z_label(c, barred))
    axes[-1].set_xlabel("time [s]")
    _comparison_legend(fig, runs, colors)
    if figure_numbers is not None:
        titles.append(f"Paper Figs. {_span(figure_numbers)}: {title}")
    else:
        titles.append(title)
    fig.suptitle(titles[-1], fontsize=11)
    paths.append(out / f"{stem}_z.png")
    _save(fig, paths[-1])

    md = out / f"{stem}.md"
    md.write_text(_comparison_markdown(runs, titles, [p.name for p in paths], out, barred))
    return [*paths, md]


def _span(numbers: Sequence[int]) -> str:
    """``3-7`` for consecutive figure numbers, else ``3, 5, 8``."""
    nums = list(numbers)
    if nums == list(range(nums[0], nums[0] + len(nums))):
        return f"{nums[0]}-{nums[-1]}"
    return ", ".join(str(n) for n in nums)


def _plot_component(ax: Axes, runs: Sequence[_Run], c: int, colors: Mapping[int, Any]) -> None:
    for k, run in enumerate(runs):
        style = RUN_STYLES[k][1]
        for i, r in enumerate(run.robots):
            ax.plot(run.t, run.z[:, i, c], color=colors[r], ls=style, lw=_LW)
    ax.grid(True, alpha=0.3)
    ax.margins(x=0)


def _comparison_legend(fig: Figure, runs: Sequence[_Run], colors: Mapping[int, Any]) -> None:
    """One legend below the panels: the robots by colour, then the runs by line style."""
    robots = [Line2D([], [], color=c, lw=_LW, label=f"robot {r}") for r, c in colors.items()]
    styles = [Line2D([], [], color="0.15", lw=_LW, ls=RUN_STYLES[k][1], label=run.label)
              for k, run in enumerate(runs)]
    # Robots on the first row(s), runs on the next, at most 6 entries a row so that the
    # legend fits the width of a one-column figure. A legend fills its columns first, so the
    # rows are padded with invisible entries and handed over column by column.
    ncol = min(6, max(len(robots), len(styles)))
    blank = Line2D([], [], ls="", label=" ")
    rows: list[list[Line2D]] = []
    for group in (robots, styles):
        for k in range(0, len(group), ncol):
            row = group[k:k + ncol]
            rows.append(row + [blank] * (ncol - len(row)))
    handles = [row[j] for j in range(ncol) for row in rows]
    fig.legend(handles=handles, ncol=ncol, loc="outside lower center", fontsize=9,
               frameon=False, handlelength=3.2,  # long enough to show a dash-dot period
               columnspacing=1.6)


def _comparison_markdown(
    runs: Sequence[_Run], titles: Sequence[str], figures: Sequence[str], out: Path,
    barred: bool,
) -> str:
    sym = "z̄" if barred else "z"
    parts = [f"# {titles[-1]}",
             f"Colour: robot (as in each run's `report.md`); line style: run. `{sym}_i1` in rad, "
             f"`{sym}_i2 .. {sym}_i5` in m."]
    rows = []
    for k, run in enumerate(runs):
        cfg = run.summary.get("config") if isinstance(run.summary.get("config"), Mapping) else {}
        eq = _get(cfg, "law", "equation")
        rel = Path(os.path.relpath(run.path, out)).as_posix()
        link = f"[{rel}]({rel}/report.md)" if (run.path / "report.md").is_file() else f"`{rel}`"
        rows.append((run.label, RUN_STYLES[k][0], run.summary.get("scenario", "—"),
                     f"({eq})" if eq is not None else None, _delay_text(cfg),
                     _get(run.summary, "producer", "model"),
                     f"{fmt(float(run.t[-1]))} s" if run.t.size else None, link))
    parts.append(_table(("run", "line", "scenario", "law", "delay", "model", "duration",
                         "directory"), rows))
    parts.append("## Figures")
    parts.append(f"![all components]({figures[-1]})\n\n*{sym}_i1 .. {sym}_i5 against time.*")
    for c, (name, title) in enumerate(zip(figures[:5], titles[:5], strict=True)):
        parts.append(f"![{sym}_i{c + 1}]({name})\n\n*{title}: {sym}_i{c + 1}.*")

    parts.append("## Final state (last sample, from each run's summary.json)")
    comps = [f"z{c + 1}" for c in range(5)]
    for key, what in (("final_spread", f"Spread max_i {sym}_ic - min_i {sym}_ic"),
                      ("final_abs_max", f"max_i |{sym}_ic|")):
        parts.append(f"### {what}")
        parts.append(_table(("run", *comps), [
            (run.label, *((_get(run.summary, key, cc)) for cc in comps)) for run in runs]))
    notes = [f"{run.label}: {n}" for run in runs for n in run.notes]
    notes += [f"{run.label}: `{key}` is not in summary.json." for run in runs if run.summary
              for key in ("final_spread", "final_abs_max") if key not in run.summary]
    if notes:
        parts += ["## Notes", "\n".join(f"- {s}" for s in notes)]
    return "\n\n".join(parts) + "\n"


# --- the paper's figures (``nhfleet paper``) and ``nhfleet compare`` ----------------------


@dataclass(frozen=True)
class PaperCase:
    """One simulation case of the paper's Section 5 and the figures it plots.

    Attributes
    ----------
    stem : str
        Prefix of the comparison files (:func:`write_comparison`).
    title : str
        Title of the comparison; the figure numbers are prepended.
    figures : tuple of int
        The paper's figure numbers of ``z_i1 .. z_i5``.
    runs : tuple of (str, str)
        ``(config name, legend label)`` in the paper's line-style order (solid, dash-dot).
    caption : str
        The paper's caption, with ``{c}`` for the component number.
    """

    stem: str
    title: str
    figures: tuple[int, ...]
    runs: tuple[tuple[str, str], ...]
    caption: str


#: The paper's two cases: Figs. 3-7 (Case 1) and Figs. 9-13 (Case 2).
PAPER_CASES = (
    PaperCase(
        "fig3-7_case1", "Case 1, graph A1 without delay: law (17) vs law (22)", (3, 4, 5, 6, 7),
        (("paper-case1-eq17", "law (17)"), ("paper-case1-eq22", "law (22)")),
        "Profiles of the states z_i{c} with controller (17) and controller (22)",
    ),
    PaperCase(
        "fig9-13_case2", "Case 2, law (31) on graph A2: delay τ = 0.5 s vs 2.5 s",
        (9, 10, 11, 12, 13),
        (("paper-case2-eq31-tau0.5", "τ = 0.5 s"), ("paper-case2-eq31-tau2.5", "τ = 2.5 s")),
        "Profiles of the states z_i{c} with communication delays τ = 0.5 s and τ = 2.5 s",
    ),
)


def default_configs_dir() -> Path:
    """The ``configs`` directory shipped with the repository, else ``./configs``."""
    shipped = Path(__file__).resolve().parents[1] / "configs"
    return shipped if shipped.is_dir() else Path("configs")


def write_paper(
    out_dir: str | Path,
    model: str = "z",
    configs_dir: str | Path | None = None,
    log: Callable[[str], None] | None = print,
) -> Path:
    """Reproduce the paper's Figs. 3-7 and 9-13 from its four shipped configs.

    Runs the reference solver on every config of :data:`PAPER_CASES` into
    ``out_dir/runs/<config name>/`` and writes its :func:`write_report`, then the
    comparisons ``out_dir/<stem>_*`` of :func:`write_comparison` and the index
    ``out_dir/README.md``, which maps each paper figure number to its file.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (created if needed; existing files are overwritten).
    model : {"z", "plant"}
        Model of the reference solver (:func:`nhfleet.reference.solve_reference`).
    configs_dir : str or Path, optional
        Directory of the ``paper-*.toml`` configs; default :func:`default_configs_dir`.
    log : callable, optional
        Receives one line per step; ``None`` for silence.

    Returns
    -------
    Path
        The path of ``out_dir/README.md``.
    """
    from nhfleet.reference import run_reference

    out = Path(out_dir)
    configs = Path(configs_dir) if configs_dir is not None else default_configs_dir()
    say = log or (lambda _line: None)
    written: list[tuple[PaperCase, list[Path]]] = []
    run_rows: list[tuple[str, str, str]] = []
    for case in PAPER_CASES:
        dirs = []
        for k, (name, label) in enumerate(case.runs):
            cfg, run = configs / f"{name}.toml", out / "runs" / name
            started = time.perf_counter()
            _, res, _ = run_reference(cfg, run, model=model)
            write_report(run)
            say(f"{name}: {res.t.size} samples in {time.perf_counter() - started:.1f} s, "
                f"report {run / 'report.md'}")
            dirs.append(run)
            rel = run.relative_to(out).as_posix()
            run_rows.append((f"[{name}]({rel}/report.md)", cfg.as_posix(),
                             f"{label}: {RUN_STYLES[k][0]} in {case.stem}_*"))
        paths = write_comparison(dirs, [lab for _, lab in case.runs], out, case.title,
                                 case.stem, figure_numbers=case.figures)
        say(f"Figs. {_span(case.figures)}: {paths[-1]}")
        written.append((case, paths))
    index = out / "README.md"
    index.write_text(_paper_index(written, run_rows, model))
    say(f"index: {index}")
    return index


def _paper_index(
    written: Sequence[tuple[PaperCase, list[Path]]], run_rows: Sequence[tuple[str, ...]],
    model: str,
) -> str:
    rows = []
    for case, paths in written:
        for c, num in enumerate(case.figures):
            name = paths[c].name
            rows.append((f"Fig. {num}", case.caption.format(c=c + 1), f"[{name}]({name})"))
    parts = [
        "# The paper's simulation figures, reproduced by nhfleet",
        f"Written by `nhfleet paper --model {model}`: the reference solver on the paper's "
        "four configs, one figure per paper figure. Colour: robot; solid and dash-dot lines: "
        "the paper's first and second simulation of each case.",
        _table(("paper figure", "paper caption", "reproduced by"), rows),
        "## All five components at once, and the final values",
        _table(("figures", "combined figure", "figures and tables"),
               [(f"Figs. {_span(case.figures)}", f"[{paths[5].name}]({paths[5].name})",
                 f"[{paths[6].name}]({paths[6].name})") for case, paths in written]),
        "## Runs",
        _table(("run report", "config", "drawn as"), run_rows),
        "## Not reproduced",
        "Figs. 1, 2 and 8 are not simulation output: a drawing of the robot and the "
        "communication graphs G1 and G2, which the configs give as their adjacency matrices "
        "A1 (Eq. 36) and A2 (Eq. 37). The paper's text names law (27) for Case 2; its gains "
        "p1 = q2 = k3 = 1.5 are those of law (31), which the configs use (ERRATA.md, "
        "section 6).",
    ]
    return "\n\n".join(parts) + "\n"


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet report``."""
    p.add_argument("run_dir", help="directory with trajectory.npz and summary.json")


def report_main(args: argparse.Namespace) -> int:
    """Run ``nhfleet report``."""
    print(f"wrote {write_report(args.run_dir)}")
    return 0


def add_paper_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet paper``."""
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--model", choices=("z", "plant"), default="z",
                   help="integrate the transformed system (4), as the paper, or the plants (2)")
    p.add_argument("--configs", default=None,
                   help="directory of the paper-*.toml configs (default: the shipped ones)")


def paper_main(args: argparse.Namespace) -> int:
    """Run ``nhfleet paper``."""
    write_paper(args.out, model=args.model, configs_dir=args.configs)
    return 0


def add_compare_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet compare``."""
    p.add_argument("run_dirs", nargs="+", help="run directories (trajectory.npz, summary.json)")
    p.add_argument("--labels", nargs="+", default=None,
                   help="legend label of each run (default: the directory names)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--title", default=None, help="figure title (default: the labels)")
    p.add_argument("--stem", default="compare", help="prefix of the written files")


def compare_main(args: argparse.Namespace) -> int:
    """Run ``nhfleet compare``; a bad argument or run directory is exit code 2."""
    dirs = [Path(d) for d in args.run_dirs]
    labels = args.labels or [d.resolve().name for d in dirs]
    title = args.title or " vs ".join(labels)
    try:
        paths = write_comparison(dirs, labels, Path(args.out), title, args.stem)
    except (ValueError, FileNotFoundError) as exc:
        print(f"nhfleet compare: {exc}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
