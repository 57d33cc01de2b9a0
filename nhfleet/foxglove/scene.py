"""Foxglove messages of a fleet: one robot's pose, its drawn body and wheels, its values,
the graph's links and the network statistics (see :mod:`nhfleet.foxglove`).

:class:`FleetChannels` opens every topic in one ``foxglove.Context`` (a file's or a live
server's) and logs one sample at a time, so the export and the live stream write the same
messages. Geometry as :mod:`nhfleet.report.animation`: wheel ``k`` at ``+-l_r`` along the
body's x axis, rolling along ``theta + beta_k + pi/2``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["WORLD", "frame_of", "links_of", "outages_of", "STATE_SCHEMA", "NETSTATS_SCHEMA",
           "FleetChannels", "quaternion_z"]

#: The fixed frame of every pose.
WORLD = "world"

#: JSON schema of ``/robot/<i>/state``: what the Plot panel plots.
STATE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "nhfleet.RobotState",
    "properties": {
        "robot": {"type": "integer"},
        "t": {"type": "number", "description": "simulated time, s"},
        "z": {"type": "array", "items": {"type": "number"}, "description": "chained form"},
        "u": {"type": "array", "items": {"type": "number"}},
        "nu": {"type": "array", "items": {"type": "number"}, "description": "rad/s"},
        "q": {"type": "array", "items": {"type": "number"}},
        "margins": {"type": "array", "items": {"type": "number"},
                    "description": "|sin(b2-b1)|, |sin b1 sin b2|"},
        "saturated": {"type": "boolean"},
    },
}
#: JSON schema of ``/network/stats``.
NETSTATS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "nhfleet.NetStats",
    "properties": {
        "t": {"type": "number"},
        "final": {"type": "boolean"},
        "totals": {"type": "object"},
        "links": {"type": "array", "items": {"type": "object"}},
    },
}

_BODY_WIDTH, _WHEEL, _WHEEL_WIDTH = 0.7, 0.55, 0.12  # fractions of l_r, as the animation


def frame_of(robot: int) -> str:
    """The frame of robot ``robot`` (1-based)."""
    return f"robot_{robot}"


def quaternion_z(angle: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``angle`` about the z axis."""
    return 0.0, 0.0, math.sin(0.5 * angle), math.cos(0.5 * angle)


def links_of(config: Any, n: int) -> list[tuple[int, int]]:
    """The graph's links ``(i, j)`` (robot ``i`` hears robot ``j``, 1-based) from a config."""
    graph = config.get("graph", {}) if isinstance(config, dict) else {}
    out: list[tuple[int, int]] = []
    if "adjacency_per_s" in graph:
        a = np.asarray(graph["adjacency_per_s"], dtype=float)
        if a.shape == (n, n):
            out = [(int(i) + 1, int(j) + 1) for i, j in np.argwhere(a > 0) if i != j]
    elif "edges" in graph:
        out = [(int(e[0]), int(e[1])) for e in graph["edges"] if float(e[2]) > 0]
    return out


def outages_of(config: Any) -> list[tuple[int, int, float, float]]:
    """``[network.outages]`` of a config as ``(receiver, sender, start_s, end_s)``."""
    net = config.get("network", {}) if isinstance(config, dict) else {}
    out = []
    for o in net.get("outages", []) if isinstance(net, dict) else []:
        try:
            out.append((int(o["receiver"]), int(o["sender"]), float(o["start_s"]),
                        float(o["end_s"])))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _rgba(color: Sequence[float], alpha: float = 1.0) -> Any:
    from foxglove.messages import Color

    return Color(r=float(color[0]), g=float(color[1]), b=float(color[2]), a=alpha)


def _stamp(t: float) -> Any:
    from foxglove.messages import Timestamp

    ns = max(round(t * 1e9), 0)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _pose(x: float, y: float, z: float, yaw: float) -> Any:
    from foxglove.messages import Pose, Quaternion, Vector3

    qx, qy, qz, qw = quaternion_z(yaw)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz,
                                                                        w=qw))


def _palette(n: int) -> list[tuple[float, float, float]]:
    """matplotlib's tab10 (the figures' robot colours) without importing matplotlib."""
    tab10 = ["1f77b4", "ff7f0e", "2ca02c", "d62728", "9467bd", "8c564b", "e377c2",
             "7f7f7f", "bcbd22", "17becf"]
    return [tuple(int(h[k:k + 2], 16) / 255 for k in (0, 2, 4))  # type: ignore[misc]
            for h in (tab10[i % 10] for i in range(n))]


class FleetChannels:
    """Every topic of :mod:`nhfleet.foxglove` for a fleet, in one Foxglove context.

    Parameters
    ----------
    context : foxglove.Context
        Where the channels log (an MCAP writer's or a WebSocket server's).
    robots : sequence of int
        Robot numbers 1..N.
    l_r : float
        Half the distance between the steering wheels, m.
    links : sequence of (int, int)
        ``(i, j)``: robot ``i`` hears robot ``j``.
    offsets : array (N, 2) or None
        Formation target, if any.
    """

    def __init__(self, context: Any, robots: Sequence[int], l_r: float,
                 links: Sequence[tuple[int, int]] = (), offsets: Any = None) -> None:
        from foxglove import Channel
        from foxglove.channels import FrameTransformChannel, SceneUpdateChannel

        self.robots = list(robots)
        self.l_r = l_r
        self.links = list(links)
        self.offsets = None if offsets is None else np.asarray(offsets, dtype=float)
        self.colors = dict(zip(self.robots, _palette(len(self.robots)), strict=True))
        self.tf = {r: FrameTransformChannel(f"/robot/{r}/tf", context=context)
                   for r in self.robots}
        self.scene = {r: SceneUpdateChannel(f"/robot/{r}/scene", context=context)
                      for r in self.robots}
        self.state = {r: Channel(f"/robot/{r}/state", schema=STATE_SCHEMA, context=context)
                      for r in self.robots}
        self.edges = SceneUpdateChannel("/graph/edges", context=context)
        self.target = (SceneUpdateChannel("/formation/target", context=context)
                       if self.offsets is not None else None)
        self.netstats = Channel("/network/stats", schema=NETSTATS_SCHEMA, context=context)
        self.positions: dict[int, tuple[float, float]] = {}

    # --- messages ----------------------------------------------------------------------

    def transform(self, robot: int, t: float, q: Sequence[float]) -> Any:
        """FrameTransform ``world`` -> ``robot_<i>`` at pose ``q``."""
        from foxglove.messages import FrameTransform, Quaternion, Vector3

        qx, qy, qz, qw = quaternion_z(float(q[2]))
        return FrameTransform(timestamp=_stamp(t), parent_frame_id=WORLD,
                              child_frame_id=frame_of(robot),
                              translation=Vector3(x=float(q[0]), y=float(q[1]), z=0.0),
                              rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))

    def robot_scene(self, robot: int, t: float, q: Sequence[float],
                    saturated: bool = False) -> Any:
        """SceneUpdate: body, both wheels at their steering angles, heading, label."""
        from foxglove.messages import (
            ArrowPrimitive,
            CubePrimitive,
            SceneEntity,
            SceneUpdate,
            TextPrimitive,
            Vector3,
        )

        lr, c = self.l_r, self.colors[robot]
        body = CubePrimitive(pose=_pose(0.0, 0.0, 0.5 * 0.3 * lr, 0.0),
                             size=Vector3(x=2 * lr, y=_BODY_WIDTH * lr, z=0.3 * lr),
                             color=_rgba(c, 0.85))
        wheels = [CubePrimitive(pose=_pose(side * lr, 0.0, 0.35 * lr, beta + 0.5 * math.pi),
                                size=Vector3(x=_WHEEL * lr, y=_WHEEL_WIDTH * lr, z=0.25 * lr),
                                color=_rgba((0.9, 0.1, 0.1) if saturated else (0.1, 0.1, 0.1)))
                  for side, beta in ((1.0, float(q[3])), (-1.0, float(q[4])))]
        heading = ArrowPrimitive(pose=_pose(0.0, 0.0, 0.35 * lr, 0.0), shaft_length=1.2 * lr,
                                 shaft_diameter=0.06 * lr, head_length=0.3 * lr,
                                 head_diameter=0.18 * lr, color=_rgba(c))
        label = TextPrimitive(pose=_pose(0.0, 0.0, 0.9 * lr, 0.0), billboard=True,
                              font_size=14.0, scale_invariant=True, color=_rgba((0, 0, 0)),
                              text=f"robot {robot}")
        entity = SceneEntity(timestamp=_stamp(t), frame_id=frame_of(robot), id="robot",
                             frame_locked=True, cubes=[body, *wheels], arrows=[heading],
                             texts=[label])
        return SceneUpdate(entities=[entity])

    def edges_scene(self, t: float, down: Sequence[tuple[int, int]] = ()) -> Any:
        """SceneUpdate: a line per link between the robots' latest positions (red: down)."""
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
            SceneUpdate,
        )

        lines = []
        for key, color in (("up", (0.45, 0.45, 0.45)), ("down", (0.85, 0.1, 0.1))):
            pts = []
            for i, j in self.links:
                if ((i, j) in down) != (key == "down"):
                    continue
                if i in self.positions and j in self.positions:
                    for r in (j, i):
                        x, y = self.positions[r]
                        pts.append(Point3(x=x, y=y, z=0.05))
            if pts:
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineList,
                                           pose=_pose(0, 0, 0, 0), thickness=2.0,
                                           scale_invariant=True, points=pts,
                                           color=_rgba(color)))
        entity = SceneEntity(timestamp=_stamp(t), frame_id=WORLD, id="links", lines=lines)
        return SceneUpdate(entities=[entity])

    def target_scene(self, t: float) -> Any:
        """SceneUpdate: the formation target as a closed dashed outline of its points."""
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
            SceneUpdate,
        )

        assert self.offsets is not None
        pts = [Point3(x=float(x), y=float(y), z=0.02) for x, y in self.offsets]
        line = LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_pose(0, 0, 0, 0),
                             thickness=1.5, scale_invariant=True, points=pts,
                             color=_rgba((0.3, 0.3, 0.3)))
        return SceneUpdate(entities=[SceneEntity(timestamp=_stamp(t), frame_id=WORLD,
                                                 id="target", lines=[line])])

    # --- logging -----------------------------------------------------------------------

    @staticmethod
    def _ns(t: float) -> int:
        return max(round(t * 1e9), 0)

    def log_sample(self, robot: int, t: float, q: Sequence[float], *,
                   z: Sequence[float] | None = None, u: Sequence[float] | None = None,
                   nu: Sequence[float] | None = None, margins: Sequence[float] | None = None,
                   saturated: bool = False, log_time: int | None = None) -> None:
        """Log robot ``robot``'s pose, scene and values at simulated time ``t``."""
        ns = self._ns(t) if log_time is None else log_time
        self.tf[robot].log(self.transform(robot, t, q), log_time=ns)
        self.scene[robot].log(self.robot_scene(robot, t, q, saturated), log_time=ns)
        msg: dict[str, Any] = {"robot": robot, "t": t, "q": [float(v) for v in q],
                               "saturated": bool(saturated)}
        for key, value in (("z", z), ("u", u), ("nu", nu), ("margins", margins)):
            if value is not None:
                msg[key] = [float(v) if math.isfinite(v) else None for v in value]
        self.state[robot].log(msg, log_time=ns)
        self.positions[robot] = (float(q[0]), float(q[1]))

    def log_edges(self, t: float, down: Sequence[tuple[int, int]] = (),
                  log_time: int | None = None) -> None:
        """Log the links at the robots' latest positions."""
        self.edges.log(self.edges_scene(t, down),
                       log_time=self._ns(t) if log_time is None else log_time)

    def log_target(self, t: float, log_time: int | None = None) -> None:
        """Log the formation target (nothing without a formation)."""
        if self.target is not None:
            self.target.log(self.target_scene(t),
                            log_time=self._ns(t) if log_time is None else log_time)

    def log_netstats(self, t: float, stats: Mapping[str, Any],
                     log_time: int | None = None) -> None:
        """Log the emulator's statistics (totals, links, final)."""
        msg = {"t": t, "final": bool(stats.get("final", False)),
               "totals": dict(stats.get("totals") or {}),
               "links": [dict(ln) for ln in stats.get("links") or [] if isinstance(ln, Mapping)]}
        self.netstats.log(_plain(msg), log_time=self._ns(t) if log_time is None else log_time)


def _plain(obj: Any) -> Any:
    """JSON-ready: non-finite floats to None, tuples to lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj
