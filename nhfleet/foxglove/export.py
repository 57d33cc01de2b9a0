"""``nhfleet export DIR --mcap FILE [--every K]``: a run as MCAP, for Foxglove.

Every sample of ``trajectory.npz`` (or every ``K``-th) becomes, per robot, a FrameTransform,
a SceneUpdate of its body and wheels and a plottable JSON message (topics:
:mod:`nhfleet.foxglove`), written by ``foxglove-sdk``'s MCAP writer with the well-known
schemas embedded; the links are updated at every exported sample, the formation target once,
and a networked run's final network statistics (``summary.json``) close the file. Log times
are the simulated times (t = 0 at the epoch). The layout is written beside the file
(:func:`nhfleet.foxglove.layout.layout_path`), and the scenario as MCAP metadata.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from nhfleet.agents.errors import RunFileError
from nhfleet.net.config import flags

__all__ = ["export_mcap", "add_arguments", "run"]


def export_mcap(run_dir: str | Path, out: str | Path, every: int = 1) -> dict[str, Any]:
    """Write the run as MCAP to ``out`` and its layout beside it.

    Parameters
    ----------
    run_dir : str or Path
        A run directory (:func:`nhfleet.runfiles.load_run`) with ``q``.
    out : str or Path
        The MCAP file (overwritten).
    every : int
        Export every ``every``-th sample (the last one always).

    Returns
    -------
    dict
        ``mcap``, ``layout`` (paths), ``samples`` (rows exported), ``messages`` (count).
    """
    import foxglove

    from nhfleet.foxglove.layout import layout_path, write_layout
    from nhfleet.foxglove.scene import FleetChannels, links_of, outages_of
    from nhfleet.runfiles import load_run, to_json

    run = load_run(run_dir)
    if run.q is None:
        raise RunFileError(f"{run.trajectory_file} has no q: no poses to export")
    if every < 1:
        raise ValueError("--every must be >= 1")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lr = run.get("config", "robot", "l_r_m")
    l_r = float(lr) if isinstance(lr, int | float) and lr > 0 else 0.5
    config = run.get("config")
    robots = run.robot_numbers
    links = links_of(config, run.n)
    outages = outages_of(config)
    rows = list(range(0, run.t.size, every))
    if rows[-1] != run.t.size - 1:
        rows.append(run.t.size - 1)
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    messages = 0
    try:
        writer.write_metadata("nhfleet", {
            "scenario": str(run.summary.get("scenario", "run")),
            "source": str(run.summary.get("source", "")),
            "producer": json.dumps(to_json(run.get("producer"))),
            "config": json.dumps(to_json(config)),
        })
        fleet = FleetChannels(ctx, robots, l_r, links, run.offsets)
        if run.offsets is not None:
            fleet.log_target(float(run.t[0]))
            messages += 1
        margins = run.margins
        for k in rows:
            t = float(run.t[k])
            for i, r in enumerate(robots):
                q = run.q[k, i]
                if not np.isfinite(q).all():
                    continue  # a gap in a recording stays a gap
                fleet.log_sample(
                    r, t, q,
                    z=None if run.z is None else run.z[k, i],
                    u=None if run.u is None else run.u[k, i],
                    nu=None if run.nu is None else run.nu[k, i],
                    margins=None if margins is None else margins[k, i],
                    saturated=bool(run.saturated[k, i]) if run.saturated is not None
                    else False)
                messages += 3
            down = [(i, j) for i, j in links
                    if any(a == i and b == j and s <= t < e for a, b, s, e in outages)]
            fleet.log_edges(t, down)
            messages += 1
        net = run.get("network")
        if isinstance(net, dict):
            fleet.log_netstats(float(run.t[-1]), {**net, "final": True})
            messages += 1
    finally:
        writer.close()
    extent = 10.0
    pts = run.q[..., :2][np.isfinite(run.q[..., :2]).all(axis=-1)]
    if pts.size:
        extent = float(max(np.abs(pts).max(), 1.0)) * 1.2
    layout = write_layout(layout_path(out), robots, run.offsets is not None, extent)
    return {"mcap": out, "layout": layout, "samples": len(rows), "messages": messages}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet export``."""
    p.add_argument("run_dir", help="directory with trajectory.npz and summary.json")
    p.add_argument("--mcap", required=True, metavar="FILE", type=flags.out_file(".mcap"),
                   help="the MCAP file to write")
    p.add_argument("--every", type=flags.integer(1), default=1, metavar="K",
                   help="export every K-th sample (default 1: all)")


def run(args: argparse.Namespace) -> int:
    """Run ``nhfleet export``."""
    res = export_mcap(args.run_dir, args.mcap, every=args.every)
    print(f"wrote {res['mcap']} ({res['samples']} samples, {res['messages']} messages) and "
          f"the Foxglove layout {res['layout']}")
    return 0
