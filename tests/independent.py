"""Independent formulas and solvers, written from the paper, used only by the tests.

Nothing here imports ``agents``, ``net`` or ``nhfleet``: every formula is re-typed from
the seed paper (equation numbers cited) and ``shared/paper/ERRATA.md``, so that a test
comparing the library against these functions compares two independent implementations.

* :func:`eq2_rhs`: the plant (2).
* :func:`eq3_z`: the map (3), or (34) with formation offsets.
* :func:`eq3_u`: the input map of (3)/(34) with ``u3`` corrected (ERRATA section 1);
  :func:`u3_printed_eq3` and :func:`u3_printed_eq34` are the printed (wrong) ``u3``.
* :func:`eq4_rhs`: the transformed system (4)/(35).
* :func:`law_u`: the laws (17), (22), (27), (31) with the neighbour sum written out.
* :func:`solve_nodelay`: (4) + (17)/(22) without delay: the linear part ``z1, z4, z5``
  (Eqs. 18-19 / 23) in closed form by eigen-decomposition of ``L + P``, and ``z2, z3``
  integrated with scipy's LSODA (Adams/BDF switching) at a tight tolerance.
* :func:`solve_dde_rk4`: (4) + (27)/(31) with a common constant delay: classical RK4 with a
  fixed step that divides the delay, the history kept on the step grid and the half-step
  delayed values taken from the cubic Hermite interpolant of the stored values and
  derivatives; constant history ``z_j(s) = z_j(0)`` for ``s <= 0`` (ERRATA section 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

Array = NDArray[np.float64]

#: The paper's initial values, Section 5 (rows: robots 1..4; columns z_i1..z_i5).
PAPER_Z0: Array = np.array(
    [
        [0.5, 1.0, 0.0, -2.0, 0.0],
        [1.0, 1.0, -2.0, 3.1, 1.0],
        [-0.5, 0.0, 0.0, 4.0, -2.3],
        [-0.8, -3.0, 3.0, 1.0, 3.0],
    ]
)
#: Graph G1 of Case 1, Eq. (36).
A1: Array = np.array(
    [[0.0, 0.0, 1.0, 0.0], [0.5, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]]
)
#: Graph G2 of Case 2, Eq. (37).
A2: Array = np.array(
    [[0.0, 0.7, 0.4, 0.5], [0.7, 0.0, 0.6, 0.0], [0.4, 0.6, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]]
)


@dataclass(frozen=True)
class Params:
    """Constants of the transformation (3); the paper's configs use ``rho = gamma = 1``."""

    l_r: float = 0.5
    rho: float = 1.0
    gamma1: float = 1.0
    gamma2: float = 1.0


def _w(t: ArrayLike, prm: Params) -> Array:
    """``omega = rho sin t`` (Eq. 3)."""
    return prm.rho * np.sin(t)


def eq2_rhs(q: ArrayLike, nu: ArrayLike, l_r: float) -> Array:
    """Eq. (2): ``dq/dt`` of a type (1,2) robot, broadcasting over leading axes."""
    q = np.asarray(q, dtype=float)
    nu = np.asarray(nu, dtype=float)
    x_th, b1, b2 = q[..., 2], q[..., 3], q[..., 4]
    n1 = nu[..., 0]
    xd = -l_r * n1 * (np.sin(b1) * np.sin(x_th + b2) + np.sin(b2) * np.sin(x_th + b1))
    yd = l_r * n1 * (np.sin(b1) * np.cos(x_th + b2) + np.sin(b2) * np.cos(x_th + b1))
    thd = n1 * np.sin(b2 - b1)
    return np.stack(np.broadcast_arrays(xd, yd, thd, nu[..., 1], nu[..., 2]), axis=-1)


def eq3_z(q: ArrayLike, t: ArrayLike, prm: Params, offset: ArrayLike | None = None) -> Array:
    """Eq. (3) (Eq. (34) when ``offset = (p_x, p_y)`` is given), typed as printed."""
    q = np.asarray(q, dtype=float)
    x, y, th, b1, b2 = (q[..., c] for c in range(5))
    if offset is not None:
        off = np.asarray(offset, dtype=float)
        x, y = x - off[..., 0], y - off[..., 1]
    w = _w(t, prm)
    s21 = np.sin(b2 - b1)
    z1 = th - prm.rho * (1.0 - np.cos(t))  # int_0^t rho sin s ds
    z2 = x * np.cos(th) + y * np.sin(th)
    z3 = x * np.sin(th) - y * np.cos(th)
    z4 = (
        -x * np.sin(th) + y * np.cos(th)
        - 2 * prm.l_r * np.sin(b1) * np.sin(b2) / s21
        + prm.gamma1 * w * (x * np.cos(th) + y * np.sin(th))
    )
    z5 = (
        x * np.cos(th) + y * np.sin(th)
        - prm.l_r * np.sin(b1 + b2) / s21
        + prm.gamma2 * w * (x * np.sin(th) - y * np.cos(th))
    )
    return np.stack(np.broadcast_arrays(z1, z2, z3, z4, z5), axis=-1)


def _u12(q: Array, nu: Array, z: Array, l_r: float) -> tuple[Array, Array]:
    b1, b2 = q[..., 3], q[..., 4]
    n1, n2, n3 = nu[..., 0], nu[..., 1], nu[..., 2]
    s21 = np.sin(b2 - b1)
    u1 = n1 * s21
    u2 = (
        -n1 * s21 * z[..., 1]
        + 2 * l_r * n3 * np.sin(b1) ** 2 / s21**2
        - 2 * l_r * n2 * np.sin(b2) ** 2 / s21**2
        + l_r * n1 * np.sin(b1 + b2)
    )
    return u1, u2


def eq3_u(
    q: ArrayLike, nu: ArrayLike, t: ArrayLike, prm: Params, offset: ArrayLike | None = None
) -> Array:
    """``u = F(q) nu`` of Eq. (3)/(34): ``u1``, ``u2`` as printed, ``u3`` as in ERRATA section 1."""
    q = np.asarray(q, dtype=float)
    nu = np.asarray(nu, dtype=float)
    z = eq3_z(q, t, prm, offset)
    b1, b2 = q[..., 3], q[..., 4]
    n1, n2, n3 = nu[..., 0], nu[..., 1], nu[..., 2]
    s21 = np.sin(b2 - b1)
    u1, u2 = _u12(q, nu, z, prm.l_r)
    u3 = (
        -n1 * s21 * z[..., 2]
        + prm.l_r * n3 * np.sin(2 * b1) / s21**2
        - prm.l_r * n2 * np.sin(2 * b2) / s21**2
        - 2 * prm.l_r * n1 * np.sin(b1) * np.sin(b2)
    )
    return np.stack(np.broadcast_arrays(u1, u2, u3), axis=-1)


def u3_printed_eq3(q: ArrayLike, nu: ArrayLike, t: ArrayLike, prm: Params) -> Array:
    """``u_i3`` exactly as printed in Eq. (3) (``sin 2 beta1`` twice, ``+`` on the nu1 terms)."""
    q = np.asarray(q, dtype=float)
    nu = np.asarray(nu, dtype=float)
    x, y, th, b1, b2 = (q[..., c] for c in range(5))
    n1, n2, n3 = nu[..., 0], nu[..., 1], nu[..., 2]
    s21 = np.sin(b2 - b1)
    return (
        n1 * s21 * (x * np.sin(th) - y * np.cos(th))
        + prm.l_r * n3 * np.sin(2 * b1) / s21**2
        - prm.l_r * n2 * np.sin(2 * b1) / s21**2
        + 2 * prm.l_r * n1 * np.sin(b1) * np.sin(b2)
    )


def u3_printed_eq34(
    q: ArrayLike, nu: ArrayLike, t: ArrayLike, prm: Params, offset: ArrayLike
) -> Array:
    """``u-bar_i3`` exactly as printed in Eq. (34)."""
    q = np.asarray(q, dtype=float)
    nu = np.asarray(nu, dtype=float)
    zb = eq3_z(q, t, prm, offset)
    b1, b2 = q[..., 3], q[..., 4]
    n1, n2, n3 = nu[..., 0], nu[..., 1], nu[..., 2]
    s21 = np.sin(b2 - b1)
    return (
        n1 * s21 * zb[..., 2]
        + prm.l_r * n3 * np.sin(2 * b1) / s21**2
        - prm.l_r * n2 * np.sin(2 * b2) / s21**2
        + 2 * prm.l_r * n1 * np.sin(b1) * np.sin(b2)
    )


def eq4_rhs(z: ArrayLike, u: ArrayLike, t: ArrayLike, prm: Params) -> Array:
    """Eq. (4) (and (35)): ``dz/dt`` of the transformed system."""
    z = np.asarray(z, dtype=float)
    u = np.asarray(u, dtype=float)
    w = _w(t, prm)
    wd = prm.rho * np.cos(t)
    g1, g2 = prm.gamma1, prm.gamma2
    z2, z3, z4, z5 = z[..., 1], z[..., 2], z[..., 3], z[..., 4]
    u1, u2, u3 = u[..., 0], u[..., 1], u[..., 2]
    d1 = u1 - w
    d2 = -g1 * z2 * w**2 + w * z4 + (u1 - w) * (z4 - g1 * w * z2)
    d3 = -g2 * z3 * w**2 + w * z5 + (u1 - w) * (z5 - g2 * w * z3)
    d4 = u2 + g1 * wd * z2 + g1 * w * u1 * z4 - g1**2 * w**2 * u1 * z2
    d5 = u3 + g2 * wd * z3 + g2 * w * u1 * z5 - g2**2 * w**2 * u1 * z3
    return np.stack(np.broadcast_arrays(d1, d2, d3, d4, d5), axis=-1)


def law_u(
    t: float,
    Z: Array,
    Zd: Array,
    A: Array,
    p: Array,
    q: Array,
    k: Array,
    prm: Params,
) -> Array:
    """Eqs. (17), (22), (27), (31) for a fleet: ``Z`` (..., N, 5) now, ``Zd`` the neighbours'
    delayed states (``Zd = Z`` without delay), ``A`` (..., N, N), gains (..., N).

    The consensus term is the literal double sum ``sum_j a_ij (z_iq(t) - z_jq(t - tau))``.
    """
    w = _w(t, prm)
    wd = prm.rho * np.cos(t)
    g1, g2 = prm.gamma1, prm.gamma2

    def consensus(c: int) -> Array:
        return np.sum(A * (Z[..., :, None, c] - Zd[..., None, :, c]), axis=-1)

    z1, z2, z3, z4, z5 = (Z[..., c] for c in range(5))
    u1 = -consensus(0) - p * z1 + w
    u2 = -consensus(3) - q * z4 - g1 * wd * z2 - g1 * w * u1 * z4 + g1**2 * w**2 * u1 * z2
    u3 = -consensus(4) - k * z5 - g2 * wd * z3 - g2 * w * u1 * z5 + g2**2 * w**2 * u1 * z3
    return np.stack([u1, u2, u3], axis=-1)


def _closed_loop(
    t: float, Z: Array, Zd: Array, A: Array, p: Array, q: Array, k: Array, prm: Params
) -> Array:
    return eq4_rhs(Z, law_u(t, Z, Zd, A, p, q, k, prm), t, prm)


def solve_nodelay(
    A: ArrayLike,
    p: ArrayLike,
    q: ArrayLike,
    k: ArrayLike,
    z0: ArrayLike,
    grid: ArrayLike,
    prm: Params,
    rtol: float = 1e-12,
    atol: float = 1e-14,
) -> Array:
    """(4) + (17)/(22) without delay on ``grid``; returns ``Z`` of shape (T, N, 5).

    ``Z_q(t) = exp(-(L + P_q) t) Z_q(0)`` for q = 1, 4, 5 (Eqs. 19 / 23) by
    eigen-decomposition; ``z2``, ``z3`` from lines 2-3 of (4) with the law's ``u1`` by
    LSODA.
    """
    A = np.asarray(A, dtype=float)
    z0 = np.asarray(z0, dtype=float)
    grid = np.asarray(grid, dtype=float)
    n = A.shape[0]
    L = np.diag(A.sum(axis=1)) - A
    modes = []
    for c, gain in ((0, p), (3, q), (4, k)):
        lam, V = np.linalg.eig(L + np.diag(np.asarray(gain, dtype=float)))
        if np.linalg.cond(V) > 1e6:
            raise ValueError("L + P is (nearly) defective; eigen-decomposition is unreliable")
        modes.append((c, lam, V, np.linalg.solve(V, z0[:, c].astype(complex))))

    def linear_part(t: float) -> Array:
        out = np.zeros((n, 5))
        for c, lam, V, coef in modes:
            out[:, c] = np.real(V @ (np.exp(-lam * t) * coef))
        return out

    p_, q_, k_ = (np.asarray(g, dtype=float) for g in (p, q, k))

    def rhs(t: float, y: Array) -> Array:
        Z = linear_part(t)
        Z[:, 1], Z[:, 2] = y[:n], y[n:]
        dz = _closed_loop(t, Z, Z, A, p_, q_, k_, prm)
        return np.concatenate([dz[:, 1], dz[:, 2]])

    y0 = np.concatenate([z0[:, 1], z0[:, 2]])
    sol = solve_ivp(rhs, (grid[0], grid[-1]), y0, method="LSODA", t_eval=grid,
                    rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(sol.message)
    Z = np.stack([linear_part(t) for t in grid])
    Z[:, :, 1] = sol.y[:n].T
    Z[:, :, 2] = sol.y[n:].T
    return Z


def solve_dde_rk4(
    A: ArrayLike,
    p: ArrayLike,
    q: ArrayLike,
    k: ArrayLike,
    tau: ArrayLike,
    z0: ArrayLike,
    t_end: float,
    h: float,
    out_dt: float,
    prm: Params,
) -> tuple[Array, Array]:
    """(4) + (27)/(31) with one common delay ``tau`` per case, by fixed-step RK4.

    A batch of ``B`` cases runs at once: ``A`` (B, N, N), gains (B, N), ``tau`` (B,),
    ``z0`` (B, N, 5). ``h`` must divide every ``tau`` and ``out_dt``. Returns the output
    grid ``t`` (T,) and ``Z`` (T, B, N, 5).

    The delayed argument of the stages at ``t_n``, ``t_n + h/2``, ``t_n + h`` is
    ``t_{n-m}``, the midpoint of ``[t_{n-m}, t_{n-m+1}]`` and ``t_{n-m+1}`` (``m = tau/h``):
    node values, or the cubic Hermite midpoint ``(Z_a + Z_b)/2 + h (F_a - F_b)/8`` with
    ``F`` the right-hand side stored at the nodes (at node 0 the solution's
    right-derivative; the history is constant, so a delayed time ``<= 0`` gives ``z0``).
    """
    A = np.asarray(A, dtype=float)
    p_, q_, k_ = (np.asarray(g, dtype=float) for g in (p, q, k))
    tau = np.asarray(tau, dtype=float)
    z0 = np.asarray(z0, dtype=float)
    m = np.rint(tau / h).astype(int)
    if np.any(m < 1) or not np.allclose(m * h, tau, rtol=0, atol=1e-12):
        raise ValueError("the step must divide every delay")
    per_out = round(out_dt / h)
    steps = round(t_end / h)
    if abs(per_out * h - out_dt) > 1e-12 or steps % per_out:
        raise ValueError("the step must divide the output spacing and the end time")
    batch = np.arange(z0.shape[0])
    Z = np.zeros((steps + 1, *z0.shape))
    F = np.zeros_like(Z)
    Z[0] = z0

    def node(j: Array) -> Array:
        return np.where((j <= 0)[:, None, None], z0, Z[np.maximum(j, 0), batch])

    def midpoint(j: Array) -> Array:
        ja = np.maximum(j, 0)
        mid = 0.5 * (Z[ja, batch] + Z[ja + 1, batch]) + h / 8 * (F[ja, batch] - F[ja + 1, batch])
        return np.where((j < 0)[:, None, None], z0, mid)

    def f(t: float, Zs: Array, Zd: Array) -> Array:
        return _closed_loop(t, Zs, Zd, A, p_, q_, k_, prm)

    for n in range(steps):
        t = n * h
        Zn = Z[n]
        j = n - m
        k1 = f(t, Zn, node(j))
        F[n] = k1
        zmid = midpoint(j)
        k2 = f(t + h / 2, Zn + h / 2 * k1, zmid)
        k3 = f(t + h / 2, Zn + h / 2 * k2, zmid)
        k4 = f(t + h, Zn + h * k3, node(j + 1))
        Z[n + 1] = Zn + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    t_out = np.arange(0, steps + 1, per_out) * h
    return t_out, Z[::per_out]
