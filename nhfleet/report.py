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
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

__all__ = ["FIGURES", "fmt", "write_report"]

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

    t = arrays["t"].astype(float)
    n = _robot_count(arrays)
    robots = [int(r) for r in arrays.get("robots", [])]
    if len(robots) != n:
        robots = list(range(1, n + 1))
    colors = _robot_colors(n)
    barred = bool(summary.get("formation") or _get(summary, "config", "formation"))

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
    sym = r"\bar z" if barred else "z"
    for c, ax in enumerate(axes):
        for i, r in enumerate(robots):
            ax.plot(t, z[:, i, c], color=colors[i], lw=1.3, label=f"robot {r}")
        for name, comp in _CONSENSUS.items():
            if comp == c and _is_number(predicted.get(name)):
                ax.axhline(predicted[name], color="0.35", ls="--", lw=1.0,
                           label="predicted consensus")
        unit = "rad" if c == 0 else "m"
        ax.set_ylabel(rf"${sym}_{{i{c + 1}}}$ [{unit}]")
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


# --- data helpers ------------------------------------------------------------------------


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
