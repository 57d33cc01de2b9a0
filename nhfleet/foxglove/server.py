"""``nhfleet run --foxglove [PORT]``: the running fleet over the Foxglove WebSocket protocol.

A ``foxglove-sdk`` WebSocket server in the launcher, fed by the launcher's
:class:`nhfleet.live.FleetMonitor`: each robot state heard becomes the messages of
:class:`nhfleet.foxglove.scene.FleetChannels` (the topics of an exported MCAP file, so the
same layout opens both), at most :data:`MAX_RATE_HZ` per robot (a Foxglove view needs no
more, and the launcher shares the CPU with the fleet); the links every 0.2 s, the
formation target every second (for clients that join late), the emulator's statistics as
they come. Messages carry the simulated time as their timestamp and the wall time of
their arrival as log time. Open Foxglove, "Open connection", ``ws://HOST:PORT``.
"""

from __future__ import annotations

import math
import time
from typing import Any

__all__ = ["MAX_RATE_HZ", "LiveFoxglove"]

#: Messages per robot per wall second, at most.
MAX_RATE_HZ = 25.0


class LiveFoxglove:
    """The WebSocket server of a running fleet.

    Parameters
    ----------
    monitor : nhfleet.live.FleetMonitor
        Where the states and statistics come from (its listeners are set here).
    scenario : nhfleet.net.config.scenario.Scenario
        The fleet (robots, ``l_r``, graph, formation, outages).
    port : int
        TCP port (0: any free one; :attr:`port` tells which).
    host : str
        Interface to listen on.
    """

    def __init__(self, monitor: Any, scenario: Any, port: int = 8765,
                 host: str = "127.0.0.1") -> None:
        import foxglove

        from nhfleet.foxglove.scene import FleetChannels, links_of, outages_of

        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"nhfleet {scenario.name}", host=host,
                                                port=port, context=self.context)
        except RuntimeError as exc:  # the launcher reports a RuntimeError in one line
            raise RuntimeError(f"--foxglove {port}: {exc}; give another port") from None
        self.port = int(self.server.port)
        raw = scenario.raw
        self.outages = outages_of(raw)
        self.fleet = FleetChannels(self.context, list(range(1, scenario.n + 1)),
                                   float(scenario.transform.l_r), links_of(raw, scenario.n),
                                   scenario.offsets)
        self.monitor = monitor
        self.last: dict[int, float] = {}
        self.t = 0.0
        self.next_edges = 0.0
        self.next_target = 0.0
        self.sent = 0
        monitor.listeners.append(self.on_state)
        monitor.netstats_listeners.append(self.on_netstats)

    def on_state(self, msg: dict[str, Any]) -> None:
        """A robot's ``state`` message (decoded): log it, at most MAX_RATE_HZ per robot."""
        now = time.time()
        robot = int(msg["robot"])
        if now - self.last.get(robot, -math.inf) < 1.0 / MAX_RATE_HZ and not msg.get("last"):
            return
        self.last[robot] = now
        t = float(msg["t"])
        self.t = max(self.t, t)
        self.fleet.log_sample(robot, t, msg["q"], z=msg.get("z"), u=msg.get("u"),
                              nu=msg.get("nu"), margins=msg.get("margins"),
                              saturated=bool(msg.get("saturated")), log_time=time.time_ns())
        self.sent += 3

    def on_netstats(self, msg: dict[str, Any]) -> None:
        """The emulator's statistics."""
        self.fleet.log_netstats(self.t, msg, log_time=time.time_ns())
        self.sent += 1

    def tick(self) -> None:
        """Links and formation target, on their own wall-clock rates."""
        now = time.time()
        if now >= self.next_edges and self.fleet.positions:
            down = [(i, j) for i, j in self.fleet.links
                    if any(a == i and b == j and s <= self.t < e
                           for a, b, s, e in self.outages)]
            self.fleet.log_edges(self.t, down, log_time=time.time_ns())
            self.next_edges = now + 0.2
            self.sent += 1
        if now >= self.next_target and self.fleet.target is not None:
            self.fleet.log_target(self.t, log_time=time.time_ns())
            self.next_target = now + 1.0
            self.sent += 1

    def close(self) -> None:
        """Stop the server."""
        self.server.stop()
