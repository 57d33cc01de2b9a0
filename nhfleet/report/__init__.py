"""Reports of run directories: one run's figures and ``report.md``, comparisons, the paper.

Every tool reads a run through :func:`nhfleet.runfiles.load_run` (reference and networked
runs alike) and draws through :mod:`~nhfleet.report.figures` and
:mod:`~nhfleet.report.animation`, the only modules of the project that import matplotlib,
and only when something is drawn.

=============================== ========================================================
module                          what
=============================== ========================================================
:mod:`~nhfleet.report.single`   :func:`write_report`: ``z_profiles.png``, ``paths.png``,
                                ``actuation.png`` and ``report.md`` (``nhfleet report``)
:mod:`~nhfleet.report.compare`  :func:`write_comparison`: several runs overlaid
                                (``nhfleet compare``)
:mod:`~nhfleet.report.paper`    :func:`write_paper`, :data:`PAPER_CASES`: the paper's
                                Figs. 3-7 and 9-13 and their index (``nhfleet paper``)
:mod:`~nhfleet.report.figures`  every figure (matplotlib)
:mod:`.animation`               the fleet's animation, GIF or MP4 (``nhfleet animate``)
:mod:`.html`                    one self-contained HTML page of a run or of the paper
                                (``--html``)
:mod:`~nhfleet.report.markdown` the text of ``report.md``, tables, :func:`fmt`
:mod:`~nhfleet.report.styles`   file names and run line styles, shared by figures and text
=============================== ========================================================

The names below are re-exported so that ``from nhfleet.report import X`` and the command
table (:mod:`nhfleet.commands`) need not know the module layout.
"""

from __future__ import annotations

from nhfleet.report.compare import add_compare_arguments, compare_main, write_comparison
from nhfleet.report.markdown import fmt
from nhfleet.report.paper import (
    PAPER_CASES,
    PaperCase,
    add_paper_arguments,
    default_configs_dir,
    paper_main,
    write_paper,
)
from nhfleet.report.single import add_report_arguments, report_main, write_report
from nhfleet.report.styles import FIGURES, RUN_STYLES

__all__ = [
    "FIGURES", "PAPER_CASES", "RUN_STYLES", "PaperCase", "add_compare_arguments",
    "add_paper_arguments", "add_report_arguments", "compare_main", "default_configs_dir",
    "fmt", "paper_main", "report_main", "write_comparison", "write_paper", "write_report",
]
