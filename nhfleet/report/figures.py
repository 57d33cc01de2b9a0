"""Every figure of the reports, and the project's only import of matplotlib.

One run (:func:`save_z_profiles`, :func:`save_paths`, :func:`save_actuation`):

``z_profiles.png``
    ``z_i1 .. z_i5`` against time, one panel per component and one line per robot, as the
    paper's Figs. 3-7 (Case 1) and 9-13 (Case 2); dashed lines at the predicted consensus.
``paths.png``
    the robots' paths in the plane, start pose (hollow circle and heading arrow), end pose
    (filled square and heading arrow), formation offsets if any; a zoom on the end poses
    when the robots end close together.
``actuation.png``
    the actuator demand ``|nu|`` per robot and the two singular margins
    ``|sin(beta2 - beta1)|`` and ``|sin beta1 sin beta2|`` (ERRATA sections 3-4), log scale.

Several runs (:func:`save_comparison`): each ``z`` component overlaid, one colour per robot
and one line style per run (:data:`~nhfleet.report.styles.RUN_STYLES`), as the paper draws
its two simulations of a case.

A robot has the same colour (:func:`robot_colors`) in every figure. Figures are drawn on
the Agg canvas, never through ``pyplot``: no display, no global figure state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

from nhfleet.agents.errors import RunFileError
from nhfleet.report.markdown import fmt, is_number, title
from nhfleet.report.styles import RUN_STYLES
from nhfleet.report.vehicles import vehicle_paths
from nhfleet.runfiles import RunData

__all__ = [
    "DPI", "robot_colors", "z_label", "save_z_profiles", "save_paths", "save_actuation",
    "save_comparison", "save_vehicle_paths",
]

Array = NDArray[np.float64]

#: Resolution of every PNG, dots per inch.
DPI = 200
_LW = 1.3  # line width of every state profile, single run and comparison alike
_CONSENSUS = {"c1": 0, "c4": 3, "c5": 4}  # consensus value name -> z component index
_MARGINS = (
    ("sin_beta2_minus_beta1", r"$|\sin(\beta_{i2}-\beta_{i1})|$"),
    ("sin_beta1_sin_beta2", r"$|\sin\beta_{i1}\,\sin\beta_{i2}|$"),
)


def robot_colors(n: int) -> list[Any]:
    """One colour per robot, the same in every figure (tab10, or tab20 / viridis if many)."""
    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    if n <= 20:
        return [colormaps["tab20"](i) for i in range(n)]
    return [colormaps["viridis"](i / (n - 1)) for i in range(n)]


def z_label(c: int, barred: bool) -> str:
    """Axis label of component ``c`` (0-based) of ``z`` (or of the barred ``z`` of Eq. 34)."""
    sym = r"\bar z" if barred else "z"
    unit = "rad" if c == 0 else "m"
    return rf"${sym}_{{i{c + 1}}}$ [{unit}]"


def _save(fig: Figure, path: Path) -> None:
    """Render ``fig`` to the PNG ``path``; every figure of the package is written here."""
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)


# --- one run -----------------------------------------------------------------------------


def save_z_profiles(run: RunData, path: Path) -> None:
    """Draw ``z_profiles.png`` of ``run`` (which must hold ``z``) into ``path``."""
    if run.z is None:
        raise RunFileError(f"{run.trajectory_file} has no z to draw")
    colors = robot_colors(run.n)
    fig = Figure(figsize=(7.0, 9.0), layout="constrained")
    axes = fig.subplots(5, 1, sharex=True)
    predicted = run.get("consensus", "predicted") or {}
    for c, ax in enumerate(axes):
        for i, r in enumerate(run.robot_numbers):
            ax.plot(run.t, run.z[:, i, c], color=colors[i], lw=_LW, label=f"robot {r}")
        for name, comp in _CONSENSUS.items():
            if comp == c and is_number(predicted.get(name)):
                ax.axhline(predicted[name], color="0.35", ls="--", lw=1.0,
                           label="predicted consensus")
        ax.set_ylabel(z_label(c, run.barred))
        ax.grid(True, alpha=0.3)
        ax.margins(x=0)
    axes[-1].set_xlabel("time [s]")
    _figure_legend(fig, axes)
    fig.suptitle(title(run, "state profiles"), fontsize=11)
    _save(fig, path)


def save_paths(run: RunData, path: Path) -> None:
    """Draw ``paths.png`` of ``run`` (which must hold ``q``) into ``path``."""
    q = run.q
    if q is None:
        raise RunFileError(f"{run.trajectory_file} has no q to draw")
    colors = robot_colors(run.n)
    offsets = run.offsets
    finite = np.isfinite(q[..., :3]).all(axis=-1)  # (T, N)
    pts = q[..., :2][finite]
    extent = float(np.ptp(pts, axis=0).max()) if pts.size else 1.0
    extent = extent or 1.0
    ends = np.array([q[np.flatnonzero(finite[:, i])[-1], i, :2]
                     for i in range(q.shape[1]) if finite[:, i].any()])
    end_span = float(np.ptp(ends, axis=0).max()) if ends.size else extent
    # robots that end close together would be one blob at the scale of their paths
    zoom = bool(ends.size) and end_span < 0.15 * extent
    fig = Figure(figsize=(11.0, 5.6) if zoom else (6.5, 6.5), layout="constrained")
    axes = fig.subplots(1, 2, width_ratios=(1.45, 1)) if zoom else [fig.add_subplot()]
    ax = axes[0]
    _draw_paths(ax, q, finite, colors, 0.07 * extent, offsets)
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.08)
    if zoom:
        half = max(1.2 * end_span, 0.005 * extent)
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

    handles = [Line2D([], [], color=c, lw=_LW, label=f"robot {r}")
               for c, r in zip(colors, run.robot_numbers, strict=True)]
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
    _save(fig, path)


def _draw_paths(
    ax: Axes, q: Array, finite: NDArray[np.bool_], colors: list[Any], arrow: float,
    offsets: Array | None, ms: float = 7.0,
) -> None:
    """Paths, start pose (hollow circle + heading arrow), end pose (filled square + arrow)."""
    for i, c in enumerate(colors):
        ax.plot(q[:, i, 0], q[:, i, 1], color=c, lw=_LW)
        rows = np.flatnonzero(finite[:, i])
        if rows.size == 0:
            continue
        # first and last finite pose: a recording may start late or stop early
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


def save_actuation(run: RunData, path: Path) -> None:
    """Draw ``actuation.png`` of ``run`` into ``path``; a missing ``nu`` or ``q`` leaves its
    panels empty with a line saying so."""
    colors = robot_colors(run.n)
    robots = run.robot_numbers
    t = run.t
    fig = Figure(figsize=(7.0, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    if run.nu is not None:
        _log_lines(axes[0], t, np.linalg.norm(run.nu, axis=-1), robots, colors)
    else:
        _no_data(axes[0], "no nu in trajectory.npz")
    axes[0].set_ylabel(r"$\|\nu_i\|$ [rad/s]")
    margin = run.margins
    threshold = run.get("config", "robot", "min_singular_margin")
    for k, (key, label) in enumerate(_MARGINS):
        ax = axes[k + 1]
        ax.set_ylabel(label)
        if margin is None:
            _no_data(ax, "no q or margin in trajectory.npz")
            continue
        _log_lines(ax, t, margin[..., k], robots, colors)
        if is_number(threshold):
            ax.axhline(threshold, color="tab:red", ls=":", lw=1.2,
                       label=f"min_singular_margin = {fmt(threshold)}")
        low = run.get("singular_margin", key) or {}
        # a zero minimum has no place on a log axis: the table of report.md gives it
        if is_number(low.get("min")) and is_number(low.get("t_s")) and low["min"] > 0:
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
    fig.suptitle(title(run, "actuator demand and singular margins"), fontsize=11)
    _save(fig, path)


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
    """One legend below all panels: the robots, then the predicted consensus."""
    seen: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab.startswith("robot") or lab == "predicted consensus":
                seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen), loc="outside lower center",
               ncol=min(len(seen), 5), fontsize=9, frameon=False)


# --- several runs ------------------------------------------------------------------------


def save_comparison(
    runs: Sequence[RunData], labels: Sequence[str], titles: Sequence[str],
    paths: Sequence[Path],
) -> None:
    """Draw the overlaid ``z`` profiles of ``runs`` (each holding ``z``).

    Parameters
    ----------
    runs : sequence of RunData
        At most ``len(RUN_STYLES)`` runs; run ``k`` is drawn in line style ``RUN_STYLES[k]``.
    labels : sequence of str
        Legend label of each run.
    titles, paths : sequence of 6
        Title and file of the figures of ``z_i1 .. z_i5`` (one component each) and of the
        figure of all five components, in that order.
    """
    if len(runs) > len(RUN_STYLES):
        raise ValueError(f"at most {len(RUN_STYLES)} runs can be told apart by line style, "
                         f"got {len(runs)}")
    # Colours by robot number over the union of the runs, so robot r has one colour even if
    # the runs have different fleets.
    numbers = sorted({r for run in runs for r in run.robot_numbers})
    colors = dict(zip(numbers, robot_colors(len(numbers)), strict=True))
    barred = all(run.barred for run in runs)
    for c in range(5):
        fig = Figure(figsize=(6.4, 4.2), layout="constrained")
        ax = fig.add_subplot()
        _plot_component(ax, runs, c, colors)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(z_label(c, barred))
        _comparison_legend(fig, labels, colors)
        fig.suptitle(titles[c], fontsize=11)
        _save(fig, paths[c])

    fig = Figure(figsize=(7.0, 9.0), layout="constrained")
    axes = fig.subplots(5, 1, sharex=True)
    for c, ax in enumerate(axes):
        _plot_component(ax, runs, c, colors)
        ax.set_ylabel(z_label(c, barred))
    axes[-1].set_xlabel("time [s]")
    _comparison_legend(fig, labels, colors)
    fig.suptitle(titles[5], fontsize=11)
    _save(fig, paths[5])


def _plot_component(
    ax: Axes, runs: Sequence[RunData], c: int, colors: Mapping[int, Any]
) -> None:
    """Component ``c`` of every robot of every run: colour by robot, line style by run."""
    for k, run in enumerate(runs):
        assert run.z is not None  # the caller checked (write_comparison)
        style = RUN_STYLES[k][1]
        for i, r in enumerate(run.robot_numbers):
            ax.plot(run.t, run.z[:, i, c], color=colors[r], ls=style, lw=_LW)
    ax.grid(True, alpha=0.3)
    ax.margins(x=0)


def _comparison_legend(fig: Figure, labels: Sequence[str], colors: Mapping[int, Any]) -> None:
    """One legend below the panels: the robots by colour, then the runs by line style."""
    robots = [Line2D([], [], color=c, lw=_LW, label=f"robot {r}") for r, c in colors.items()]
    styles = [Line2D([], [], color="0.15", lw=_LW, ls=RUN_STYLES[k][1], label=label)
              for k, label in enumerate(labels)]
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


def save_vehicle_paths(run: RunData, path: Path) -> None:
    """Draw ``vehicles.png``: every bridged robot's path and its vehicle's."""
    from matplotlib.figure import Figure

    from nhfleet.report.figures import _save, robot_colors

    paths = vehicle_paths(run)
    fig = Figure(figsize=(6.5, 6.5), layout="constrained")
    ax = fig.add_subplot()
    colors = robot_colors(run.n)
    for i, m in paths.items():
        c = colors[(i - 1) % len(colors)]
        if run.q is not None and i - 1 < run.q.shape[1]:
            q = run.q[:, i - 1]
            ok = np.isfinite(q[:, :2]).all(axis=1)
            ax.plot(q[ok, 0], q[ok, 1], color=c, lw=1.6, label=f"robot {i}")
        ax.plot(m[:, 1], m[:, 2], color=c, lw=1.2, ls="--", label=f"vehicle {i}")
        ax.plot(m[-1, 1], m[-1, 2], marker="s", color=c, ms=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title("robots and their vehicles", fontsize=11)
    _save(fig, path)
