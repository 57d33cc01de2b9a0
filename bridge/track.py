"""``--command track``: follow the robot's position with a car-like or skid-steer vehicle
(pure math: no I/O).

A type (1,2) robot moves sideways (``left = l_r nu1 sin(beta1 + beta2)``, Eq. (2)); a Rover
in GUIDED never does. Sent the robot's body velocity, such a vehicle drifts off the robot's
path by what it cannot follow (on the emulator 3.5 m RMS in 20 s of Case 1), and fed back,
the drift enters the law, which then does not converge (issue 17, defect 9). Tracking the
robot's **position** instead keeps the vehicle's path on the robot's whatever the robot's
heading does:

1. the **look-ahead point** ``P``: the robot's position ``lookahead_s`` (wall) ahead on its
   predicted path, from its newest state along its velocity under the plant (2) with its
   newest wheel inputs ``nu``, from the state's own time to now plus the look-ahead; a
   moving robot puts ``P`` ahead of where the vehicle should be, a standing one on itself;
2. **pure pursuit** (Coulter 1992, "Implementation of the pure pursuit path tracking
   algorithm", CMU-RI-TR-92-01) on ``P``, in the vehicle's body frame (vehicle metres:
   the offset times ``scale``): with ``L = |P - p|`` and the bearing ``b`` of ``P``, the arc
   through ``P`` tangent to the heading has curvature ``kappa = 2 sin(b) / L``; the forward
   speed covers the distance in the look-ahead time, ``v = (L / lookahead_s) max(cos b,
   c_min)`` (so a vehicle on the robot's path at its speed keeps it: a straight or circular
   path is followed with no steady error, a vehicle behind catches up), and the yaw rate is
   ``v kappa``. **Reverse** (``reverse``, a Rover's default): a point behind the vehicle
   is pursued backwards, the same arc (``kappa = 2 dy / L^2`` holds behind as ahead) at a
   negative speed; with a hysteresis of :data:`COS_SWITCH` about abeam, so the gear does not
   chatter. A robot near its rendezvous moves back and forth (law (22) under ``omega = rho
   sin t``: Remark 8); forward only, a car must loop round at its smallest radius for every
   reversal, and the fleet fed its position back does not converge. Forward only
   (``reverse = false``): a point abeam or behind is reached by turning round at the
   tightest curvature, at ``c_min`` of the speed, as a car must (pure pursuit's own arc
   through a point far behind is a circle of metres);
3. the common clamp of :func:`nhfleet.bridge.frames.clamp` (curvature kept).

The law is the one used for car-like and skid-steer vehicles in ArduPilot's and Autoware's
path followers; it needs only the measured pose (LOCAL_POSITION_NED + ATTITUDE, through the
anchor: :class:`nhfleet.bridge.frames.PoseAnchor`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from nhfleet.agents.plant import plant_rhs
from nhfleet.bridge.frames import BodyVelocity
from numpy.typing import ArrayLike

__all__ = ["TrackLaw", "predict_position", "pursue", "LOOKAHEAD_S", "COS_MIN",
           "COS_SWITCH", "TURN_CURVATURE"]

#: Wall seconds of look-ahead: longer than the vehicle's speed lag (~0.5 s on SITL), short
#: enough to follow the robot's turns.
LOOKAHEAD_S = 1.0
#: The least share of ``L / lookahead_s`` driven when the point is abeam or behind.
COS_MIN = 0.3
#: Reverse: the point must be this far (cosine of its bearing) ahead of or behind abeam for
#: the vehicle to change gear (hysteresis: a point near abeam keeps the gear it has).
COS_SWITCH = 0.2
#: The curvature of turning round towards a point abeam or behind, 1/m (a car-like
#: vehicle's tightest is about this: a smallest turn radius of 1 m).
TURN_CURVATURE = 1.0


def predict_position(q: ArrayLike, nu: ArrayLike, l_r: float, horizon: float
                     ) -> tuple[float, float]:
    """The robot's ``(x, y)`` ``horizon`` simulated seconds after the state ``q``: along
    its velocity under the plant (2) with the wheel inputs ``nu`` (``horizon`` <= 0: ``q``'s
    own position).

    A straight line, not the plant integrated under constant ``nu``: the steering rates
    ``nu2, nu3`` of a law near the singular sets turn the wheels round within a fraction of
    a second, so a second of constant ``nu`` predicts nothing the robot will do; its
    velocity now is what the next second starts with.
    """
    x = np.asarray(q, dtype=float).reshape(5)
    u = np.asarray(nu, dtype=float).reshape(3)
    if not (horizon > 0 and np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return float(x[0]), float(x[1])
    dq = plant_rhs(x, u, l_r)
    px, py = x[0] + horizon * dq[0], x[1] + horizon * dq[1]
    if not (math.isfinite(px) and math.isfinite(py)):
        return float(x[0]), float(x[1])
    return float(px), float(py)


def pursue(dx_forward: float, dy_left: float, lookahead_s: float = LOOKAHEAD_S,
           cos_min: float = COS_MIN, turn_curvature: float = TURN_CURVATURE,
           reverse: bool = False, gear: int = 1) -> BodyVelocity:
    """Pure pursuit on a point ``(dx_forward, dy_left)`` of the vehicle's body frame
    (vehicle metres): forward speed and yaw rate (CCW +), unclamped.

    ``reverse``: a point behind (its bearing's cosine below ``-COS_SWITCH``, or within
    ``COS_SWITCH`` of abeam while in reverse, ``gear = -1``) is pursued backwards: the
    forward solution for the point mirrored ahead, ``(-dx, dy)``, with speed and yaw rate
    negated (the same arc, driven backwards). The gear to keep is the sign of the speed.

    Ahead (``cos b > 0``): the arc through the point, ``kappa = 2 sin(b) / L``, but never
    less sharp than turning towards it at ``turn_curvature`` for a point abeam. Abeam or
    behind: pure pursuit's arc through the point grows with ``L`` (a point far behind gives
    a circle of metres that never reaches it), so the vehicle turns round towards it at
    ``turn_curvature`` (its tightest) at ``cos_min`` of the speed.
    """
    d = math.hypot(dx_forward, dy_left)
    if not math.isfinite(d) or d < 1e-9:
        return BodyVelocity(0.0, 0.0, 0.0)
    cos_b, sin_b = dx_forward / d, dy_left / d
    if reverse and (cos_b < -COS_SWITCH or (gear < 0 and cos_b < COS_SWITCH)):
        ahead = pursue(-dx_forward, dy_left, lookahead_s, cos_min, turn_curvature)
        return BodyVelocity(-ahead.forward, 0.0, -ahead.yaw_rate)
    v = d / lookahead_s * max(cos_b, cos_min)
    if cos_b > 0.0:
        kappa = 2.0 * sin_b / d
        # blend towards the tightest turn as the point swings abeam (continuous at b = 90)
        kappa_turn = math.copysign(turn_curvature, sin_b) * (1.0 - cos_b)
        kappa = kappa if abs(kappa) >= abs(kappa_turn) else kappa_turn
    else:
        kappa = math.copysign(turn_curvature, sin_b if sin_b != 0.0 else 1.0)
    return BodyVelocity(v, 0.0, v * kappa)


@dataclass(frozen=True)
class TrackLaw:
    """The track command of one bridge.

    Attributes
    ----------
    l_r : float
        The robot's half-width (the plant (2)), m.
    scale : float
        Vehicle metres per simulated metre.
    time_scale : float
        Simulated seconds per wall second.
    lookahead_s : float
        Wall seconds of look-ahead.
    reverse : bool
        Pursue a point behind backwards (:func:`pursue`).
    """

    l_r: float
    scale: float
    time_scale: float
    lookahead_s: float = LOOKAHEAD_S
    reverse: bool = False

    def command(self, q: ArrayLike, nu: ArrayLike, state_age_s: float,
                pose: tuple[float, float, float], gear: int = 1
                ) -> tuple[BodyVelocity, tuple[float, float]]:
        """The body velocity that follows the robot, and the look-ahead point (simulated).

        ``gear``: the sign of the last speed sent (reverse's hysteresis; the caller keeps it).

        Parameters
        ----------
        q, nu : array_like
            The robot's newest state and wheel inputs.
        state_age_s : float
            Wall seconds from the state's own time to now (>= 0 normally).
        pose : (x, y, theta)
            The vehicle's measured pose in the simulation's frame.
        """
        horizon = (max(0.0, state_age_s) + self.lookahead_s) * self.time_scale
        px, py = predict_position(q, nu, self.l_r, horizon)
        x, y, th = pose
        c, s = math.cos(th), math.sin(th)
        ex, ey = px - x, py - y
        fwd = (c * ex + s * ey) * self.scale
        left = (-s * ex + c * ey) * self.scale
        return pursue(fwd, left, self.lookahead_s, reverse=self.reverse, gear=gear), (px, py)
