"""The local change of coordinates and feedback to chained form, Eqs. (3), (34) and (4).

The map sends a robot state ``q = (x, y, theta, beta1, beta2)`` at time ``t`` to
``z = (z1, ..., z5)`` and a wheel input ``nu`` to ``u = (u1, u2, u3)``. With formation
offsets ``(p_x, p_y)`` it is the barred map of Eq. (34): the same formulas applied to
``x - p_x``, ``y - p_y``.

Two corrections to the printed paper (see ``shared/paper/ERRATA.md``):

* ``u3`` is printed wrongly in both (3) and (34). :func:`nu_to_u` uses the expression
  that makes ``dz5/dt`` along the plant (2) equal the fifth line of (4);
* the map is invertible only where ``sin(beta2 - beta1) != 0`` **and**
  ``sin(beta1) sin(beta2) != 0``. :func:`singular_margins` measures the distance to both
  sets and :func:`require_regular` refuses a state too close to either.

Every function broadcasts over leading axes (``q``, ``z`` of shape ``(..., 5)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from nhfleet.agents import libm
from nhfleet.agents.errors import SingularStateError
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Transform",
    "SingularStateError",
    "omega",
    "omega_dot",
    "omega_integral",
    "q_to_z",
    "z_to_q",
    "nu_to_u",
    "u_to_nu",
    "chained_rhs",
    "singular_margins",
    "require_regular",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Transform:
    """Constants of the chained-form transformation (3).

    Attributes
    ----------
    l_r : float
        Half-width of the robot, m (> 0). It does not enter the z-dynamics (4) but fixes
        the map between ``q`` and ``z``.
    rho : float
        Amplitude of the excitation ``omega = rho sin t``, rad/s (> 0).
    gamma1, gamma2 : float
        Positive gains of the transformation (3), s/rad.
    """

    l_r: float = 0.5
    rho: float = 1.0
    gamma1: float = 1.0
    gamma2: float = 1.0

    def __post_init__(self) -> None:
        for name in ("l_r", "rho", "gamma1", "gamma2"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(
                    f"Transform.{name} must be a positive finite number, got {value!r}"
                )


def omega(t: ArrayLike, rho: float) -> Array:
    """Excitation signal ``omega(t) = rho sin t`` of Eq. (3), rad/s."""
    return rho * np.sin(t)


def omega_dot(t: ArrayLike, rho: float) -> Array:
    """Time derivative ``d omega/dt = rho cos t``, rad/s^2."""
    return rho * np.cos(t)


def omega_integral(t: ArrayLike, rho: float) -> Array:
    """``int_0^t omega(s) ds = rho (1 - cos t)``, rad (the shift of ``z1`` in Eq. 3)."""
    return rho * (1.0 - np.cos(t))


def _shifted_position(q: Array, offset: ArrayLike | None) -> tuple[Array, Array]:
    x, y = q[..., 0], q[..., 1]
    if offset is None:
        return x, y
    offset = np.asarray(offset, dtype=float)
    return x - offset[..., 0], y - offset[..., 1]


def q_to_z(
    q: ArrayLike, t: ArrayLike, tf: Transform, offset: ArrayLike | None = None
) -> Array:
    r"""Chained-form coordinates of a robot state, Eq. (3) (Eq. (34) with ``offset``).

    .. math::
        z_1 = \theta - \int_0^t\omega,\quad
        z_2 = \bar x\cos\theta + \bar y\sin\theta,\quad
        z_3 = \bar x\sin\theta - \bar y\cos\theta,

        z_4 = -z_3 - 2 l_r \frac{\sin\beta_1\sin\beta_2}{\sin(\beta_2-\beta_1)}
              + \gamma_1\omega z_2,
        \quad
        z_5 = z_2 - l_r \frac{\sin(\beta_1+\beta_2)}{\sin(\beta_2-\beta_1)} + \gamma_2\omega z_3

    with :math:`\bar x = x - p_x`, :math:`\bar y = y - p_y` (zero offsets give Eq. 3).

    Parameters
    ----------
    q : array_like, shape (..., 5)
        Robot state(s).
    t : float or array_like broadcastable to ``q.shape[:-1]``
        Time, s.
    tf : Transform
        Transformation constants.
    offset : array_like, shape (..., 2), optional
        Formation offsets ``(p_x, p_y)``, m.

    Returns
    -------
    ndarray, shape (..., 5)

    Notes
    -----
    Undefined where ``sin(beta2 - beta1) = 0``: the result is then ``inf`` or ``nan``;
    call :func:`require_regular` first where that must be an error.
    """
    q = np.asarray(q, dtype=float)
    x, y = _shifted_position(q, offset)
    theta, b1, b2 = q[..., 2], q[..., 3], q[..., 4]
    w = omega(t, tf.rho)
    c, s = np.cos(theta), np.sin(theta)
    s21 = np.sin(b2 - b1)
    z = np.empty(q.shape)
    z[..., 0] = theta - omega_integral(t, tf.rho)
    z[..., 1] = x * c + y * s
    z[..., 2] = x * s - y * c
    with np.errstate(divide="ignore", invalid="ignore"):
        A = np.sin(b1) * np.sin(b2) / s21
        z[..., 3] = -z[..., 2] - 2 * tf.l_r * A + tf.gamma1 * w * z[..., 1]
        z[..., 4] = z[..., 1] - tf.l_r * np.sin(b1 + b2) / s21 + tf.gamma2 * w * z[..., 2]
    return z


def z_to_q(
    z: ArrayLike,
    t: ArrayLike,
    tf: Transform,
    offset: ArrayLike | None = None,
    branch: tuple[int, int] = (0, 0),
) -> Array:
    r"""Robot state from chained-form coordinates: the closed-form inverse of Eq. (3).

    With :math:`A = \sin\beta_1\sin\beta_2/\sin(\beta_2-\beta_1)
    = -(z_4 + z_3 - \gamma_1\omega z_2)/(2 l_r)` and
    :math:`B = \sin(\beta_1+\beta_2)/\sin(\beta_2-\beta_1) = (z_2 + \gamma_2\omega z_3 - z_5)/l_r`,
    the cotangents :math:`a = \cot\beta_1`, :math:`b = \cot\beta_2` satisfy
    :math:`a - b = 1/A` and :math:`a + b = B/A` (ERRATA section 2), so

    .. math::
        \cot\beta_1 = \frac{1 + B}{2A},\quad \cot\beta_2 = \frac{B - 1}{2A},\quad
        \theta = z_1 + \int_0^t\omega,\quad
        x = z_2\cos\theta + z_3\sin\theta + p_x,\quad y = z_2\sin\theta - z_3\cos\theta + p_y.

    ``z`` is invariant under ``beta_k -> beta_k + pi``; the angles are returned in
    ``(0, pi) + branch[k] * pi``.

    Raises
    ------
    SingularStateError
        Where ``z4 + z3 - gamma1 omega z2 = 0``, i.e. ``sin(beta1) sin(beta2) = 0``:
        the second singular set, on which the map has no inverse.
    """
    z = np.asarray(z, dtype=float)
    w = omega(t, tf.rho)
    A = -(z[..., 3] + z[..., 2] - tf.gamma1 * w * z[..., 1]) / (2 * tf.l_r)
    B = (z[..., 1] + tf.gamma2 * w * z[..., 2] - z[..., 4]) / tf.l_r
    if np.any(A == 0) or not np.all(np.isfinite(A)):
        raise SingularStateError(
            "z4 + z3 - gamma1*omega*z2 = 0: this z lies on the singular set "
            "sin(beta1)*sin(beta2) = 0, where the transformation (3) has no inverse; "
            "perturb the initial z4 (or give the initial state as q)"
        )
    theta = z[..., 0] + omega_integral(t, tf.rho)
    c, s = np.cos(theta), np.sin(theta)
    q = np.empty(z.shape)
    q[..., 0] = z[..., 1] * c + z[..., 2] * s
    q[..., 1] = z[..., 1] * s - z[..., 2] * c
    if offset is not None:
        offset = np.asarray(offset, dtype=float)
        q[..., 0] += offset[..., 0]
        q[..., 1] += offset[..., 1]
    q[..., 2] = theta
    # arccot(a) in (0, pi) is atan2(1, a); the C library's, the same bits on every CPU
    q[..., 3] = libm.atan2(1.0, (1 + B) / (2 * A)) + branch[0] * np.pi
    q[..., 4] = libm.atan2(1.0, (B - 1) / (2 * A)) + branch[1] * np.pi
    return q


def nu_to_u(
    q: ArrayLike,
    nu: ArrayLike,
    t: ArrayLike,
    tf: Transform,
    offset: ArrayLike | None = None,
) -> Array:
    r"""Chained-form input from the wheel input, Eq. (3) / (34) with the corrected ``u3``.

    .. math::
        u_1 = \nu_1 s_{21},\qquad
        u_2 = -\nu_1 s_{21} z_2 + 2 l_r \nu_3 \frac{\sin^2\beta_1}{s_{21}^2}
              - 2 l_r \nu_2 \frac{\sin^2\beta_2}{s_{21}^2} + l_r \nu_1 \sin(\beta_1+\beta_2),

        u_3 = -\nu_1 s_{21} z_3 + l_r \nu_3 \frac{\sin 2\beta_1}{s_{21}^2}
              - l_r \nu_2 \frac{\sin 2\beta_2}{s_{21}^2} - 2 l_r \nu_1 \sin\beta_1\sin\beta_2

    with :math:`s_{21} = \sin(\beta_2 - \beta_1)`. The printed ``u3`` has ``sin 2beta1``
    on the ``nu2`` term (Eq. 3 only) and the opposite sign on both ``nu1`` terms; this is
    the expression that makes ``dz5/dt`` along (2) equal the fifth line of (4).
    """
    q = np.asarray(q, dtype=float)
    nu = np.asarray(nu, dtype=float)
    z = q_to_z(q, t, tf, offset)
    b1, b2 = q[..., 3], q[..., 4]
    s1, s2 = np.sin(b1), np.sin(b2)
    s21 = np.sin(b2 - b1)
    nu1, nu2, nu3 = nu[..., 0], nu[..., 1], nu[..., 2]
    l_r = tf.l_r
    u = np.empty(np.broadcast_shapes(q.shape[:-1], nu.shape[:-1]) + (3,))
    u[..., 0] = nu1 * s21
    u[..., 1] = (
        -nu1 * s21 * z[..., 1]
        + 2 * l_r * (nu3 * s1**2 - nu2 * s2**2) / s21**2
        + l_r * nu1 * np.sin(b1 + b2)
    )
    u[..., 2] = (
        -nu1 * s21 * z[..., 2]
        + l_r * (nu3 * np.sin(2 * b1) - nu2 * np.sin(2 * b2)) / s21**2
        - 2 * l_r * nu1 * s1 * s2
    )
    return u


def u_to_nu(
    q: ArrayLike,
    u: ArrayLike,
    t: ArrayLike,
    tf: Transform,
    offset: ArrayLike | None = None,
) -> Array:
    r"""Wheel input from the chained-form input: the inverse of :func:`nu_to_u`.

    ``nu1 = u1 / s21``; ``(nu2, nu3)`` solve the 2x2 block of (3), whose determinant is
    :math:`-4 l_r^2 \sin\beta_1\sin\beta_2 / s_{21}^3` (ERRATA section 2):

    .. math::
        \nu_2 = \frac{s_{21}^2 (r_3 \, 2\sin^2\beta_1 - r_2 \sin 2\beta_1)}
                     {4 l_r \sin\beta_1 \sin\beta_2 \, s_{21}},\qquad
        \nu_3 = \frac{s_{21}^2 (r_3 \, 2\sin^2\beta_2 - r_2 \sin 2\beta_2)}
                     {4 l_r \sin\beta_1 \sin\beta_2 \, s_{21}}

    with :math:`r_2 = u_2 + \nu_1 s_{21} z_2 - l_r\nu_1\sin(\beta_1+\beta_2)` and
    :math:`r_3 = u_3 + \nu_1 s_{21} z_3 + 2 l_r \nu_1 \sin\beta_1\sin\beta_2`.

    Values on a singular set are ``inf``/``nan``; check :func:`singular_margins` first.
    """
    q = np.asarray(q, dtype=float)
    u = np.asarray(u, dtype=float)
    z = q_to_z(q, t, tf, offset)
    b1, b2 = q[..., 3], q[..., 4]
    s1, s2 = np.sin(b1), np.sin(b2)
    s21 = np.sin(b2 - b1)
    l_r = tf.l_r
    nu = np.empty(np.broadcast_shapes(q.shape[:-1], u.shape[:-1]) + (3,))
    with np.errstate(divide="ignore", invalid="ignore"):
        nu1 = u[..., 0] / s21
        r2 = u[..., 1] + nu1 * s21 * z[..., 1] - l_r * nu1 * np.sin(b1 + b2)
        r3 = u[..., 2] + nu1 * s21 * z[..., 2] + 2 * l_r * nu1 * s1 * s2
        # M [nu2, nu3]^T = [r2, r3]^T with M = (l_r/s21^2) [[-2 s2^2, 2 s1^2],
        # [-sin 2b2, sin 2b1]]; Cramer's rule, det(M) = -4 l_r^2 s1 s2 / s21^3.
        scale = s21**2 / (4 * l_r * s1 * s2 * s21)
        nu[..., 0] = nu1
        nu[..., 1] = scale * (2 * s1**2 * r3 - np.sin(2 * b1) * r2)
        nu[..., 2] = scale * (2 * s2**2 * r3 - np.sin(2 * b2) * r2)
    return nu


def chained_rhs(z: ArrayLike, u: ArrayLike, t: ArrayLike, tf: Transform) -> Array:
    r"""The transformed system, Eq. (4) (and (35) for the barred coordinates).

    .. math::
        \dot z_1 = u_1 - \omega,\qquad
        \dot z_2 = -\gamma_1 z_2\omega^2 + \omega z_4 + (u_1-\omega)(z_4 - \gamma_1\omega z_2),

        \dot z_3 = -\gamma_2 z_3\omega^2 + \omega z_5 + (u_1-\omega)(z_5 - \gamma_2\omega z_3),

        \dot z_4 = u_2 + \gamma_1\dot\omega z_2 + \gamma_1\omega u_1 z_4
                   - \gamma_1^2\omega^2 u_1 z_2,

        \dot z_5 = u_3 + \gamma_2\dot\omega z_3 + \gamma_2\omega u_1 z_5
                   - \gamma_2^2\omega^2 u_1 z_3
    """
    z = np.asarray(z, dtype=float)
    u = np.asarray(u, dtype=float)
    w, wd = omega(t, tf.rho), omega_dot(t, tf.rho)
    g1, g2 = tf.gamma1, tf.gamma2
    z2, z3, z4, z5 = z[..., 1], z[..., 2], z[..., 3], z[..., 4]
    u1 = u[..., 0]
    dz = np.empty(np.broadcast_shapes(z.shape, u.shape[:-1] + (5,)))
    dz[..., 0] = u1 - w
    dz[..., 1] = -g1 * z2 * w**2 + w * z4 + (u1 - w) * (z4 - g1 * w * z2)
    dz[..., 2] = -g2 * z3 * w**2 + w * z5 + (u1 - w) * (z5 - g2 * w * z3)
    dz[..., 3] = u[..., 1] + g1 * wd * z2 + g1 * w * u1 * z4 - g1**2 * w**2 * u1 * z2
    dz[..., 4] = u[..., 2] + g2 * wd * z3 + g2 * w * u1 * z5 - g2**2 * w**2 * u1 * z3
    return dz


def singular_margins(q: ArrayLike) -> tuple[Array, Array]:
    """Distances to the two singular sets of the transformation (3).

    Returns
    -------
    margin_diff : ndarray
        ``|sin(beta2 - beta1)|``: zero on the set Remark 1 excludes (``u1``, ``z4``,
        ``z5`` undefined, ``nu1 = u1 / sin(beta2 - beta1)`` unbounded).
    margin_prod : ndarray
        ``|sin(beta1) sin(beta2)|``: zero on the set Remark 1 does not name, where the
        ``(nu2, nu3) -> (u2, u3)`` block is singular (ERRATA section 2).
    """
    q = np.asarray(q, dtype=float)
    b1, b2 = q[..., 3], q[..., 4]
    return np.abs(np.sin(b2 - b1)), np.abs(np.sin(b1) * np.sin(b2))


def require_regular(q: ArrayLike, min_margin: float = 1e-9, what: str = "state") -> None:
    """Raise :class:`SingularStateError` if any state is within ``min_margin`` of a singular set.

    Parameters
    ----------
    q : array_like, shape (..., 5) or (N, 5)
        State(s) to check; for an ``(N, 5)`` array robots are reported as 1..N.
    min_margin : float
        Smallest accepted value of either margin of :func:`singular_margins`.
    what : str
        How the message names the checked quantity (e.g. ``"initial state"``).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    m_diff, m_prod = singular_margins(q)
    for name, margin, fix in (
        ("|sin(beta2 - beta1)|", m_diff, "the steering angles beta1, beta2 must differ mod pi"),
        ("|sin(beta1) sin(beta2)|", m_prod, "neither steering angle may be a multiple of pi"),
    ):
        bad = np.flatnonzero(~(margin.reshape(-1) > min_margin))
        if bad.size:
            robot = int(bad[0]) + 1
            raise SingularStateError(
                f"{what} of robot {robot} is on or too near a singular set of the "
                f"transformation (3): {name} = {margin.reshape(-1)[bad[0]]:.3g} <= {min_margin:g}; "
                f"{fix}"
            )
