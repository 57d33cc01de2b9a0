"""What the recorder keeps of the bridges: their last status and the measured poses.

:class:`BridgeRecord` files the messages of ``<prefix>/robot/<i>/bridge/status`` and
``.../bridge/pose`` and gives ``summary.json``'s ``bridges`` section: per bridged robot its
last status figures (phase, clamping, safety, signing) and the measured-versus-simulated
path (the measured pose against the robot's recorded ``q`` at the same simulated time),
plus the measured paths as arrays for ``trajectory.npz`` (``bridge_pose_<i>``: rows of
``t, x, y, theta``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from nhfleet.net.checks import MalformedLog
from nhfleet.net.wire import Pose, WireError, decode

__all__ = ["BridgeRecord", "bridged_robots", "FINAL_STATES"]

#: The states of a bridge's last status once it has ended.
FINAL_STATES = ("done", "error")


def bridged_robots(scenario: Any) -> tuple[int, ...]:
    """The robots a ``[[bridge]]`` table drives (none if the tables do not load)."""
    from nhfleet.net.config.bridge import load_bridges

    try:
        return tuple(sorted(b.robot for b in load_bridges(scenario)))
    except Exception:  # a scenario the recorder runs was checked on load already
        return ()

#: Measured poses kept per robot (20 Hz for an hour); older ones are thinned out.
MAX_POSES = 72_000


class BridgeRecord:
    """The bridges' messages of one run, as the recorder receives them."""

    def __init__(self, prefix: str, expected: tuple[int, ...] = ()) -> None:
        self.head = f"{prefix}/robot/"
        #: the robots the scenario's [[bridge]] tables drive
        self.expected = tuple(expected)
        self.status: dict[str, dict[str, Any]] = {}
        self.poses: dict[int, list[tuple[float, float, float, float]]] = {}
        self.malformed = MalformedLog()

    def wants(self, key: str) -> bool:
        """Whether ``key`` is a bridge's key."""
        return key.startswith(self.head) and "/bridge/" in key

    def handle(self, key: str, payload: bytes, t0_wall: float | None, time_scale: float
               ) -> None:
        """File one bridge message (never raises on a bad payload)."""
        parts = key[len(self.head):].split("/")
        if len(parts) != 3 or not parts[0].isdigit():
            self.malformed(f"{key}: not a bridge key")
            return
        robot, what = int(parts[0]), parts[2]
        if what == "status":
            msg = decode(payload, ("status",))
            if isinstance(msg, WireError):
                self.malformed(f"{key}: {msg}")
            else:
                self.status[str(robot)] = msg
        elif what == "pose":
            pose = Pose.from_wire(payload)
            if isinstance(pose, WireError) or pose.robot != robot:
                self.malformed(f"{key}: {pose if isinstance(pose, WireError) else 'robot'}")
                return
            if t0_wall is None:
                return  # before the go: no simulated time to put it at
            rows = self.poses.setdefault(robot, [])
            if len(rows) >= MAX_POSES:
                del rows[::2]
            rows.append(((float(pose.tw) - t0_wall) * time_scale, *map(float, pose.pose)))

    def done(self) -> bool:
        """Every expected bridge has sent its final status (its last stop in it)."""
        return all(self.status.get(str(i), {}).get("state") in FINAL_STATES
                   for i in self.expected)

    def arrays(self) -> dict[str, np.ndarray]:
        """``bridge_pose_<i>``: the measured path of robot ``i``, rows ``t, x, y, theta``."""
        return {f"bridge_pose_{i}": np.asarray(rows, dtype=float).reshape(-1, 4)
                for i, rows in sorted(self.poses.items())}

    def summary(self, t: np.ndarray, q: np.ndarray) -> dict[str, Any] | None:
        """``summary.json``'s ``bridges`` (None without bridges).

        Parameters
        ----------
        t : ndarray, shape (T,)
            The recorded time grid, s.
        q : ndarray, shape (T, N, 5)
            The recorded plant states (NaN where a sample is missing).
        """
        robots = sorted({int(r) for r in self.status} | set(self.poses) | set(self.expected))
        if not robots:
            return None
        out: dict[str, Any] = {}
        for i in robots:
            st = self.status.get(str(i), {})
            entry: dict[str, Any] = {"state": st.get("state"), "detail": st.get("detail")}
            # a bridge that never reported, or whose last word was not its end, failed:
            # its vehicle was not driven, or not stopped by it (its own failsafes acted)
            entry["final"] = st.get("state") in FINAL_STATES
            entry["failed"] = st.get("state") != "done"
            if not st:
                entry["state"] = "failed"
                entry["detail"] = (f"no status from robot {i}'s bridge: it never ran or died "
                                   f"at start (see logs/bridge-{i}.log)")
            elif not entry["final"]:
                entry["detail"] = (f"the bridge's last status was {st.get('state')!r}, never "
                                   f"its end: it died or hung (see logs/bridge-{i}.log); "
                                   f"last: {st.get('detail')}")
            for k in ("phase", "profile", "command", "stream", "safety", "stop", "stops",
                      "signing", "arming", "vehicle", "feedback", "fleet", "tlog", "errors"):
                if k in st:
                    entry[k] = st[k]
            entry["measured_vs_simulated"] = _compare(self.poses.get(i, []), t, q[:, i - 1])
            out[str(i)] = entry
        return out


def _compare(rows: list[tuple[float, float, float, float]], t: np.ndarray, q: np.ndarray
             ) -> dict[str, Any] | None:
    """Measured pose against the recorded one at the same time (linear interpolation)."""
    if not rows or t.size < 2:
        return None
    m = np.asarray(rows, dtype=float)
    ok = np.isfinite(q[:, 0])
    if ok.sum() < 2:
        return None
    inside = (m[:, 0] >= t[ok][0]) & (m[:, 0] <= t[ok][-1])
    m = m[inside]
    if not len(m):
        return None
    x = np.interp(m[:, 0], t[ok], q[ok, 0])
    y = np.interp(m[:, 0], t[ok], q[ok, 1])
    th = np.interp(m[:, 0], t[ok], q[ok, 2])
    d = np.hypot(m[:, 1] - x, m[:, 2] - y)
    dth = np.abs((m[:, 3] - th + math.pi) % (2 * math.pi) - math.pi)
    return {"poses": len(m), "t_first_s": float(m[0, 0]), "t_last_s": float(m[-1, 0]),
            "position_rms_m": float(np.sqrt(np.mean(d * d))), "position_max_m": float(d.max()),
            "position_final_m": float(d[-1]), "heading_rms_rad": float(np.sqrt(np.mean(
                dth * dth))), "heading_max_rad": float(dth.max()),
            **_course(m, t[ok], q[ok])}


#: Robot speeds below this (simulated m/s) give no course to compare a heading with.
COURSE_MIN_SPEED = 0.05


def _course(m: np.ndarray, t: np.ndarray, q: np.ndarray) -> dict[str, Any]:
    """The vehicle's heading against the robot's course (the direction of its recorded
    path), modulo pi: what ``track`` steers by, where ``heading_rms_rad`` compares with the
    robot's own ``theta``, which a robot moving sideways does not point along. A vehicle
    reversing along the path counts as on course. Only where the robot moves at
    :data:`COURSE_MIN_SPEED` or more; ``None`` where it never does. ``t``, ``q``: the
    recorded samples (at least two, as :func:`_compare` ensures)."""
    vx = np.interp(m[:, 0], t, np.gradient(q[:, 0], t))
    vy = np.interp(m[:, 0], t, np.gradient(q[:, 1], t))
    moving = np.hypot(vx, vy) >= COURSE_MIN_SPEED
    if not moving.any():
        return {"course_rms_rad": None, "course_max_rad": None, "course_poses": 0}
    off = np.abs((m[moving, 3] - np.arctan2(vy[moving], vx[moving]) + math.pi / 2)
                 % math.pi - math.pi / 2)
    return {"course_rms_rad": float(np.sqrt(np.mean(off * off))),
            "course_max_rad": float(off.max()), "course_poses": int(moving.sum())}
