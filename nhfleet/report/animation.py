"""The animation of a run: robots as bodies with two steering wheels, trails, links, a clock.

Drawn like :mod:`nhfleet.report.figures` (the other module of the project that imports
matplotlib): on the Agg canvas, never through ``pyplot``, with the same robot colours.

Geometry of a type (1,2) robot (Eq. 2, checked against :func:`nhfleet.agents.plant.plant_rhs`:
both wheel contact points roll without slipping): the steering wheels sit at
``P +- l_r e1``, ``e1 = (cos theta, sin theta)``, and wheel ``k`` rolls along the direction
``theta + beta_k + pi/2``. The body is drawn as a rectangle joining the two wheels, the
heading ``theta`` as an arrow along ``e1``.

:class:`FleetAnimation` builds the figure and updates its artists frame by frame
(:meth:`~FleetAnimation.draw_frame`), so a test can read a frame's content from the
artists; :func:`save_animation` writes it as GIF (Pillow) or MP4 (the ffmpeg that the
``imageio-ffmpeg`` wheel ships).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import animation as mpl_animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon
from numpy.typing import NDArray

from nhfleet.agents.errors import RunFileError
from nhfleet.foxglove.scene import links_of, outages_of
from nhfleet.report.figures import robot_colors
from nhfleet.report.markdown import title
from nhfleet.runfiles import RunData

__all__ = ["FleetAnimation", "frame_times", "robot_outline", "save_animation"]

Array = NDArray[np.float64]

#: Body width as a fraction of ``l_r`` (the paper gives only ``l_r``, half the length
#: between the wheels; the drawing needs some width to read as a body).
_BODY_WIDTH = 0.7
#: Drawn wheel length as a fraction of ``l_r``.
_WHEEL = 0.55


def frame_times(t: Array, fps: float, speed: float) -> Array:
    """Simulated time of each frame: one every ``speed / fps`` s from ``t[0]`` to ``t[-1]``.

    Parameters
    ----------
    t : ndarray, shape (T,)
        The run's sample times.
    fps : float
        Frames per second of the video.
    speed : float
        Simulated seconds per second of video.

    Returns
    -------
    ndarray
        ``floor((t[-1] - t[0]) * fps / speed) + 1`` times.
    """
    if fps <= 0 or speed <= 0:
        raise ValueError("fps and speed must be > 0")
    if t.size == 0:
        raise ValueError("the run has no samples to animate")
    step = speed / fps
    count = math.floor((float(t[-1]) - float(t[0])) / step + 1e-9) + 1
    return float(t[0]) + step * np.arange(count)


def robot_outline(q: Array, l_r: float) -> dict[str, Array]:
    """The drawn shapes of a robot at pose ``q = (x, y, theta, beta1, beta2)``.

    Returns
    -------
    dict
        ``body`` (4, 2) rectangle corners, ``wheel1`` / ``wheel2`` (2, 2) segment end points
        (centred on ``P + l_r e1`` and ``P - l_r e1``), ``heading`` (2, 2) from ``P`` along
        ``e1``.
    """
    x, y, th, b1, b2 = (float(v) for v in q[:5])
    p = np.array([x, y])
    e1 = np.array([math.cos(th), math.sin(th)])
    e2 = np.array([-math.sin(th), math.cos(th)])
    w = 0.5 * _BODY_WIDTH * l_r
    body = np.array([p + l_r * e1 + w * e2, p - l_r * e1 + w * e2,
                     p - l_r * e1 - w * e2, p + l_r * e1 - w * e2])
    out = {"body": body, "heading": np.array([p, p + 1.6 * l_r * e1])}
    for k, (side, beta) in enumerate(((1.0, b1), (-1.0, b2)), start=1):
        c = p + side * l_r * e1
        d = np.array([-math.sin(th + beta), math.cos(th + beta)])  # rolling direction
        out[f"wheel{k}"] = np.array([c - 0.5 * _WHEEL * l_r * d, c + 0.5 * _WHEEL * l_r * d])
    return out


@dataclass
class _RobotArtists:
    body: Polygon
    wheel1: Line2D
    wheel2: Line2D
    heading: Line2D
    trail: Line2D


class FleetAnimation:
    """The animated figure of a run.

    Parameters
    ----------
    run : RunData
        A run with ``q``.
    fps, speed : float
        Frames per video second and simulated seconds per video second
        (:func:`frame_times`).
    size_in : float
        Figure width and height, inches.
    trail_s : float or None
        Length of each trail in simulated seconds; None for the whole past.

    Attributes
    ----------
    times : ndarray
        Simulated time of each frame.
    rows : ndarray of int
        The sample of ``run`` each frame shows (the last sample at or before its time).
    robots : list of _RobotArtists
        Per robot the body polygon, both wheels, the heading and the trail.
    """

    def __init__(self, run: RunData, fps: float = 10.0, speed: float = 2.0,
                 size_in: float = 6.0, trail_s: float | None = None) -> None:
        if run.q is None:
            raise RunFileError(f"{run.trajectory_file} has no q: nothing to animate")
        self.run = run
        self.q = run.q
        self.times = frame_times(run.t, fps, speed)
        idx = np.searchsorted(run.t, self.times + 1e-9, side="right") - 1
        self.rows = np.clip(idx, 0, run.t.size - 1)
        self.fps, self.speed, self.trail_s = fps, speed, trail_s
        lr = run.get("config", "robot", "l_r_m")
        self.l_r = float(lr) if isinstance(lr, int | float) and lr > 0 else 0.5
        self.links = links_of(run.get("config"), run.n)
        self.outages = outages_of(run.get("config"))
        self.offsets = run.offsets
        eq = run.get("config", "law", "equation")
        # laws (22) and (31) drive z-bar to zero: the offsets are absolute; under (17) and
        # (27) the robots agree on a common value, so the shape floats with the fleet
        self.absolute_target = eq in (22, 31)
        self.fig = Figure(figsize=(size_in, size_in), layout="constrained")
        FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot()
        self._build()
        self.draw_frame(len(self.times) - 1)  # the widest clock text and the full extent
        self.fig.canvas.draw()
        # the layout is solved once: re-solving it on each frame cost most of the time
        self.fig.set_layout_engine("none")

    # --- construction ------------------------------------------------------------------

    def _build(self) -> None:
        ax, q, n = self.ax, self.q, self.run.n
        colors = robot_colors(n)
        finite = np.isfinite(q[..., :2]).all(axis=-1)
        pts = q[..., :2][finite]
        lo = pts.min(axis=0) if pts.size else np.array([-1.0, -1.0])
        hi = pts.max(axis=0) if pts.size else np.array([1.0, 1.0])
        if self.offsets is not None and self.absolute_target:
            lo, hi = np.minimum(lo, self.offsets.min(0)), np.maximum(hi, self.offsets.max(0))
        pad = 2.0 * self.l_r + 0.05 * float(np.max(hi - lo))
        centre, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) + pad
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(title(self.run, "fleet"), fontsize=10)
        self.edges = LineCollection([], colors="0.55", linewidths=0.8, zorder=1,
                                    linestyles="-")
        ax.add_collection(self.edges)
        self.down = LineCollection([], colors="tab:red", linewidths=1.2, zorder=1,
                                   linestyles="--")
        ax.add_collection(self.down)
        self.target: Line2D | None = None
        if self.offsets is not None:
            (self.target,) = ax.plot([], [], "D--", color="0.3", mfc="none", ms=8, lw=0.9,
                                     zorder=1, label="formation target")
        self.robots: list[_RobotArtists] = []
        for i in range(n):
            c = colors[i]
            (trail,) = ax.plot([], [], color=c, lw=1.0, alpha=0.7, zorder=2)
            body = Polygon(np.zeros((4, 2)), closed=True, fc=c, ec="k", lw=0.8, alpha=0.85,
                           zorder=3)
            ax.add_patch(body)
            (w1,) = ax.plot([], [], color="k", lw=3.0, solid_capstyle="butt", zorder=4)
            (w2,) = ax.plot([], [], color="k", lw=3.0, solid_capstyle="butt", zorder=4)
            (hd,) = ax.plot([], [], color=c, lw=1.6, zorder=4)
            self.robots.append(_RobotArtists(body, w1, w2, hd, trail))
        self.clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10,
                             family="monospace",
                             bbox={"fc": "white", "ec": "0.7", "alpha": 0.9})
        handles = [Line2D([], [], color=colors[i], lw=4, label=f"robot {r}")
                   for i, r in enumerate(self.run.robot_numbers[:10])]
        handles.append(Line2D([], [], color="0.55", lw=0.8, label="link"))
        if self.outages:
            handles.append(Line2D([], [], color="tab:red", ls="--", lw=1.2, label="link down"))
        if self.target is not None:
            handles.append(self.target)
        ax.legend(handles=handles, loc="lower right", fontsize=7, framealpha=0.85,
                  ncol=2 if len(handles) > 6 else 1)

    # --- one frame ---------------------------------------------------------------------

    def target_points(self, k: int) -> Array | None:
        """The formation target of frame ``k`` (N, 2), or None without a formation."""
        if self.offsets is None:
            return None
        if self.absolute_target:
            return self.offsets
        p = self.q[self.rows[k], :, :2]
        shift = np.nanmean(p - self.offsets, axis=0)
        return self.offsets + shift

    def draw_frame(self, k: int) -> list[Any]:
        """Move every artist to frame ``k``; return the artists changed."""
        row = int(self.rows[k])
        t_frame = float(self.times[k])
        q = self.q
        start = 0
        if self.trail_s is not None:
            start = int(np.searchsorted(self.run.t, self.run.t[row] - self.trail_s))
        changed: list[Any] = []
        for i, art in enumerate(self.robots):
            qi = q[row, i]
            art.trail.set_data(q[start:row + 1, i, 0], q[start:row + 1, i, 1])
            visible = bool(np.isfinite(qi).all())
            for a in (art.body, art.wheel1, art.wheel2, art.heading):
                a.set_visible(visible)
            if visible:
                shape = robot_outline(qi, self.l_r)
                art.body.set_xy(shape["body"])
                art.wheel1.set_data(shape["wheel1"][:, 0], shape["wheel1"][:, 1])
                art.wheel2.set_data(shape["wheel2"][:, 0], shape["wheel2"][:, 1])
                art.heading.set_data(shape["heading"][:, 0], shape["heading"][:, 1])
            changed += [art.trail, art.body, art.wheel1, art.wheel2, art.heading]
        up, down = [], []
        t_row = float(self.run.t[row])
        for i, j in self.links:
            seg = [q[row, j - 1, :2], q[row, i - 1, :2]]  # sender j -> receiver i
            out = any(r == i and s == j and a <= t_row < b for r, s, a, b in self.outages)
            (down if out else up).append(seg)
        self.edges.set_segments(up)
        self.down.set_segments(down)
        target = self.target_points(k)
        if self.target is not None and target is not None:
            closed = np.vstack([target, target[:1]])
            self.target.set_data(closed[:, 0], closed[:, 1])
            changed.append(self.target)
        self.clock.set_text(f"t = {t_frame:6.2f} s")
        changed += [self.edges, self.down, self.clock]
        return changed

    def animation(self) -> mpl_animation.FuncAnimation:
        """A matplotlib animation of every frame."""
        return mpl_animation.FuncAnimation(
            self.fig, self.draw_frame, frames=len(self.times), interval=1000.0 / self.fps,
            blit=False, repeat=False)


def save_animation(run: RunData, path: str | Path, fps: float = 10.0, speed: float = 2.0,
                   dpi: float = 80.0, trail_s: float | None = None) -> Path:
    """Write the animation of ``run`` to ``path`` (``.gif`` or ``.mp4``); return the path.

    Raises
    ------
    ValueError
        If the suffix is neither ``.gif`` nor ``.mp4``, or ``run`` has no ``q``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: the animation is written as .gif or .mp4")
    anim_fig = FleetAnimation(run, fps=fps, speed=speed, trail_s=trail_s)
    writer: mpl_animation.AbstractMovieWriter
    if suffix == ".gif":
        writer = mpl_animation.PillowWriter(fps=fps)
    else:
        # the ffmpeg binary ships inside the imageio-ffmpeg wheel: no system ffmpeg needed
        import imageio_ffmpeg
        from matplotlib import rcParams

        rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        writer = mpl_animation.FFMpegWriter(fps=fps, codec="libx264",
                                            extra_args=["-pix_fmt", "yuv420p"])
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer renders each frame itself; the animation's own redraw after each frame
    # (draw_idle, for a window that is not there) would render every frame once more
    anim_fig.fig.canvas.draw_idle = lambda *args, **kwargs: None  # type: ignore[method-assign]
    anim_fig.animation().save(str(path), writer=writer, dpi=dpi)
    return path
