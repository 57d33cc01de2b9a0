"""Frames, signs and limits between a simulated robot and a MAVLink vehicle (pure math).

The simulation's world frame is ENU-like: ``x`` east, ``y`` north, ``theta`` counter-
clockwise from ``x`` (east). MAVLink's local frame is NED: ``x`` north, ``y`` east, ``z``
down, yaw clockwise from north; its body frame is FRD (forward, right, down). So

* ``yaw_ned = pi/2 - theta`` and every yaw rate flips sign (``r_ned = -theta_dot``);
* a body velocity ``(forward, left)`` of the simulation is ``(vx, vy) = (forward, -left)``
  in FRD;
* a position ``(east, north)`` of the simulation is ``(north, east)`` in NED.

The command of robot ``i`` is its velocity under the plant (2) with the wheel inputs ``nu``
of its newest state, expressed in its own body frame (axis ``theta``): with
``s_k = sin(beta_k)``, ``forward = -2 l_r nu1 s1 s2``, ``left = l_r nu1 sin(beta1 + beta2)``,
``theta_dot = nu1 sin(beta2 - beta1)`` (computed here from :func:`nhfleet.agents.plant.plant_rhs`
itself, so the bridge drives the model the agents integrate). It is then scaled (vehicle
metres per simulated metre, and the realtime clock's simulated seconds per wall second)
and clamped.

Clamping keeps the path's curvature: speed and yaw rate are divided by one common factor,
so the vehicle drives the commanded turn radius, slower. The paper's wheel rates reach
hundreds of rad/s near the singular sets (Case 2: ``nu1`` peaks at 1,051 and 1,278 rad/s),
so clamping is normal operation and :class:`ClampStats` measures it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from nhfleet.agents.plant import plant_rhs
from numpy.typing import ArrayLike

__all__ = [
    "BodyVelocity",
    "body_velocity",
    "scaled",
    "Clamped",
    "clamp",
    "ClampStats",
    "flu_to_frd",
    "frd_to_ned",
    "yaw_ned_of_theta",
    "theta_of_yaw_ned",
    "wrap_pi",
    "heading_hold",
    "position_hold",
    "PoseAnchor",
    "lead",
]


@dataclass(frozen=True)
class BodyVelocity:
    """A planar body velocity: ``forward`` and ``left`` (m/s), ``yaw_rate`` (rad/s, CCW+)."""

    forward: float
    left: float
    yaw_rate: float

    @property
    def speed(self) -> float:
        """``|(forward, left)|``, m/s."""
        return math.hypot(self.forward, self.left)


def wrap_pi(a: float) -> float:
    """``a`` wrapped into ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def body_velocity(q: ArrayLike, nu: ArrayLike, l_r: float) -> BodyVelocity:
    """The robot's velocity under the plant (2), in its body frame.

    Parameters
    ----------
    q : array_like, shape (5,)
        Plant state ``(x, y, theta, beta1, beta2)``.
    nu : array_like, shape (3,)
        Wheel inputs ``(nu1, nu2, nu3)``, rad/s.
    l_r : float
        Half-width of the robot, m.

    Returns
    -------
    BodyVelocity
        ``(xdot, ydot)`` rotated by ``-theta`` (forward along the body axis ``theta``,
        left 90 degrees counter-clockwise of it) and ``theta_dot``, per simulated second.
    """
    q = np.asarray(q, dtype=float).reshape(5)
    dq = plant_rhs(q, np.asarray(nu, dtype=float).reshape(3), l_r)
    c, s = math.cos(q[2]), math.sin(q[2])
    return BodyVelocity(forward=float(c * dq[0] + s * dq[1]),
                        left=float(-s * dq[0] + c * dq[1]), yaw_rate=float(dq[2]))


def scaled(v: BodyVelocity, scale: float, time_scale: float = 1.0) -> BodyVelocity:
    """``v`` on the vehicle: lengths times ``scale`` (m per simulated m), time sped up by
    ``time_scale`` (simulated s per wall s, the realtime clock's ``--time-scale``).

    A yaw rate has no length: only the time scale applies, so the turn radius scales with
    ``scale``.
    """
    k = scale * time_scale
    return BodyVelocity(v.forward * k, v.left * k, v.yaw_rate * time_scale)


@dataclass(frozen=True)
class Clamped:
    """What :func:`clamp` sent for a command, and what of it was not followed."""

    sent: BodyVelocity
    factor: float  # 1: not clamped; < 1: speed and yaw rate divided by 1 / factor
    lateral_dropped: float  # |left| that a vehicle without lateral motion cannot follow, m/s

    @property
    def clamped(self) -> bool:
        """True if the limits changed the command."""
        return self.factor < 1.0


def clamp(v: BodyVelocity, max_speed: float, max_yaw_rate: float, lateral: bool
          ) -> Clamped:
    """Apply the vehicle's limits to a body velocity.

    Parameters
    ----------
    v : BodyVelocity
        The scaled command.
    max_speed : float
        Largest ``|(forward, left)|`` sent, m/s (> 0).
    max_yaw_rate : float
        Largest ``|yaw_rate|`` sent, rad/s (> 0).
    lateral : bool
        Whether the vehicle follows a lateral velocity (PX4 holonomic bases); if not (a
        Rover in GUIDED never moves sideways) ``left`` is sent as 0 and reported.

    Returns
    -------
    Clamped
        Speed and yaw rate divided by one common factor (the path's curvature kept); a
        non-finite command is sent as a stop.
    """
    fwd, left, r = v.forward, (v.left if lateral else 0.0), v.yaw_rate
    dropped = 0.0 if lateral else abs(v.left)
    if not all(map(math.isfinite, (fwd, left, r))):
        return Clamped(BodyVelocity(0.0, 0.0, 0.0), 0.0, 0.0 if lateral else dropped)
    speed = math.hypot(fwd, left)
    factor = 1.0
    if speed > max_speed:
        factor = max_speed / speed
    if abs(r) * factor > max_yaw_rate:
        factor = max_yaw_rate / abs(r)
    return Clamped(BodyVelocity(fwd * factor, left * factor, r * factor), factor, dropped)


@dataclass
class ClampStats:
    """Running figures of the limits' effect, per bridge (live status and summary).

    Every setpoint sent is weighed by the wall time it stays in force (``dt``, one stream
    period).
    """

    setpoints: int = 0
    clamped: int = 0
    time_s: float = 0.0
    clamped_s: float = 0.0
    lateral_s: float = 0.0  # time with a lateral command the vehicle does not follow
    lateral_max_m_s: float = 0.0
    lateral_m: float = 0.0  # integral of the unfollowed lateral speed: sideways metres lost
    diff_speed_max_m_s: float = 0.0  # |commanded - sent| of the planar velocity
    diff_yaw_rate_max_rad_s: float = 0.0
    _sq_speed: float = field(default=0.0, repr=False)
    _sq_yaw: float = field(default=0.0, repr=False)

    def add(self, commanded: BodyVelocity, out: Clamped, dt: float) -> None:
        """Count one setpoint sent for ``commanded`` that stays in force ``dt`` s."""
        sent = out.sent
        self.setpoints += 1
        self.time_s += dt
        if out.clamped:
            self.clamped += 1
            self.clamped_s += dt
        if out.lateral_dropped > 1e-6:
            self.lateral_s += dt
            self.lateral_max_m_s = max(self.lateral_max_m_s, out.lateral_dropped)
            self.lateral_m += out.lateral_dropped * dt
        dv = math.hypot(commanded.forward - sent.forward, commanded.left - sent.left)
        dr = abs(commanded.yaw_rate - sent.yaw_rate)
        if math.isfinite(dv) and math.isfinite(dr):
            self.diff_speed_max_m_s = max(self.diff_speed_max_m_s, dv)
            self.diff_yaw_rate_max_rad_s = max(self.diff_yaw_rate_max_rad_s, dr)
            self._sq_speed += dv * dv * dt
            self._sq_yaw += dr * dr * dt

    def to_json(self) -> dict[str, float | int]:
        """The figures, JSON-ready (RMS differences weighed by time)."""
        t = self.time_s
        return {
            "setpoints": self.setpoints, "clamped_setpoints": self.clamped,
            "streamed_s": t, "clamped_s": self.clamped_s,
            "clamped_fraction": self.clamped_s / t if t > 0 else 0.0,
            "lateral_unfollowed_s": self.lateral_s,
            "lateral_unfollowed_max_m_s": self.lateral_max_m_s,
            "lateral_unfollowed_m": self.lateral_m,
            "diff_speed_max_m_s": self.diff_speed_max_m_s,
            "diff_speed_rms_m_s": math.sqrt(self._sq_speed / t) if t > 0 else 0.0,
            "diff_yaw_rate_max_rad_s": self.diff_yaw_rate_max_rad_s,
            "diff_yaw_rate_rms_rad_s": math.sqrt(self._sq_yaw / t) if t > 0 else 0.0,
        }


def lead(now: BodyVelocity, then: BodyVelocity, dt: float, lead_s: float) -> BodyVelocity:
    """A first-order lead: ``v + lead_s dv/dt``, the slope taken over ``dt`` s.

    A vehicle whose velocity follows its setpoint with a first-order lag of time constant
    ``tau`` (the PX4-like emulator: 0.3 s, its yaw rate 0.2 s) follows ``v`` itself when sent
    ``v + tau dv/dt``: the lag of its heading behind the law's, which leaves the heading
    state ``z1`` a residual of about ``rho x lag`` (docs/bridge.md), shrinks. ``dt`` <= 0 or
    ``lead_s`` = 0: ``now`` unchanged.
    """
    if not (dt > 0 and lead_s > 0):
        return now
    k = lead_s / dt
    out = BodyVelocity(now.forward + k * (now.forward - then.forward),
                       now.left + k * (now.left - then.left),
                       now.yaw_rate + k * (now.yaw_rate - then.yaw_rate))
    return out if all(map(math.isfinite, (out.forward, out.left, out.yaw_rate))) else now


def heading_hold(v: BodyVelocity, theta_robot: float, theta_vehicle: float, gain: float
                 ) -> BodyVelocity:
    """``v`` with its yaw rate corrected by ``gain (theta_robot - theta_vehicle)``, the
    error wrapped to ``(-pi, pi]``: the heading loop that a base whose autopilot follows a
    yaw *rate* leaves open. Its own yaw-rate loop lags (the PX4-like base: 0.2 s), so the
    rates sent alone leave a heading error that feedback of the pose then carries into
    z1; held with a gain, the vehicle's heading keeps to its robot's. ``gain`` in 1/s
    (wall), ``theta`` in the simulation's frame (counter-clockwise); 0: ``v`` unchanged.
    """
    if gain <= 0.0:
        return v
    return BodyVelocity(v.forward, v.left,
                        v.yaw_rate + gain * wrap_pi(theta_robot - theta_vehicle))


def position_hold(v: BodyVelocity, robot_xy: tuple[float, float],
                  vehicle: tuple[float, float, float], gain: float, scale: float
                  ) -> BodyVelocity:
    """``v`` plus ``gain`` times the vehicle's position error against its robot: the
    position loop that a base whose autopilot follows a *velocity* leaves open.

    Streamed alone, a velocity is integrated by the vehicle with its own errors (its lag,
    its clamped moments), and nothing brings the vehicle back: the error stays until the
    agent's feedback draws the *robot* to the vehicle, which disturbs the fleet's
    consensus (PX4-like bases, Case 1: z3's spread 2.2-2.4x the unbridged run's). Held
    with a gain, the vehicle closes on its robot by itself (error decaying as
    ``exp(-gain t)``), and the feedback has little left to correct.

    Parameters
    ----------
    v : BodyVelocity
        The command, vehicle m/s in the body frame it is sent in.
    robot_xy : (x, y)
        The robot's simulated position, simulated m.
    vehicle : (x, y, theta)
        The vehicle's measured pose in the simulation's frame (:class:`PoseAnchor`): the
        correction is expressed in its body frame, as the setpoint is turned by its yaw.
    gain : float
        1/s (wall); 0: ``v`` unchanged.
    scale : float
        Vehicle metres per simulated metre.
    """
    if gain <= 0.0:
        return v
    k = gain * scale
    ex, ey = k * (robot_xy[0] - vehicle[0]), k * (robot_xy[1] - vehicle[1])
    c, s = math.cos(vehicle[2]), math.sin(vehicle[2])
    return BodyVelocity(v.forward + c * ex + s * ey, v.left - s * ex + c * ey, v.yaw_rate)


def flu_to_frd(v: BodyVelocity) -> tuple[float, float, float]:
    """``(vx, vy, yaw_rate)`` of MAVLink's body FRD frame: ``vy = -left``, yaw rate flipped."""
    return v.forward, -v.left, -v.yaw_rate


def frd_to_ned(vx: float, vy: float, yaw_ned: float) -> tuple[float, float]:
    """A body FRD velocity rotated into local NED by the vehicle's yaw: ``(v_north, v_east)``."""
    c, s = math.cos(yaw_ned), math.sin(yaw_ned)
    return c * vx - s * vy, s * vx + c * vy


def yaw_ned_of_theta(theta: float) -> float:
    """``pi/2 - theta``, wrapped: heading clockwise from north of a CCW-from-east angle."""
    return wrap_pi(math.pi / 2.0 - theta)


def theta_of_yaw_ned(yaw: float) -> float:
    """``pi/2 - yaw`` (the inverse of :func:`yaw_ned_of_theta`), wrapped."""
    return wrap_pi(math.pi / 2.0 - yaw)


@dataclass(frozen=True)
class PoseAnchor:
    """The rigid map from a vehicle's local NED to the simulation's frame, fixed once.

    A vehicle's local origin and heading are wherever it booted; the robot's simulated
    pose at the moment the bridge starts driving is ``(x0, y0, theta0)``. The anchor
    pairs that pose with the vehicle's pose then (``north0, east0, yaw0``), so a measured
    pose maps to the simulation as ``p = p0 + R(delta) (p_vehicle_enu - p0_vehicle_enu) /
    scale`` and ``theta = theta_vehicle + delta``, with ``theta_vehicle = pi/2 - yaw`` and
    ``delta = theta0 - theta_vehicle0``.
    """

    x0: float
    y0: float
    theta0: float
    north0: float
    east0: float
    yaw0: float
    scale: float = 1.0

    @property
    def delta(self) -> float:
        """Rotation from the vehicle's ENU heading to the simulation's, rad."""
        return self.theta0 - theta_of_yaw_ned(self.yaw0)

    def to_sim(self, north: float, east: float, yaw: float, theta_near: float | None = None
               ) -> tuple[float, float, float]:
        """The simulated pose ``(x, y, theta)`` of a measured vehicle pose.

        ``theta`` is continuous: taken within ``pi`` of ``theta_near`` (default
        ``theta0``), never wrapped, as the chained form (3) needs.
        """
        d = self.delta
        de, dn = (east - self.east0) / self.scale, (north - self.north0) / self.scale
        c, s = math.cos(d), math.sin(d)
        x = self.x0 + c * de - s * dn
        y = self.y0 + s * de + c * dn
        theta = theta_of_yaw_ned(yaw) + d
        ref = self.theta0 if theta_near is None else theta_near
        return x, y, ref + wrap_pi(theta - ref)
