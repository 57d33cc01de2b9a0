"""The measured pose of a bridged vehicle in place of the simulated one (``--feedback``).

:class:`PoseFeedback` keeps the newest ``<prefix>/robot/<i>/bridge/pose``;
:class:`VehicleFeedback`, a mixin of :class:`nhfleet.agents.process.Agent` (its state
lives there), subscribes to it and applies it at the start of a period.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import zenoh
from nhfleet.net.wire import Pose, WireError

__all__ = ["PoseFeedback", "VehicleFeedback"]


class PoseFeedback:
    """The newest measured pose of this robot's vehicle (``--feedback``, a MAVLink bridge).

    The subscriber callback only keeps the newest payload (no queue: an older pose is
    worthless once a newer one is in); the agent decodes it at the start of a period
    (:meth:`Agent._apply_feedback`). Kept apart from the mailbox and its deliveries.
    """

    def __init__(self, kind: str = "pose") -> None:
        #: "pose": the measured (x, y, theta); "position": (x, y), theta stays modelled
        self.kind = kind
        self.payload: bytes | None = None
        self.applied = 0
        self.malformed = 0
        self.last_tw = -math.inf
        self.age_max_s = 0.0

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payload = sample.payload.to_bytes()  # one reference swap: no lock needed

    def take(self, robot: int) -> Pose | None:
        """The newest pose not applied yet, or None."""
        payload = self.payload
        if payload is None:
            return None
        msg = Pose.from_wire(payload)
        if isinstance(msg, WireError) or msg.robot != robot:
            self.payload = None
            self.malformed += 1
            return None
        if msg.tw <= self.last_tw or msg.feedback is not True:
            return None  # an old pose, or one its bridge publishes for the record only
        self.last_tw = float(msg.tw)
        return msg


class VehicleFeedback:
    """The agent's side of ``--feedback``: the subscription, the pose applied, its status."""

    # ---------------------------------------------------------------- feedback
    def _feedback_subscription(self) -> contextlib.AbstractContextManager[Any]:
        """The subscriber to ``robot/<i>/bridge/pose`` (``--feedback``), else nothing."""
        if self.feedback is None:
            return contextlib.nullcontext()
        return self.session.declare_subscriber(self.keys.bridge_pose(self.robot),
                                               self.feedback)

    def _apply_feedback(self) -> None:
        """At the start of a period: the measured (x, y, theta) in place of the simulated
        ones (the steering angles stay modelled)."""
        assert self.feedback is not None
        pose = self.feedback.take(self.robot)
        if pose is None:
            return
        x, y, theta = pose.pose
        if self.feedback.kind == "position":  # a car-like vehicle's heading is not the robot's
            theta = float(self.core.state.x[0, 2])
        self.core.set_pose(x, y, theta)
        self.feedback.applied += 1
        self.feedback.age_max_s = max(self.feedback.age_max_s, time.time() - float(pose.tw))

    def _feedback_status(self) -> dict[str, Any]:
        fb = self.feedback
        return {} if fb is None else {"feedback": {
            "kind": fb.kind, "applied": fb.applied, "malformed": fb.malformed,
            "age_max_s": fb.age_max_s}}
