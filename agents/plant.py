"""Kinematics of a type (1,2) nonholonomic mobile robot, Eq. (2) of the seed paper.

State ``q = (x, y, theta, beta1, beta2)``: position of the centre of mass (m), heading
(rad) and the two steering-wheel angles (rad). Inputs ``nu = (nu1, nu2, nu3)``: the
castor-wheel velocity (rad/s, so that ``l_r nu1`` is m/s) and the two steering rates
(rad/s). ``l_r`` (m) is half the width of the robot.

Every function broadcasts over leading axes: ``q`` of shape ``(..., 5)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["STATE_NAMES", "INPUT_NAMES", "plant_rhs"]

#: Names of the plant state components, in order, with their units.
STATE_NAMES: tuple[str, ...] = ("x [m]", "y [m]", "theta [rad]", "beta1 [rad]", "beta2 [rad]")
#: Names of the plant inputs, in order, with their units.
INPUT_NAMES: tuple[str, ...] = ("nu1 [rad/s]", "nu2 [rad/s]", "nu3 [rad/s]")


def plant_rhs(q: ArrayLike, nu: ArrayLike, l_r: float) -> NDArray[np.float64]:
    r"""Time derivative of the robot state, Eq. (2).

    .. math::
        \dot x = -l_r \nu_1 [\sin\beta_1 \sin(\theta+\beta_2) + \sin\beta_2 \sin(\theta+\beta_1)]

        \dot y = l_r \nu_1 [\sin\beta_1 \cos(\theta+\beta_2) + \sin\beta_2 \cos(\theta+\beta_1)]

        \dot\theta = \nu_1 \sin(\beta_2-\beta_1),\quad \dot\beta_1=\nu_2,\quad \dot\beta_2=\nu_3

    Parameters
    ----------
    q : array_like, shape (..., 5)
        Robot state ``(x, y, theta, beta1, beta2)``.
    nu : array_like, shape (..., 3)
        Inputs ``(nu1, nu2, nu3)``.
    l_r : float
        Half-width of the robot, m (> 0).

    Returns
    -------
    ndarray, shape (..., 5)
        ``dq/dt``.
    """
    q = np.asarray(q, dtype=float)
    nu = np.asarray(nu, dtype=float)
    theta, b1, b2 = q[..., 2], q[..., 3], q[..., 4]
    nu1 = nu[..., 0]
    s1, s2 = np.sin(b1), np.sin(b2)
    dq = np.empty(np.broadcast_shapes(q.shape, nu.shape[:-1] + (5,)))
    dq[..., 0] = -l_r * nu1 * (s1 * np.sin(theta + b2) + s2 * np.sin(theta + b1))
    dq[..., 1] = l_r * nu1 * (s1 * np.cos(theta + b2) + s2 * np.cos(theta + b1))
    dq[..., 2] = nu1 * np.sin(b2 - b1)
    dq[..., 3] = nu[..., 1]
    dq[..., 4] = nu[..., 2]
    return dq
