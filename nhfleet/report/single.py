"""``nhfleet report DIR``: the figures and ``report.md`` of one run directory.

Reads the files of :mod:`nhfleet.runfiles` (reference and networked runs alike) and writes
into the same directory the figures of :data:`~nhfleet.report.styles.FIGURES` (drawn by
:mod:`nhfleet.report.figures`) and ``report.md`` (:func:`nhfleet.report.markdown.
report_markdown`), which embeds them and tabulates ``summary.json``.

Missing optional arrays or summary entries and non-finite samples do not stop the report;
it says what is missing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nhfleet.report.markdown import report_markdown
from nhfleet.report.styles import FIGURES
from nhfleet.report.vehicles import VEHICLES_FIGURE, vehicle_paths
from nhfleet.runfiles import load_run

__all__ = ["write_report", "add_report_arguments", "report_main"]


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

    Raises
    ------
    FileNotFoundError, ValueError
        If ``run_dir`` is not a readable run directory (:func:`nhfleet.runfiles.load_run`).
    """
    # matplotlib is imported when there is something to draw, not for `nhfleet --help`
    from nhfleet.report import figures as draw

    run = load_run(run_dir)
    notes = list(run.notes)
    written: list[str] = []
    if run.z is not None:
        draw.save_z_profiles(run, run.path / FIGURES[0])
        written.append(FIGURES[0])
    else:
        notes.append("`trajectory.npz` has no `z`: no state profiles.")
    if run.q is not None:
        draw.save_paths(run, run.path / FIGURES[1])
        written.append(FIGURES[1])
    else:
        notes.append("`trajectory.npz` has no `q`: no paths, no singular margins.")
    if run.nu is not None or run.q is not None:
        draw.save_actuation(run, run.path / FIGURES[2])
        written.append(FIGURES[2])
    if vehicle_paths(run):  # a bridged run: each vehicle's measured path
        draw.save_vehicle_paths(run, run.path / VEHICLES_FIGURE)
        written.append(VEHICLES_FIGURE)
    notes += run.nonfinite_notes()

    path = run.path / "report.md"
    path.write_text(report_markdown(run, written, notes))
    return path


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet report``."""
    p.add_argument("run_dir", help="directory with trajectory.npz and summary.json")
    p.add_argument("--html", action="store_true",
                   help="also write DIR/report.html: one self-contained page (figures, "
                   "animation, tables, network statistics, assumption checks, scenario)")


def report_main(args: argparse.Namespace) -> int:
    """Run ``nhfleet report``; a missing run directory is exit code 2 (:mod:`nhfleet.cli`)."""
    print(f"wrote {write_report(args.run_dir)}")
    if getattr(args, "html", False):
        from nhfleet.report.html import write_run_html  # markdown-it only for the page

        print(f"wrote {write_run_html(args.run_dir)}")
    return 0
