"""File names and line styles that the figures and the texts describing them share.

Apart from :mod:`nhfleet.report.figures` so that ``report.md``, the comparison markdown and
the paper index can name the files and the line styles without importing matplotlib.
"""

from __future__ import annotations

from typing import Any

__all__ = ["FIGURES", "RUN_STYLES"]

#: File names of the figures of one run, in the order ``report.md`` shows them.
FIGURES = ("z_profiles.png", "paths.png", "actuation.png")

#: Line style of each run of a comparison, in order, with its name for legends and tables.
#: The first two are the paper's: solid for its first simulation, dash-dot for its second.
#: The second item is a matplotlib line style (a name or an ``(offset, on-off)`` dash).
RUN_STYLES: tuple[tuple[str, Any], ...] = (
    ("solid", "-"),
    ("dash-dot", (0, (6.0, 2.0, 1.2, 2.0))),
    ("dashed", (0, (5.0, 2.5))),
    ("dotted", (0, (1.0, 1.6))),
    ("dash-dot-dot", (0, (6.0, 1.8, 1.2, 1.8, 1.2, 1.8))),
    ("long dash", (0, (11.0, 3.0))),
)
