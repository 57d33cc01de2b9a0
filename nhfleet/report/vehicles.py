"""The vehicles of a bridged run in its report: each vehicle's measured path against its
robot's, and each bridge's figures (command, path error, clamping, the final stop).

``trajectory.npz`` holds a vehicle's measured path as ``bridge_pose_<i>`` (rows ``t, x, y,
theta`` in the simulation's frame) and ``summary.json`` -> ``bridges.<i>`` its bridge's
final status (``nhfleet.bridge.record``). :func:`vehicle_tables` is plain text;
``nhfleet.report.figures.save_vehicle_paths`` draws ``vehicles.png``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from nhfleet.runfiles import RunData

__all__ = ["VEHICLES_FIGURE", "VEHICLES_CAPTION", "vehicle_paths", "vehicle_tables"]

#: The figure's file name in the run directory.
VEHICLES_FIGURE = "vehicles.png"
#: Its caption in report.md.
VEHICLES_CAPTION = ("Each bridged robot's recorded path (solid) and its vehicle's measured "
                    "path (dashed, mapped into the simulation's frame by the bridge's "
                    "anchor).")


def vehicle_paths(run: RunData) -> dict[int, np.ndarray]:
    """Robot number -> its vehicle's measured path (rows ``t, x, y, theta``)."""
    out = {}
    for name, arr in run.extra.items():
        if name.startswith("bridge_pose_") and name[12:].isdigit():
            a = np.asarray(arr, dtype=float).reshape(-1, 4)
            if len(a):
                out[int(name[12:])] = a
    return dict(sorted(out.items()))


def _f(value: Any, digits: int = 3) -> str:
    if isinstance(value, bool) or value is None:
        return "-" if value is None else str(value).lower()
    if isinstance(value, (int, float)) and np.isfinite(value):
        return f"{value:.{digits}g}"
    return str(value)


def vehicle_tables(summary: Mapping[str, Any]) -> list[str]:
    """``## Vehicles``: one row per bridge of ``summary.json`` (none without bridges)."""
    bridges = summary.get("bridges")
    if not isinstance(bridges, Mapping) or not bridges:
        return []
    head = ("| robot | state | command | feedback | path RMS m | path max m | final m | "
            "course RMS rad | clamped | lateral not followed m | setpoints | stop | "
            "standstill s | HOLD s |")
    rows = [head, "|" + "---|" * 14]
    for key in sorted(bridges, key=lambda k: int(k) if str(k).isdigit() else 0):
        b = bridges[key] if isinstance(bridges[key], Mapping) else {}
        cmp = b.get("measured_vs_simulated") or {}
        st = b.get("stream") or {}
        fb = b.get("feedback") or {}
        stop = b.get("stop") or {}
        frac = st.get("clamped_fraction")
        rows.append("| " + " | ".join([
            str(key), _f(b.get("state")), _f(b.get("command")),
            _f(fb.get("kind") if fb.get("enabled") else "off"),
            _f(cmp.get("position_rms_m")), _f(cmp.get("position_max_m")),
            _f(cmp.get("position_final_m")), _f(cmp.get("course_rms_rad")),
            "-" if frac is None else f"{100 * frac:.0f} %",
            _f(st.get("lateral_unfollowed_m")), _f(st.get("setpoints")),
            _f(stop.get("cause")), _f(stop.get("standstill_after_s")),
            _f(stop.get("hold_confirmed_after_s"))]) + " |")
    failed = [k for k, b in bridges.items() if isinstance(b, Mapping) and b.get("failed")]
    parts = ["## Vehicles", "Path: the vehicle's measured position against its robot's "
             "recorded one at the same simulated time (simulated metres). Course: the vehicle's "
             "heading against the direction of its robot's path, modulo pi. Clamped: the "
             "share of the stream time the limits cut the command. Stop: the bridge's last "
             "(time to standstill and to HOLD confirmed).", "\n".join(rows)]
    if failed:
        parts.append("**Failed bridges**: " + ", ".join(
            f"robot {k} ({bridges[k].get('detail')})" for k in sorted(failed)))
    return parts
