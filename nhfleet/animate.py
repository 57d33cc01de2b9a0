"""``nhfleet animate DIR [--out FILE.gif|.mp4] [--fps F] [--speed S]``: watch a run.

The robots as bodies with their two steering wheels and heading, their trails, the
communication links (red and dashed while an outage holds a link down), a clock, and for
a formation the target shape; drawn by :mod:`nhfleet.report.animation`. Without
``--out`` the file is ``DIR/animation.gif``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nhfleet.net.config import flags

__all__ = ["DEFAULT_NAME", "add_arguments", "run"]

#: File name of the animation in the run directory when ``--out`` is not given.
DEFAULT_NAME = "animation.gif"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet animate``."""
    p.add_argument("run_dir", help="directory with trajectory.npz and summary.json")
    p.add_argument("--out", default=None, metavar="FILE", type=flags.out_file(".gif", ".mp4"),
                   help=f"a .gif (Pillow) or .mp4 (ffmpeg) file (default: DIR/{DEFAULT_NAME})")
    p.add_argument("--fps", type=flags.real(0.1, 120.0), default=10.0,
                   help="frames per second (default 10)")
    p.add_argument("--speed", type=flags.positive, default=None, metavar="S",
                   help="simulated seconds per video second (default: the run in about 12 s)")
    p.add_argument("--trail", type=flags.positive, default=None, metavar="SECONDS",
                   help="length of the trails in simulated seconds (default: the whole past)")
    p.add_argument("--dpi", type=flags.real(10.0, 1200.0), default=80.0,
                   help="resolution (default 80: 480 px)")


def default_speed(duration_s: float) -> float:
    """A speed that shows ``duration_s`` simulated seconds in about 12 s of video."""
    return max(duration_s / 12.0, 0.1)


def run(args: argparse.Namespace) -> int:
    """Write the animation; a missing run directory is exit code 2 (:mod:`nhfleet.cli`)."""
    # matplotlib only for this command, not for `nhfleet --help`
    from nhfleet.report.animation import save_animation
    from nhfleet.runfiles import load_run

    data = load_run(args.run_dir)
    out = Path(args.out) if args.out else data.path / DEFAULT_NAME
    duration = float(data.t[-1] - data.t[0]) if data.t.size else 0.0
    speed = args.speed if args.speed is not None else default_speed(duration)
    save_animation(data, out, fps=args.fps, speed=speed, dpi=args.dpi, trail_s=args.trail)
    print(f"wrote {out} ({duration:g} s simulated at {speed:g}x, {args.fps:g} fps)")
    return 0
