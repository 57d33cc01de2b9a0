"""The chained-form transformation: Eqs. (2), (3), (4), (34), (35) and ERRATA sections 1-2.

The core of the file is an exact symbolic derivation: the printed map (3) (and (34)) is
differentiated along the plant (2) with sympy; every sine and cosine is replaced by a pair
of symbols ``S, C`` and the numerator of ``d/dt z_k - (line k of Eq. 4)`` is reduced
modulo the ideal ``{S^2 + C^2 - 1}`` (those four polynomials in disjoint variables are a
Groebner basis). A zero remainder proves the identity for all states; a non-zero one proves
that it fails. The library is then checked numerically against that derivation, against
finite differences along its own plant, and against ``tests/independent.py``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import sympy as sp
from independent import (
    Params,
    eq2_rhs,
    eq3_u,
    eq3_z,
    eq4_rhs,
    u3_printed_eq3,
    u3_printed_eq34,
)
from nhfleet.agents.chained import (
    SingularStateError,
    Transform,
    chained_rhs,
    nu_to_u,
    omega,
    omega_dot,
    omega_integral,
    q_to_z,
    require_regular,
    singular_margins,
    u_to_nu,
    z_to_q,
)
from nhfleet.agents.plant import plant_rhs

N_RANDOM = 400

# ---------------------------------------------------------------------------------------
# Symbolic derivation
# ---------------------------------------------------------------------------------------

x, y, th, b1, b2, t = sp.symbols("x y theta beta1 beta2 t", real=True)
n1, n2, n3 = sp.symbols("nu1 nu2 nu3", real=True)
lr, g1, g2, rho = sp.symbols("l_r gamma1 gamma2 rho", positive=True)
px, py = sp.symbols("p_x p_y", real=True)
_ANGLES = (th, b1, b2, t)
_S = {v: sp.Symbol(f"S_{v.name}") for v in _ANGLES}
_C = {v: sp.Symbol(f"C_{v.name}") for v in _ANGLES}
_PYTHAGORAS = [_S[v] ** 2 + _C[v] ** 2 - 1 for v in _ANGLES]
_GENS = [*_S.values(), *_C.values()]
_ALL = (x, y, th, b1, b2, t, n1, n2, n3, lr, g1, g2, rho, px, py)


def _polynomial_numerator(expr: sp.Expr) -> sp.Expr:
    """Numerator of ``expr`` as a polynomial in ``S_v = sin v``, ``C_v = cos v``."""
    e = sp.expand_trig(expr)
    e = e.subs({sp.sin(v): _S[v] for v in _ANGLES} | {sp.cos(v): _C[v] for v in _ANGLES})
    num, _ = sp.fraction(sp.together(e))
    return sp.expand(num)


def _trig_remainder(expr: sp.Expr) -> sp.Expr:
    """Remainder of the numerator of ``expr`` modulo ``sin^2 + cos^2 = 1``: zero iff ``expr == 0``
    identically (where its denominator, a power of ``sin(beta2 - beta1)``, is non-zero)."""
    _, rem = sp.reduced(_polynomial_numerator(expr), _PYTHAGORAS, *_GENS, order="lex")
    return rem


@dataclass(frozen=True)
class Symbolic:
    """The printed map, its derivative along (2), and the right-hand sides of (4)."""

    z: list[sp.Expr]
    dz: list[sp.Expr]  # d/dt z along (2)
    u1: sp.Expr
    u2: sp.Expr
    u3_corrected: sp.Expr
    u3_printed: sp.Expr
    rhs4: Callable[[sp.Expr], list[sp.Expr]]  # u3 -> lines 1..5 of (4)/(35)


@functools.cache
def symbolic(formation: bool) -> Symbolic:
    """Eq. (3) (``formation=False``) or Eq. (34) with offsets ``p_x, p_y``, typed as printed."""
    w = rho * sp.sin(t)
    s21 = sp.sin(b2 - b1)
    if formation:  # Eq. (34)
        zb2 = (x - px) * sp.cos(th) + (y - py) * sp.sin(th)
        zb3 = (x - px) * sp.sin(th) - (y - py) * sp.cos(th)
        z = [
            th - sp.integrate(w, (t, 0, t)),
            zb2,
            zb3,
            -zb3 - 2 * lr * sp.sin(b1) * sp.sin(b2) / s21 + g1 * w * zb2,
            zb2 - lr * sp.sin(b1 + b2) / s21 + g2 * w * zb3,
        ]
    else:  # Eq. (3)
        z = [
            th - sp.integrate(w, (t, 0, t)),
            x * sp.cos(th) + y * sp.sin(th),
            x * sp.sin(th) - y * sp.cos(th),
            -x * sp.sin(th) + y * sp.cos(th) - 2 * lr * sp.sin(b1) * sp.sin(b2) / s21
            + g1 * w * (x * sp.cos(th) + y * sp.sin(th)),
            x * sp.cos(th) + y * sp.sin(th) - lr * sp.sin(b1 + b2) / s21
            + g2 * w * (x * sp.sin(th) - y * sp.cos(th)),
        ]
    # Eq. (2)
    qdot = {
        x: -lr * n1 * (sp.sin(b1) * sp.sin(th + b2) + sp.sin(b2) * sp.sin(th + b1)),
        y: lr * n1 * (sp.sin(b1) * sp.cos(th + b2) + sp.sin(b2) * sp.cos(th + b1)),
        th: n1 * s21,
        b1: n2,
        b2: n3,
    }
    dz = [sum(sp.diff(zk, v) * vd for v, vd in qdot.items()) + sp.diff(zk, t) for zk in z]
    z2, z3, z4, z5 = z[1], z[2], z[3], z[4]
    u1 = n1 * s21
    u2 = (-n1 * s21 * z2 + 2 * lr * n3 * sp.sin(b1) ** 2 / s21**2
          - 2 * lr * n2 * sp.sin(b2) ** 2 / s21**2 + lr * n1 * sp.sin(b1 + b2))
    # ERRATA section 1
    u3c = (-n1 * s21 * z3 + lr * n3 * sp.sin(2 * b1) / s21**2
           - lr * n2 * sp.sin(2 * b2) / s21**2 - 2 * lr * n1 * sp.sin(b1) * sp.sin(b2))
    if formation:  # as printed in (34)
        u3p = (n1 * s21 * z3 + lr * n3 * sp.sin(2 * b1) / s21**2
               - lr * n2 * sp.sin(2 * b2) / s21**2 + 2 * lr * n1 * sp.sin(b1) * sp.sin(b2))
    else:  # as printed in (3)
        u3p = (n1 * s21 * (x * sp.sin(th) - y * sp.cos(th))
               + lr * n3 * sp.sin(2 * b1) / s21**2
               - lr * n2 * sp.sin(2 * b1) / s21**2 + 2 * lr * n1 * sp.sin(b1) * sp.sin(b2))
    wd = sp.diff(w, t)

    def rhs4(u3: sp.Expr) -> list[sp.Expr]:
        return [
            u1 - w,
            -g1 * z2 * w**2 + w * z4 + (u1 - w) * (z4 - g1 * w * z2),
            -g2 * z3 * w**2 + w * z5 + (u1 - w) * (z5 - g2 * w * z3),
            u2 + g1 * wd * z2 + g1 * w * u1 * z4 - g1**2 * w**2 * u1 * z2,
            u3 + g2 * wd * z3 + g2 * w * u1 * z5 - g2**2 * w**2 * u1 * z3,
        ]

    return Symbolic(z, dz, u1, u2, u3c, u3p, rhs4)


@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_lines_1_to_4_of_eq4_hold_exactly_with_printed_u1_u2(formation: bool) -> None:
    """d/dt z_k along (2) equals line k of (4) (of (35) for the barred map), k = 1..4,
    with u1, u2 as printed in (3)/(34)."""
    s = symbolic(formation)
    rhs = s.rhs4(s.u3_corrected)
    for k in range(4):
        assert _trig_remainder(s.dz[k] - rhs[k]) == 0, f"line {k + 1} of Eq. (4)"


@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_line_5_of_eq4_holds_exactly_with_corrected_u3(formation: bool) -> None:
    """ERRATA section 1: with the corrected u3, d/dt z5 along (2) is line 5 of (4)/(35)."""
    s = symbolic(formation)
    assert _trig_remainder(s.dz[4] - s.rhs4(s.u3_corrected)[4]) == 0


def _random_symbol_values(rng: np.random.Generator) -> dict[sp.Symbol, float]:
    while True:
        vals = dict(zip(_ALL, rng.uniform(-3, 3, len(_ALL)), strict=True))
        for sym in (lr, g1, g2, rho):
            vals[sym] = abs(vals[sym]) + 0.1
        if abs(np.sin(vals[b2] - vals[b1])) > 0.1:
            return vals


@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_printed_u3_fails_line_5(formation: bool) -> None:
    """The u3 printed in (3) (``sin 2 beta1`` twice, ``+`` on the nu1 terms) and the one
    printed in (34) (``+`` on the nu1 terms) do not make line 5 of (4) hold: the remainder
    is a non-zero polynomial, and the residual is O(1) at random states."""
    s = symbolic(formation)
    residual = s.dz[4] - s.rhs4(s.u3_printed)[4]
    assert _trig_remainder(residual) != 0
    f = sp.lambdify(_ALL, residual, "numpy")
    rng = np.random.default_rng(3)
    values = [abs(float(f(*_random_symbol_values(rng).values()))) for _ in range(40)]
    assert np.median(values) > 1e-2


def test_how_the_printed_u3_differ_from_the_corrected_one() -> None:
    """ERRATA section 1, term by term: (3) and (34) differ only by the nu2 coefficient
    (``sin 2 beta1`` in (3) is a typo for ``sin 2 beta2``); the nu2, nu3 terms of (34) are
    right, and both nu1 terms carry the wrong sign."""
    s3, s34 = symbolic(False), symbolic(True)
    diff = (s3.u3_printed - s34.u3_printed).subs({px: 0, py: 0})
    expected = -lr * n2 * (sp.sin(2 * b1) - sp.sin(2 * b2)) / sp.sin(b2 - b1) ** 2
    assert _trig_remainder(diff - expected) == 0
    assert diff != 0
    corrected, printed = s34.u3_corrected, s34.u3_printed
    assert _trig_remainder(printed.subs({n1: 0}) - corrected.subs({n1: 0})) == 0
    assert _trig_remainder(printed.subs({n2: 0, n3: 0}) + corrected.subs({n2: 0, n3: 0})) == 0
    assert _trig_remainder(corrected.subs({n2: 0, n3: 0})) != 0


def test_feedback_block_determinant_symbolic() -> None:
    """ERRATA section 2: det d(u2, u3)/d(nu2, nu3) = -4 l_r^2 sin b1 sin b2 / sin^3(b2 - b1)."""
    s = symbolic(False)
    J = sp.Matrix([[sp.diff(s.u2, n2), sp.diff(s.u2, n3)],
                   [sp.diff(s.u3_corrected, n2), sp.diff(s.u3_corrected, n3)]])
    expected = -4 * lr**2 * sp.sin(b1) * sp.sin(b2) / sp.sin(b2 - b1) ** 3
    assert _trig_remainder(J.det() - expected) == 0


# ---------------------------------------------------------------------------------------
# Numerical checks of the library
# ---------------------------------------------------------------------------------------

TF = Transform(l_r=0.5, rho=1.0, gamma1=1.0, gamma2=1.0)
TF_ODD = Transform(l_r=0.37, rho=1.3, gamma1=0.7, gamma2=1.9)
PRM = {TF: Params(0.5, 1.0, 1.0, 1.0), TF_ODD: Params(0.37, 1.3, 0.7, 1.9)}


def random_states(
    rng: np.random.Generator, n: int, margin: float = 0.1, principal: bool = False
) -> np.ndarray:
    """``n`` random plant states with both singular margins > ``margin``; betas in (0, pi)
    if ``principal`` else anywhere in (-2 pi, 2 pi)."""
    out = np.empty((0, 5))
    while out.shape[0] < n:
        q = np.column_stack([
            rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n),
            *(rng.uniform(0, np.pi, (2, n)) if principal else rng.uniform(-6.2, 6.2, (2, n))),
        ])
        ok = (np.abs(np.sin(q[:, 4] - q[:, 3])) > margin) & (
            np.abs(np.sin(q[:, 3]) * np.sin(q[:, 4])) > margin)
        out = np.vstack([out, q[ok]])
    return out[:n]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20160114)


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_library_matches_symbolic_derivative(
    tf: Transform, formation: bool, rng: np.random.Generator
) -> None:
    """``chained_rhs(q_to_z(q), nu_to_u(q, nu))`` equals the symbolic d/dt of the printed
    map (3)/(34) along (2), evaluated at random states; and its ``u3`` is the corrected one,
    not either printed one."""
    s = symbolic(formation)
    dz = sp.lambdify(_ALL, s.dz, "numpy")
    u3c = sp.lambdify(_ALL, s.u3_corrected, "numpy")
    u3p = sp.lambdify(_ALL, s.u3_printed, "numpy")
    q = random_states(rng, N_RANDOM)
    nu = rng.uniform(-2, 2, (N_RANDOM, 3))
    tt = rng.uniform(0, 30, N_RANDOM)
    off = rng.uniform(-3, 3, (N_RANDOM, 2)) if formation else np.zeros((N_RANDOM, 2))
    args = (*q.T, tt, *nu.T, tf.l_r, tf.gamma1, tf.gamma2, tf.rho, *off.T)
    expected = np.stack(dz(*args), axis=-1)
    offset = off if formation else None
    u = nu_to_u(q, nu, tt, tf, offset)
    got = chained_rhs(q_to_z(q, tt, tf, offset), u, tt, tf)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(u[:, 2], u3c(*args), rtol=1e-10, atol=1e-10)
    assert np.median(np.abs(u[:, 2] - u3p(*args))) > 1e-2


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_finite_difference_along_library_plant(
    tf: Transform, formation: bool, rng: np.random.Generator
) -> None:
    """Central differences of ``q_to_z`` along the flow of ``plant_rhs`` (Eq. 2) equal
    ``chained_rhs`` (Eq. 4) at ``u = nu_to_u``; the printed u3 of (3) and of (34), typed
    independently in ``tests/independent.py``, put line 5 off by O(1)."""
    q = random_states(rng, N_RANDOM)
    nu = rng.uniform(-2, 2, (N_RANDOM, 3))
    tt = rng.uniform(0, 30, N_RANDOM)
    offset = rng.uniform(-3, 3, (N_RANDOM, 2)) if formation else None
    qd = plant_rhs(q, nu, tf.l_r)
    h = 1e-4
    # Richardson-extrapolated central difference: O(h^4).
    def cd(hh: float) -> np.ndarray:
        return (q_to_z(q + hh * qd, tt + hh, tf, offset)
                - q_to_z(q - hh * qd, tt - hh, tf, offset)) / (2 * hh)
    fd = (4 * cd(h / 2) - cd(h)) / 3
    u = nu_to_u(q, nu, tt, tf, offset)
    model = chained_rhs(q_to_z(q, tt, tf, offset), u, tt, tf)
    scale = 1 + np.abs(model)
    assert np.max(np.abs(fd - model) / scale) < 1e-6
    prm = PRM[tf]
    if formation:
        printed = u3_printed_eq34(q, nu, tt, prm, offset)
    else:
        printed = u3_printed_eq3(q, nu, tt, prm)
    u_bad = u.copy()
    u_bad[:, 2] = printed
    bad = chained_rhs(q_to_z(q, tt, tf, offset), u_bad, tt, tf)
    np.testing.assert_allclose(bad[:, :4], model[:, :4], rtol=1e-12, atol=1e-12)
    assert np.median(np.abs(fd[:, 4] - bad[:, 4])) > 1e-2


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
def test_library_map_matches_independent_formulas(tf: Transform, rng: np.random.Generator) -> None:
    """``plant_rhs`` is Eq. (2), ``q_to_z`` is Eq. (3)/(34), ``nu_to_u`` is (3)/(34) with the
    ERRATA u3, ``chained_rhs`` is Eq. (4): compared with ``tests/independent.py``."""
    prm = PRM[tf]
    q = random_states(rng, N_RANDOM)
    nu = rng.uniform(-2, 2, (N_RANDOM, 3))
    tt = rng.uniform(0, 30, N_RANDOM)
    off = rng.uniform(-3, 3, (N_RANDOM, 2))
    np.testing.assert_allclose(plant_rhs(q, nu, tf.l_r), eq2_rhs(q, nu, tf.l_r), atol=1e-13)
    for offset in (None, off):
        z = q_to_z(q, tt, tf, offset)
        np.testing.assert_allclose(z, eq3_z(q, tt, prm, offset), rtol=1e-13, atol=1e-12)
        u = nu_to_u(q, nu, tt, tf, offset)
        np.testing.assert_allclose(u, eq3_u(q, nu, tt, prm, offset), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(chained_rhs(z, u, tt, tf), eq4_rhs(z, u, tt, prm),
                                   rtol=1e-12, atol=1e-12)


def test_z_invariant_under_beta_plus_pi(rng: np.random.Generator) -> None:
    """Eq. (3) depends on beta1, beta2 only through ratios invariant under beta_k -> beta_k + pi."""
    q = random_states(rng, N_RANDOM)
    z = q_to_z(q, 1.7, TF)
    for shift in ([np.pi, 0], [0, np.pi], [np.pi, -np.pi], [2 * np.pi, 3 * np.pi]):
        qs = q.copy()
        qs[:, 3:] += shift
        np.testing.assert_allclose(q_to_z(qs, 1.7, TF), z, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_round_trip_q_z_q(tf: Transform, formation: bool, rng: np.random.Generator) -> None:
    """q -> z -> q to 1e-12 away from both singular sets (betas in (0, pi), margins > 0.1)."""
    q = random_states(rng, N_RANDOM, margin=0.1, principal=True)
    tt = rng.uniform(0, 30, N_RANDOM)
    offset = rng.uniform(-3, 3, (N_RANDOM, 2)) if formation else None
    back = z_to_q(q_to_z(q, tt, tf, offset), tt, tf, offset)
    np.testing.assert_allclose(back, q, rtol=0, atol=1e-12)


def test_z_to_q_returns_principal_betas_and_branches(rng: np.random.Generator) -> None:
    """z_to_q returns betas in (0, pi) whatever branch q had; ``branch`` adds k pi."""
    q = random_states(rng, N_RANDOM, margin=0.1)
    z = q_to_z(q, 0.4, TF)
    back = z_to_q(z, 0.4, TF)
    assert np.all((back[:, 3:] > 0) & (back[:, 3:] < np.pi))
    np.testing.assert_allclose(np.sin(back[:, 3:] - q[:, 3:]), 0, atol=1e-11)
    np.testing.assert_allclose(back[:, :3], q[:, :3], atol=1e-12)
    np.testing.assert_allclose(q_to_z(back, 0.4, TF), z, rtol=1e-12, atol=1e-11)
    shifted = z_to_q(z, 0.4, TF, branch=(1, -1))
    np.testing.assert_allclose(shifted[:, 3] - back[:, 3], np.pi, atol=1e-13)
    np.testing.assert_allclose(shifted[:, 4] - back[:, 4], -np.pi, atol=1e-13)


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
@pytest.mark.parametrize("formation", [False, True], ids=["eq3", "eq34"])
def test_round_trip_nu_u_nu(tf: Transform, formation: bool, rng: np.random.Generator) -> None:
    """nu -> u -> nu and u -> nu -> u to 1e-12 away from the singular sets (ERRATA section 2)."""
    q = random_states(rng, N_RANDOM, margin=0.1)
    tt = rng.uniform(0, 30, N_RANDOM)
    offset = rng.uniform(-3, 3, (N_RANDOM, 2)) if formation else None
    nu = rng.uniform(-2, 2, (N_RANDOM, 3))
    back = u_to_nu(q, nu_to_u(q, nu, tt, tf, offset), tt, tf, offset)
    np.testing.assert_allclose(back, nu, rtol=0, atol=1e-12)
    u = rng.uniform(-2, 2, (N_RANDOM, 3))
    again = nu_to_u(q, u_to_nu(q, u, tt, tf, offset), tt, tf, offset)
    np.testing.assert_allclose(again, u, rtol=0, atol=1e-12)


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
def test_feedback_block_determinant_numeric(tf: Transform, rng: np.random.Generator) -> None:
    """The (nu2, nu3) -> (u2, u3) block of ``nu_to_u`` (linear in nu) has determinant
    -4 l_r^2 sin b1 sin b2 / sin^3(b2 - b1) (ERRATA section 2)."""
    q = random_states(rng, N_RANDOM, margin=0.05)
    zero = nu_to_u(q, np.zeros(3), 0.9, tf)
    col2 = nu_to_u(q, [0.0, 1.0, 0.0], 0.9, tf) - zero
    col3 = nu_to_u(q, [0.0, 0.0, 1.0], 0.9, tf) - zero
    det = col2[:, 1] * col3[:, 2] - col3[:, 1] * col2[:, 2]
    b1_, b2_ = q[:, 3], q[:, 4]
    expected = -4 * tf.l_r**2 * np.sin(b1_) * np.sin(b2_) / np.sin(b2_ - b1_) ** 3
    np.testing.assert_allclose(det, expected, rtol=1e-9)


def test_u_to_nu_degenerates_on_second_singular_set() -> None:
    """At sin b1 = 0 (beta2 - beta1 regular) u_to_nu has no finite answer for generic u."""
    q = np.array([1.0, 2.0, 0.3, 0.0, 1.2])
    with np.errstate(all="ignore"):
        nu = u_to_nu(q, [0.3, 0.5, -0.2], 0.5, TF)
    assert not np.all(np.isfinite(nu[1:]))


def test_singular_margins_values(rng: np.random.Generator) -> None:
    """Margins are |sin(beta2 - beta1)| and |sin beta1 sin beta2|."""
    q = np.array([[0, 0, 0, np.pi / 6, np.pi / 2], [1, 1, 1, 0.0, 1.0],
                  [0, 0, 0, 1.0, 1.0 + np.pi]])
    d, p = singular_margins(q)
    np.testing.assert_allclose(d, [np.sqrt(3) / 2, np.sin(1.0), 0.0], atol=1e-15)
    np.testing.assert_allclose(p, [0.5, 0.0, np.sin(1.0) ** 2], atol=1e-15)
    qr = random_states(rng, 50, margin=0.0)
    d, p = singular_margins(qr)
    np.testing.assert_allclose(d, np.abs(np.sin(qr[:, 4] - qr[:, 3])))
    np.testing.assert_allclose(p, np.abs(np.sin(qr[:, 3]) * np.sin(qr[:, 4])))


def test_require_regular_names_robot_and_set() -> None:
    """require_regular passes regular fleets and names the robot and the singular set."""
    good = np.array([[0, 0, 0, 0.5, 2.0], [1, 1, 1, 1.0, 2.5], [2, 2, 0, 0.4, 1.4]])
    require_regular(good, min_margin=0.1)
    bad = good.copy()
    bad[1, 4] = bad[1, 3] + np.pi  # sin(beta2 - beta1) = 0
    with pytest.raises(SingularStateError, match=r"robot 2\b.*sin\(beta2 - beta1\)"):
        require_regular(bad)
    bad = good.copy()
    bad[2, 3] = 0.0  # sin beta1 = 0
    with pytest.raises(SingularStateError, match=r"robot 3\b.*sin\(beta1\) sin\(beta2\)"):
        require_regular(bad)
    near = good.copy()
    near[0, 4] = near[0, 3] + 1e-3
    with pytest.raises(SingularStateError, match=r"initial state of robot 1\b"):
        require_regular(near, min_margin=1e-2, what="initial state")
    require_regular(near, min_margin=1e-4)


def test_z_to_q_raises_on_second_singular_set() -> None:
    """z4 + z3 - gamma1 omega z2 = 0 is sin b1 sin b2 = 0 (ERRATA section 2): no inverse."""
    for tt in (0.0, 0.8, 4.0):
        z2, z3 = 1.3, -0.4
        z = np.array([0.2, z2, z3, -z3 + TF.gamma1 * np.sin(tt) * z2, 0.7])
        with pytest.raises(SingularStateError, match="z4 \\+ z3 - gamma1\\*omega\\*z2 = 0"):
            z_to_q(z, tt, TF)
    fleet = np.array([[0.2, 1.0, 0.0, -2.0, 0.0], [0.1, 1.0, 0.5, -0.5, 0.0]])
    with pytest.raises(SingularStateError):
        z_to_q(fleet, 0.0, TF)


def test_omega_and_its_integral() -> None:
    """omega = rho sin t (Eq. 3); omega_dot and omega_integral are its derivative and integral."""
    tt = np.linspace(0, 30, 3001)
    rho_ = 1.3
    np.testing.assert_allclose(omega(tt, rho_), rho_ * np.sin(tt))
    h = 1e-5
    np.testing.assert_allclose(
        omega_dot(tt, rho_), (omega(tt + h, rho_) - omega(tt - h, rho_)) / (2 * h), atol=1e-8)
    # composite Simpson of omega from 0 to each even grid point
    w = omega(tt, rho_)
    dt = tt[1] - tt[0]
    simpson = np.concatenate([[0.0], np.cumsum(dt / 3 * (w[:-2:2] + 4 * w[1:-1:2] + w[2::2]))])
    np.testing.assert_allclose(omega_integral(tt[::2], rho_), simpson, atol=1e-9)
