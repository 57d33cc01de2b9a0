"""The bridge's own safety, whatever the vehicle does: watchdog, emergency-stop latch, fence.

* :class:`Watchdog`: the robot's commands are stale once no new state has come for
  ``stale_after_s`` wall seconds (agent dead, network down, fleet stopped); the bridge then
  sends a zero velocity and HOLD at once (``nhfleet.bridge.process``), and never re-sends the last
  setpoint (MAVSDK's re-sending forever defeats the vehicle's own failsafe).
* :class:`EstopLatch`: ``<prefix>/control/estop`` engaged stops every bridge; it stays
  engaged until an explicit clear, whatever else arrives.
* :class:`Geofence`: a circle or a polygon in the vehicle's local NED (metres); the bridge
  stops the vehicle when it, or where it will be ``lookahead_s`` later at its present
  velocity, is closer than ``margin_m`` to the edge or outside. Latched: the vehicle stays in
  HOLD until the bridge is restarted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from nhfleet.net.estop import EstopLatch  # the latch every holder shares; re-exported here

__all__ = ["Watchdog", "EstopLatch", "Geofence"]


class Watchdog:
    """Freshness of the robot's commands.

    Parameters
    ----------
    stale_after_s : float
        Wall seconds without a new command after which commands are stale (> 0).
    """

    def __init__(self, stale_after_s: float) -> None:
        if not stale_after_s > 0:
            raise ValueError(f"stale_after_s must be > 0, got {stale_after_s!r}")
        self.stale_after_s = float(stale_after_s)
        self.last: float | None = None
        self.trips = 0

    def feed(self, now: float) -> None:
        """A new command arrived at wall time ``now``."""
        self.last = now

    def age(self, now: float) -> float:
        """Wall seconds since the newest command (inf: none yet)."""
        return math.inf if self.last is None else now - self.last

    def fresh(self, now: float) -> bool:
        """True while the newest command is younger than ``stale_after_s``."""
        return self.age(now) <= self.stale_after_s


@dataclass(frozen=True)
class Geofence:
    """A circle (``center``, ``radius``) or a polygon (``vertices``) in local NED, m.

    Attributes
    ----------
    center : (float, float) or None
        ``(north, east)`` of a circle.
    radius : float
        Its radius, m.
    vertices : tuple of (north, east), or None
        A simple polygon (at least 3 vertices, either orientation).
    margin_m : float
        Keep this far inside the edge.
    lookahead_s : float
        Also check where the vehicle will be this long from now at its velocity (a rover at
        1 m/s needs about 2 s to stop, as measured on ArduRover SITL).
    """

    center: tuple[float, float] | None = None
    radius: float = 0.0
    vertices: tuple[tuple[float, float], ...] | None = None
    margin_m: float = 0.0
    lookahead_s: float = 2.0

    def __post_init__(self) -> None:
        if (self.center is None) == (self.vertices is None):
            raise ValueError("a geofence is a circle (center, radius) or a polygon "
                             "(vertices), exactly one of them")
        if self.center is not None and not self.radius > 0:
            raise ValueError(f"geofence radius must be > 0 m, got {self.radius!r}")
        if self.vertices is not None and len(self.vertices) < 3:
            raise ValueError("a geofence polygon needs at least 3 vertices")
        if not (self.margin_m >= 0 and self.lookahead_s >= 0):
            raise ValueError("geofence margin and lookahead must be >= 0")

    @classmethod
    def circle(cls, north: float, east: float, radius: float, margin_m: float = 0.0,
               lookahead_s: float = 2.0) -> Geofence:
        """A circle of ``radius`` m around ``(north, east)``."""
        return cls(center=(float(north), float(east)), radius=float(radius),
                   margin_m=margin_m, lookahead_s=lookahead_s)

    @classmethod
    def polygon(cls, vertices: Sequence[Sequence[float]], margin_m: float = 0.0,
                lookahead_s: float = 2.0) -> Geofence:
        """A polygon of ``(north, east)`` vertices."""
        return cls(vertices=tuple((float(v[0]), float(v[1])) for v in vertices),
                   margin_m=margin_m, lookahead_s=lookahead_s)

    def clearance(self, north: float, east: float) -> float:
        """Signed distance to the edge, m: positive inside, negative outside."""
        if self.center is not None:
            return self.radius - math.hypot(north - self.center[0], east - self.center[1])
        assert self.vertices is not None
        verts = self.vertices
        inside = False
        best = math.inf
        for k in range(len(verts)):
            (n1, e1), (n2, e2) = verts[k], verts[(k + 1) % len(verts)]
            # ray casting along +east for inside, and the distance to this edge
            if (n1 > north) != (n2 > north):
                e_cross = e1 + (north - n1) * (e2 - e1) / (n2 - n1)
                if east < e_cross:
                    inside = not inside
            dn, de = n2 - n1, e2 - e1
            seg2 = dn * dn + de * de
            u = 0.0 if seg2 == 0 else max(0.0, min(1.0, ((north - n1) * dn + (east - e1) * de)
                                               / seg2))
            best = min(best, math.hypot(north - (n1 + u * dn), east - (e1 + u * de)))
        return best if inside else -best

    def violation(self, north: float, east: float, v_north: float = 0.0,
                  v_east: float = 0.0) -> str | None:
        """Why the vehicle must stop now (None if it may go on)."""
        here = self.clearance(north, east)
        if here < self.margin_m:
            return (f"at ({north:.2f}, {east:.2f}) m NED, {here:.2f} m from the geofence "
                    f"edge (margin {self.margin_m:g} m)")
        n2, e2 = north + v_north * self.lookahead_s, east + v_east * self.lookahead_s
        ahead = self.clearance(n2, e2)
        if ahead < self.margin_m:
            return (f"would reach ({n2:.2f}, {e2:.2f}) m NED in {self.lookahead_s:g} s, "
                    f"{ahead:.2f} m from the geofence edge (margin {self.margin_m:g} m)")
        return None
