"""The measured pose of a bridged vehicle in place of the simulated one (``--feedback``).

:class:`PoseFeedback` keeps the newest ``<prefix>/robot/<i>/bridge/pose``;
:class:`VehicleFeedback`, a mixin of :class:`nhfleet.agents.process.Agent` (its state
lives there), subscribes to it and applies it at the start of a period.

How a measurement enters the state (:func:`corrected`): it is compared with where the agent
had the robot **at the measurement's own time** (a short history of the agent's poses), not
now, so that the age of the measurement (the vehicle's report, the bridge, the network, up
to a period of waiting) is no error; the error then moves the robot's pose now, all of it at
once (``tau_s = 0``) or as a first-order filter of time constant ``tau_s`` (wall seconds)
driven by each new measurement. The plant (2) is invariant under translation and, for
``(x, y)``, under the rotation of the heading taken as modelled, so moving the whole recent
path by the error is the pose the robot would have now had it started from the measurement.

Why a time constant (cascade control): under ``--command track`` a car-like vehicle follows
its robot's position with a lag of its own (its speed lag, its turns: a second or so). Put in
place of the robot's position at once, that lag becomes the law's plant, and law (22) on a
plant a second late does not converge (issue 17: Case 1's z2..z5 stay at 1-3). Filtered
with a time constant longer than the vehicle's tracking lag, the law runs on its own
model over the vehicle's lag while the robot's position is drawn to where the vehicle is,
a displaced or stopped vehicle included: the inner loop (the vehicle tracking the robot)
faster than the outer (the robot drawn to the vehicle).
"""

from __future__ import annotations

import bisect
import contextlib
import math
import time
from collections import deque
from typing import Any

import zenoh
from nhfleet.net.wire import Pose, WireError

__all__ = ["PoseFeedback", "VehicleFeedback", "corrected", "HISTORY_PERIODS"]

#: How many period starts the agent remembers its pose at (the oldest measurement that can
#: be compared at its own time: 4 s at 50 Hz; an older one is compared with the oldest).
HISTORY_PERIODS = 200


def corrected(history: deque[tuple[float, float, float, float]], t_m: float,
              measured: tuple[float, float, float], gain: float, with_theta: bool,
              leash: float = math.inf, heading_gain: float | None = None
              ) -> tuple[float, float, float]:
    """The error of a measurement against the pose the agent had at its time, times ``gain``.

    Parameters
    ----------
    history : deque of (t, x, y, theta)
        The agent's pose at its recent period starts, oldest first; the entries after
        ``t_m`` are moved by the returned correction (they are the same path, corrected).
    t_m : float
        The measurement's simulated time.
    measured : (x, y, theta)
        The measured pose.
    gain : float
        The share of the error taken now, in [0, 1].
    with_theta : bool
        Correct the heading too (``pose``), or only ``(x, y)`` (``position``).
    leash : float
        The farthest the robot may be from its vehicle, simulated m: the part of a position
        error beyond it is taken at once, whatever ``gain``.
    heading_gain : float, optional
        The share of the heading error taken now (``with_theta``), in [0, 1]; None:
        ``gain``.

    Returns
    -------
    (dx, dy, dtheta)
        What to add to the pose now.
    """
    if not history:
        return 0.0, 0.0, 0.0
    ts = [h[0] for h in history]
    if t_m <= ts[0]:
        ref = history[0][1:]
    elif t_m >= ts[-1]:
        ref = history[-1][1:]
    else:
        j = bisect.bisect_left(ts, t_m)  # the first at or after t_m (ts ascending)
        (ta, *a), (tb, *b) = history[j - 1], history[j]
        w = (t_m - ta) / (tb - ta) if tb > ta else 1.0
        ref = tuple(pa + w * (pb - pa) for pa, pb in zip(a, b, strict=True))
    ex, ey = measured[0] - ref[0], measured[1] - ref[1]
    # the heading within pi of the agent's (the chained form (3) is not periodic in it)
    eth = (measured[2] - ref[2] + math.pi) % (2.0 * math.pi) - math.pi if with_theta else 0.0
    e = math.hypot(ex, ey)
    # beyond the leash at once, within it filtered
    g = gain if e <= leash else gain + (1.0 - gain) * (1.0 - leash / e)
    d = (g * ex, g * ey, (gain if heading_gain is None else heading_gain) * eth)
    for i, (t, x, y, th) in enumerate(history):
        if t > t_m:
            history[i] = (t, x + d[0], y + d[1], th + d[2])
    return d


class PoseFeedback:
    """The newest measured pose of this robot's vehicle (``--feedback``, a MAVLink bridge).

    The subscriber callback only keeps the newest payload (no queue: an older pose is
    worthless once a newer one is in); the agent decodes it at the start of a period
    (:meth:`Agent._apply_feedback`). Kept apart from the mailbox and its deliveries.
    """

    def __init__(self, kind: str = "pose", tau_s: float = 0.0, leash: float = math.inf,
                 heading_tau_s: float | None = None) -> None:
        #: "pose": the measured (x, y, theta); "position": (x, y), theta stays modelled
        self.kind = kind
        #: the correction's time constant, wall s (0: the whole error at once)
        self.tau_s = tau_s
        #: the farthest the robot may be from its vehicle, simulated m (inf: no leash)
        self.leash = leash
        #: "pose": the heading's own time constant, wall s (None: ``tau_s``)
        self.heading_tau_s = heading_tau_s
        #: the agent's pose at its recent period starts: (t, x, y, theta)
        self.history: deque[tuple[float, float, float, float]] = deque(maxlen=HISTORY_PERIODS)
        #: the largest position error met (simulated m), the last one
        self.error_max_m = 0.0
        self.error_last_m = 0.0
        self.payload: bytes | None = None
        self.applied = 0
        self.malformed = 0
        self.last_tw = -math.inf
        self.age_max_s = 0.0

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payload = sample.payload.to_bytes()  # one reference swap: no lock needed

    def gain(self, tw: float, tau_s: float | None = None) -> float:
        """The share of the error a measurement at wall time ``tw`` takes: the filter's
        step over the wall time since the previous one applied (of time constant
        ``tau_s``, default :attr:`tau_s`)."""
        tau = self.tau_s if tau_s is None else tau_s
        if tau <= 0.0 or not math.isfinite(self.last_tw):
            return 1.0 if tau <= 0.0 else 0.0
        return 1.0 - math.exp(-max(0.0, tw - self.last_tw) / tau)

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
        """At the start of a period: the newest measured pose corrects the simulated
        ``(x, y)`` (and ``theta`` for ``pose``), compared at its own time and filtered by
        ``tau_s`` (:func:`corrected`); the steering angles stay modelled."""
        fb = self.feedback
        assert fb is not None
        core = self.core
        x, y, theta = (float(v) for v in core.state.x[0, :3])
        pose = fb.take(self.robot)
        if pose is not None:
            t_m = float(pose.t) if pose.t is not None else core.t
            gain = fb.gain(float(pose.tw))
            heading = None if fb.heading_tau_s is None else \
                fb.gain(float(pose.tw), fb.heading_tau_s)
            fb.last_tw = float(pose.tw)
            err = math.hypot(pose.pose[0] - x, pose.pose[1] - y)
            fb.error_last_m, fb.error_max_m = err, max(fb.error_max_m, err)
            # a car-like vehicle's heading is not the robot's: "position" keeps it modelled
            dx, dy, dth = corrected(fb.history, min(t_m, core.t), pose.pose, gain,
                                    with_theta=fb.kind == "pose", leash=fb.leash,
                                    heading_gain=heading)
            x, y, theta = x + dx, y + dy, theta + dth
            core.set_pose(x, y, theta)
            fb.applied += 1
            fb.age_max_s = max(fb.age_max_s, time.time() - float(pose.tw))
        fb.history.append((core.t, x, y, theta))

    def _feedback_status(self) -> dict[str, Any]:
        fb = self.feedback
        return {} if fb is None else {"feedback": {
            "kind": fb.kind, "tau_s": fb.tau_s, "heading_tau_s": fb.heading_tau_s,
            "leash_m": fb.leash if math.isfinite(fb.leash) else None, "applied": fb.applied,
            "malformed": fb.malformed, "age_max_s": fb.age_max_s,
            "error_max_m": fb.error_max_m, "error_last_m": fb.error_last_m}}
