"""``nhfleet report DIR --html`` and ``nhfleet paper --html``: one self-contained page.

The page is the markdown of the report (:func:`nhfleet.report.markdown.report_markdown`, the
same tables as ``report.md``) rendered to HTML by ``markdown-it-py``, with every local
figure inlined as a base64 ``data:`` URI, so the one file can be mailed or attached and
opens anywhere without its directory. A run's page adds the animation
(:mod:`nhfleet.report.animation`), the network statistics per link, the assumption
checks of the law's theorem and the scenario as run.

Nothing is fetched: no script, no font, no style sheet from elsewhere (the favicon too is
an inline empty URI, so a browser logs no failed request).
"""

from __future__ import annotations

import base64
import html
import json
import re
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from nhfleet.report.markdown import fmt, report_markdown
from nhfleet.runfiles import RunData, load_run

__all__ = ["HTML_NAME", "markdown_to_html", "page", "write_run_html", "write_paper_html"]

#: File name of the page in a run directory (and in ``nhfleet paper``'s output).
HTML_NAME = "report.html"
_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg",
         ".jpeg": "image/jpeg", ".webp": "image/webp", ".svg": "image/svg+xml"}
_STYLE = """
body { font-family: system-ui, -apple-system, 'Segoe UI', sans-serif; margin: 2em auto;
       max-width: 1100px; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #bbb; padding-bottom: .15em; margin-top: 1.8em; }
table { border-collapse: collapse; margin: .6em 0 1.2em; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #f1f1f1; }
tr:nth-child(even) td { background: #fafafa; }
img { max-width: 100%; height: auto; }
td img { max-width: 460px; }
figure { margin: 1em 0; }
figcaption, em { color: #555; }
pre { background: #f6f6f6; border: 1px solid #ddd; padding: .8em; overflow-x: auto;
      font-size: .85em; }
.bad { color: #a00; font-weight: bold; } .good { color: #070; font-weight: bold; }
"""


def _data_uri(path: Path) -> str | None:
    """``path`` as a ``data:`` URI, or None if it is not a readable image file."""
    mime = _MIME.get(path.suffix.lower())
    if mime is None or not path.is_file():
        return None
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def markdown_to_html(text: str, base_dir: Path) -> str:
    """Render markdown; inline every local image, and every link to a local image.

    A link to an image (``[fig.png](fig.png)``, as the paper's index writes them) becomes
    the image itself, so a table of figures shows them.
    """
    from markdown_it import MarkdownIt

    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    out = md.render(text)

    def src(match: re.Match[str]) -> str:
        uri = _data_uri(base_dir / html.unescape(match.group(1)))
        return f'src="{uri}"' if uri else match.group(0)

    out = re.sub(r'src="([^":]+)"', src, out)

    def link(match: re.Match[str]) -> str:
        target, label = html.unescape(match.group(1)), match.group(2)
        uri = _data_uri(base_dir / target)
        if uri is None:
            return match.group(0)
        return f'<img src="{uri}" alt="{html.escape(label)}" title="{html.escape(target)}">'

    return re.sub(r'<a href="([^":]+)">([^<]*)</a>', link, out)


def page(title: str, body: str) -> str:
    """A whole HTML document around ``body``."""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><link rel=\"icon\" href=\"data:,\">"
            f"<style>{_STYLE}</style></head>\n<body>\n{body}\n</body></html>\n")


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(fmt(c))}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _network_section(run: RunData) -> str:
    """Per-link counts and delay statistics of a networked run (``summary.network``)."""
    net = run.get("network")
    if not isinstance(net, Mapping):
        return ("<h2>Network statistics</h2><p><em>None: a reference run has no network "
                "(only networked runs, <code>nhfleet run</code>, record them).</em></p>")
    parts = ["<h2>Network statistics</h2>"]
    totals = net.get("totals")
    if isinstance(totals, Mapping):
        parts.append(_table(("total", "count"), list(totals.items())))
    links = net.get("links")
    if isinstance(links, list) and links:
        rows = []
        for ln in links:
            if not isinstance(ln, Mapping):
                continue
            d = ln.get("delay_minus_configured_s")
            d = d if isinstance(d, Mapping) else {}
            rows.append((f"{ln.get('sender')} → {ln.get('receiver')}", ln.get("tau_s"),
                         ln.get("sent"), ln.get("delivered"), ln.get("dropped"),
                         ln.get("dropped_loss"), ln.get("dropped_burst"),
                         ln.get("dropped_outage"), d.get("p50"), d.get("p99"), d.get("max")))
        parts.append(_table(("link j → i", "τ [s]", "sent", "delivered", "dropped", "loss",
                             "burst", "outage", "delay − τ p50 [s]", "p99 [s]", "max [s]"),
                            rows))
    rec = run.get("recording")
    if isinstance(rec, Mapping):
        keys = ("complete", "reason", "samples_expected", "samples_received",
                "missing_samples", "saturated_samples", "max_publish_lag_s", "late_periods")
        parts.append("<h3>Recording</h3>" + _table(("field", "value"),
                                                  [(k, rec.get(k)) for k in keys if k in rec]))
    return "".join(parts)


def _checks_section(run: RunData) -> str:
    """The law's theorem and its assumptions on this scenario: as recorded when the run was
    loaded, and checked again here on the recorded scenario; the predicted consensus."""
    from nhfleet.agents.errors import ConfigError
    from nhfleet.net.config.scenario import parse_scenario

    head = "<h2>Assumption checks</h2>"
    config = run.get("config")
    if not isinstance(config, dict):
        return head + "<p><em>No scenario in summary.json: nothing to check.</em></p>"
    law_t = config.get("law") if isinstance(config.get("law"), dict) else {}
    recorded = law_t.get("assumption_violations")
    # the resolved config carries the loader's verdict beside the law's fields; without it
    # the recorded scenario is a scenario file again and is checked afresh
    fresh = {t: dict(v) if isinstance(v, dict) else v for t, v in config.items()}
    for key in ("theorem", "assumption_violations"):
        fresh.get("law", {}).pop(key, None)
    if {"z", "q"} <= set(fresh.get("initial", {})):  # both resolved; q is the robots' own
        fresh["initial"].pop("z")
    rows: list[tuple[str, Any]] = [("law", f"Eq. ({law_t.get('equation', '?')})"),
                                   ("theorem", law_t.get("theorem", "not recorded")),
                                   ("robots", run.n)]
    items: list[str] = []
    try:
        scenario = parse_scenario(fresh, str(run.get("source") or "summary.json"),
                                  allow_unproven=True)
    except (ConfigError, ValueError, TypeError) as exc:
        rows.append(("checked again", f"the recorded scenario does not load: {exc}"))
        violations = recorded if isinstance(recorded, list) else None
    else:
        violations = scenario.violations()
        predicted = scenario.law.predicted_consensus(scenario.z0)
        rows.append(("predicted consensus", "none: the law drives z to zero (or the value "
                     "depends on the history)" if predicted is None
                     else [round(float(v), 6) for v in predicted]))
        if isinstance(recorded, list) and recorded != violations:
            items.append(f"recorded at run time: {recorded}")
    if violations is None:
        verdict = "<span class=\"bad\">not known</span>"
    elif not violations:
        verdict = "<span class=\"good\">every assumption holds</span>"
    else:
        verdict = ("<span class=\"bad\">assumptions fail: the run is not covered by the "
                   "theorem</span>")
        items += [str(v) for v in violations]
    table = _table(("", ""), rows)
    table = table.replace("</tbody>", f"<tr><td>verdict</td><td>{verdict}</td></tr></tbody>")
    return head + table + ("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in items)
                           + "</ul>" if items else "")


def _scenario_section(run: RunData) -> str:
    config = run.get("config")
    runtime = run.get("runtime")
    text = json.dumps({"config": config, **({"runtime": runtime} if runtime else {})},
                      indent=2)
    return (f"<h2>Scenario</h2><p>As resolved and run ({html.escape(str(run.get('source')))}"
            f"):</p><pre>{html.escape(text)}</pre>")


def write_run_html(run_dir: str | Path, animation: bool = True, fps: float = 8.0,
                   frames: int = 90) -> Path:
    """Write ``DIR/report.html`` around the figures that ``nhfleet report`` drew.

    Call :func:`nhfleet.report.single.write_report` first (``nhfleet report DIR --html``
    does): the page embeds the PNGs it wrote and the same tables as its ``report.md``; a
    figure that is not there is left out.

    Parameters
    ----------
    run_dir : str or Path
        A run directory (:func:`nhfleet.runfiles.load_run`).
    animation : bool
        Draw and embed the animation (the slowest part: about 0.2 s per frame).
    fps, frames : float, int
        Frame rate and about how many frames the embedded animation has (its speed is
        chosen so that the whole run fits).

    Returns
    -------
    Path
        The page.
    """
    run = load_run(run_dir)
    figures = [f for f in ("z_profiles.png", "paths.png", "actuation.png")
               if (run.path / f).is_file()]
    md = report_markdown(run, figures, list(run.notes) + run.nonfinite_notes())
    body = [markdown_to_html(md, run.path)]
    if animation and run.q is not None and run.t.size > 1:
        from nhfleet.report.animation import save_animation

        duration = float(run.t[-1] - run.t[0])
        # drawn for the page only: an animation.gif of `nhfleet animate` stays as it is
        with tempfile.TemporaryDirectory() as tmp:
            gif = save_animation(run, Path(tmp) / "animation.gif", fps=fps,
                                 speed=max(duration * fps / frames, 1e-3), dpi=64)
            uri = _data_uri(gif)
        anim = (f"<h2>Animation</h2><figure><img id=\"animation\" src=\"{uri}\" "
                "alt=\"animation of the fleet\"><figcaption>Bodies with their two steering "
                "wheels (black) and heading, trails, the graph's links (red dashed: down in "
                "an outage), the formation target if any.</figcaption></figure>")
        # after the overview table, before the figures
        body[0] = body[0].replace("<h2>Figures</h2>", anim + "<h2>Figures</h2>", 1)
    body += [_network_section(run), _checks_section(run), _scenario_section(run)]
    name = run.summary.get("scenario", "run")
    out = run.path / HTML_NAME
    out.write_text(page(f"nhfleet run report: {name}", "\n".join(body)))
    return out


def write_paper_html(out_dir: str | Path) -> Path:
    """Write ``DIR/report.html`` of ``nhfleet paper``'s output from its ``README.md``.

    Every figure the index links to is inlined where the link was (the table of paper
    figures becomes a table of the figures themselves).
    """
    out = Path(out_dir)
    index = out / "README.md"
    body = markdown_to_html(index.read_text(), out)
    path = out / HTML_NAME
    path.write_text(page("nhfleet: the paper's figures, reproduced", body))
    return path
