"""``nhfleet compare DIR1 DIR2 ... --out DIR``: several runs' ``z`` profiles overlaid.

:func:`write_comparison` draws the runs as the paper's figures draw its simulations: one
colour per robot, one line style per run (solid, dash-dot, dashed, dotted, ...), and writes
``<stem>_z1.png .. <stem>_z5.png``, ``<stem>_z.png`` and ``<stem>.md`` with the final
values. ``nhfleet paper`` (:mod:`nhfleet.report.paper`) calls it once per paper case.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from nhfleet.agents.errors import RunFileError
from nhfleet.net.config import flags
from nhfleet.report.markdown import delay_text, fmt, span, table
from nhfleet.report.styles import RUN_STYLES
from nhfleet.runfiles import RunData, load_run

__all__ = ["write_comparison", "add_compare_arguments", "compare_main"]


@dataclass(frozen=True)
class _Compared:
    """One run of a comparison: its data, its legend label, what its table notes say."""

    label: str
    run: RunData
    notes: tuple[str, ...]


def _load_compared(path: Path, label: str) -> _Compared:
    run = load_run(path)
    z = run.z
    if z is None or z.ndim != 3 or z.shape[-1] != 5:
        raise RunFileError(f"{run.trajectory_file}: no z array of shape (T, N, 5) to compare")
    # only z is drawn: gaps in q or nu do not concern this comparison
    return _Compared(label, run, (*run.notes, *run.nonfinite_notes(("z",))))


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

    Every robot keeps its colour of :func:`~nhfleet.report.single.write_report` across the
    runs; every run has its own line style (:data:`~nhfleet.report.styles.RUN_STYLES`:
    solid, dash-dot, dashed, dotted, ...), so the first two runs are drawn as the paper
    draws its two simulations.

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
    # Every argument is checked, and every run loaded, before anything is written: a bad
    # call leaves no half-written comparison behind.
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
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    # titles of z_i1 .. z_i5, then of the combined figure
    if figure_numbers is not None:
        titles = [f"Paper Fig. {num}: {title}" for num in figure_numbers]
        titles.append(f"Paper Figs. {span(figure_numbers)}: {title}")
    else:
        titles = [title] * 6
    paths = [out / f"{stem}_z{c + 1}.png" for c in range(5)] + [out / f"{stem}_z.png"]

    # matplotlib is imported when there is something to draw, not for `nhfleet --help`
    from nhfleet.report import figures as draw

    draw.save_comparison([r.run for r in runs], [r.label for r in runs], titles, paths)
    md = out / f"{stem}.md"
    md.write_text(_comparison_markdown(runs, titles, [p.name for p in paths], out))
    return [*paths, md]


def _comparison_markdown(
    runs: Sequence[_Compared], titles: Sequence[str], figures: Sequence[str], out: Path
) -> str:
    """``<stem>.md``: the runs and their line styles, the figures, the final values."""
    sym = "z̄" if all(r.run.barred for r in runs) else "z"
    parts = [f"# {titles[-1]}",
             f"Colour: robot (as in each run's `report.md`); line style: run. `{sym}_i1` in rad, "
             f"`{sym}_i2 .. {sym}_i5` in m."]
    rows = []
    for k, r in enumerate(runs):
        run = r.run
        eq = run.get("config", "law", "equation")
        # relative to the comparison, so the links survive moving the whole output tree
        rel = Path(os.path.relpath(run.path, out)).as_posix()
        link = f"[{rel}]({rel}/report.md)" if (run.path / "report.md").is_file() else f"`{rel}`"
        rows.append((r.label, RUN_STYLES[k][0], run.summary.get("scenario", "—"),
                     f"({eq})" if eq is not None else None, delay_text(run),
                     run.get("producer", "model"),
                     f"{fmt(float(run.t[-1]))} s" if run.t.size else None, link))
    parts.append(table(("run", "line", "scenario", "law", "delay", "model", "duration",
                        "directory"), rows))
    parts.append("## Figures")
    parts.append(f"![all components]({figures[-1]})\n\n*{sym}_i1 .. {sym}_i5 against time.*")
    for c, (name, head) in enumerate(zip(figures[:5], titles[:5], strict=True)):
        parts.append(f"![{sym}_i{c + 1}]({name})\n\n*{head}: {sym}_i{c + 1}.*")

    parts.append("## Final state (last sample, from each run's summary.json)")
    comps = [f"z{c + 1}" for c in range(5)]
    for key, what in (("final_spread", f"Spread max_i {sym}_ic - min_i {sym}_ic"),
                      ("final_abs_max", f"max_i |{sym}_ic|")):
        parts.append(f"### {what}")
        parts.append(table(("run", *comps), [
            (r.label, *(r.run.get(key, cc) for cc in comps)) for r in runs]))
    notes = [f"{r.label}: {n}" for r in runs for n in r.notes]
    notes += [f"{r.label}: `{key}` is not in summary.json." for r in runs if r.run.summary
              for key in ("final_spread", "final_abs_max") if key not in r.run.summary]
    if notes:
        parts += ["## Notes", "\n".join(f"- {s}" for s in notes)]
    return "\n\n".join(parts) + "\n"


def add_compare_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet compare``."""
    p.add_argument("run_dirs", nargs="+", help="run directories (trajectory.npz, summary.json)")
    p.add_argument("--labels", nargs="+", default=None,
                   help="legend label of each run (default: the directory names)")
    p.add_argument("--out", required=True, type=flags.out_dir, help="output directory")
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
