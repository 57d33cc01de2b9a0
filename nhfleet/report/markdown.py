"""The text of ``report.md`` and the markdown helpers every report writer shares.

``report.md`` (:func:`report_markdown`) embeds the figures of one run and tabulates its
``summary.json``: an overview, the final state, the consensus (predicted vs reached), the
singular margins, the peak actuator demand, the formation and any other entry (networked
runs add their own), flattened into a table when it is simple. A missing entry is said,
not skipped silently.

Numbers are formatted by :func:`fmt` (``.4g``) everywhere, so one figure reads the same in
every table of every file.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from nhfleet.net.checks import is_real
from nhfleet.report.styles import FIGURES
from nhfleet.report.vehicles import VEHICLES_CAPTION, VEHICLES_FIGURE, vehicle_tables
from nhfleet.runfiles import RunData

__all__ = [
    "fmt", "is_number", "table", "title", "delay_text", "span", "report_markdown",
]

#: Top-level entries of summary.json that have their own table (or none); the others are
#: shown under their own heading by :func:`_extra_tables`.
_KNOWN_KEYS = {
    "schema_version", "scenario", "source", "config", "t_end_s", "samples", "final_spread",
    "final_abs_max", "consensus", "singular_margin", "peak_abs_nu", "producer", "formation",
}
_CAPTIONS = {
    FIGURES[1]: "Paths in the plane; circle and arrow: start pose, square and arrow: "
                "end pose (heading theta).",
    FIGURES[2]: "Actuator demand |nu| and the distances to the two singular sets "
                "of the transformation (log scale).",
}


# --- helpers -----------------------------------------------------------------------------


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


def is_number(v: Any) -> bool:
    """Whether ``v`` is a finite int or float (a bool is not a number here)."""
    return is_real(v)


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table, cells formatted by :func:`fmt`; ``|`` inside a cell is escaped."""
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    lines = [line(header), "|" + "---|" * len(header)]
    lines += [line([fmt(c) for c in row]) for row in rows]
    return "\n".join(lines)


def title(run: RunData, what: str) -> str:
    """``<scenario>: <what>, law (<eq>), model <model>`` for a figure of ``run``."""
    name = run.summary.get("scenario") or "run"
    eq = run.get("config", "law", "equation")
    model = run.get("producer", "model")
    return (f"{name}: {what}" + (f", law ({eq})" if eq is not None else "")
            + (f", model {model}" if model else ""))


def delay_text(run: RunData) -> str:
    """The run's link delays in words: ``none``, ``0.5 s on every link`` or a range."""
    tau = run.get("config", "delay", "tau_ij_s")
    adj = run.get("config", "graph", "adjacency_per_s")
    try:
        tau_a, adj_a = np.asarray(tau, dtype=float), np.asarray(adj, dtype=float)
        links = tau_a[adj_a > 0]  # a delay matters only on a link of the graph
    except (TypeError, ValueError, IndexError):
        return "—"
    if links.size == 0 or np.all(links == 0):
        return "none"
    if np.all(links == links[0]):
        return f"{fmt(float(links[0]))} s on every link"
    return f"{fmt(float(links.min()))} .. {fmt(float(links.max()))} s per link"


def span(numbers: Sequence[int]) -> str:
    """``3-7`` for consecutive figure numbers, else ``3, 5, 8``."""
    nums = list(numbers)
    if nums == list(range(nums[0], nums[0] + len(nums))):
        return f"{nums[0]}-{nums[-1]}"
    return ", ".join(str(n) for n in nums)


# --- report.md ---------------------------------------------------------------------------


def report_markdown(run: RunData, figures: Sequence[str], notes: Sequence[str]) -> str:
    """The text of ``report.md``.

    Parameters
    ----------
    run : RunData
        The run.
    figures : sequence of str
        File names of the figures written (a subset of :data:`FIGURES`, in that order).
    notes : sequence of str
        What the report could not show; listed under ``## Notes`` with the entries that
        ``summary.json`` lacks.

    Returns
    -------
    str
        The markdown, ending with a newline.
    """
    notes = list(notes)
    summary = run.summary
    parts = [f"# Run report: {summary.get('scenario', 'run')}", _overview(run)]
    captions = {
        FIGURES[0]: ("Formation (barred, Eq. 34) s" if run.barred else "S")
        + "tates z_i1 .. z_i5 against time (cf. the paper's Figs. 3-7 and 9-13); dashed: "
        "predicted consensus.",
        **_CAPTIONS,
        VEHICLES_FIGURE: VEHICLES_CAPTION,
    }
    parts.append("## Figures")
    for f in figures:
        parts.append(f"![{f.removesuffix('.png')}]({f})\n\n*{captions[f]}*")
    if summary:
        parts.append("## Summary")
        parts += _summary_tables(run)
        parts += vehicle_tables(summary)
        missing = [k for k in ("final_spread", "final_abs_max", "consensus",
                               "singular_margin", "peak_abs_nu", "producer", "config")
                   if k not in summary]
        if missing:
            notes.append("missing from summary.json: " + ", ".join(f"`{k}`" for k in missing))
    if notes:
        parts += ["## Notes", "\n".join(f"- {s}" for s in notes)]
    return "\n\n".join(parts) + "\n"


def _missing(key: str) -> str:
    return f"_`{key}` is not in summary.json._"


def _overview(run: RunData) -> str:
    """The description of the scenario and a table of what ran, how and how long."""
    summary, t = run.summary, run.t
    law = run.get("config", "law")
    law = law if isinstance(law, Mapping) else {}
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
        ("robots", run.n),
        ("delay", delay_text(run)),
        ("time", f"0 .. {fmt(float(t[-1]))} s, {t.size} samples" if t.size else "empty"),
    ]
    desc = run.get("config", "scenario", "description")
    return (f"{desc}\n\n" if desc else "") + table(("", ""), rows)


def _summary_tables(run: RunData) -> list[str]:
    """The tables of the entries of summary.json that :func:`nhfleet.runfiles.summarize`
    writes, then :func:`_extra_tables` of the rest."""
    summary = run.summary
    out = ["### Final state (last sample)"]
    spread, absmax = summary.get("final_spread"), summary.get("final_abs_max")
    if isinstance(spread, Mapping) or isinstance(absmax, Mapping):
        spread, absmax = spread or {}, absmax or {}
        comps = list(dict.fromkeys([*spread, *absmax]))
        out.append(table(("component", "spread max_i - min_i", "max_i |z|"),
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
        out.append(table(("value", "predicted", "reached (mean)", "abs error"),
                         [(c, pred.get(c), reached.get(c), err.get(c)) for c in names]))
        if not cons.get("predicted"):
            out.append("_No predicted value: the law's theorem gives none for this run "
                       "(e.g. delayed consensus depends on the history)._")
    else:
        out.append(_missing("consensus"))

    out.append("### Singular margins (minimum over the run)")
    sm = summary.get("singular_margin")
    if isinstance(sm, Mapping):
        out.append(table(("margin", "min", "t [s]", "robot"),
                         [(k, v.get("min"), v.get("t_s"), v.get("robot"))
                          for k, v in sm.items() if isinstance(v, Mapping)]))
        limit = run.get("config", "robot", "min_singular_margin")
        below = [k for k, v in sm.items() if isinstance(v, Mapping) and is_number(limit)
                 and is_number(v.get("min")) and v["min"] < limit]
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
        out.append(table(("robot", "nu1", "nu2", "nu3", "norm"), rows))
    else:
        out.append(_missing("peak_abs_nu"))

    form = summary.get("formation")
    if isinstance(form, Mapping):
        out.append("### Formation")
        cols = ("offsets_m", "final_position_m", "final_distance_to_offset_m")
        data = [form.get(c) or [] for c in cols]
        rows = [(i + 1, *(d[i] if i < len(d) else None for d in data))
                for i in range(max(len(d) for d in data))]
        out.append(table(("robot", "offset [m]", "final position [m]", "distance [m]"), rows))
    out += _extra_tables(summary)
    return out


def _extra_tables(summary: Mapping[str, Any]) -> list[str]:
    """Unknown top-level entries (e.g. networked-run statistics), flattened if simple."""
    out: list[str] = []
    scalars = [(k, v) for k, v in summary.items()
               if k not in _KNOWN_KEYS and not isinstance(v, Mapping | list)]
    if scalars:
        out += ["### Other fields", table(("field", "value"), scalars)]
    for key, value in summary.items():
        if key in _KNOWN_KEYS or not isinstance(value, Mapping | list):
            continue
        rows = _flatten(value)
        out.append(f"### {key}")
        # a long or deep entry would drown the report: point to the file instead
        out.append(table(("field", "value"), rows) if rows is not None and 0 < len(rows) <= 40
                   else f"_`{key}`: not a simple table; see summary.json._")
    return out


def _flatten(value: Any, prefix: str = "", depth: int = 0) -> list[tuple[str, Any]] | None:
    """``a.b.c -> value`` rows of a nested entry, or None if it is too deep or too long."""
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
