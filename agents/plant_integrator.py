"""Adaptive integration of the plant (2) driven through the inverse feedback of (3).

Why two charts
--------------
Along the closed loop, ``A = sin b1 sin b2 / sin(b2 - b1)`` is a smooth scalar function of
time (``A = -(z4 + z3 - gamma1 omega z2) / (2 l_r)``) and it crosses zero generically. At
the crossing both steering angles pass through a multiple of pi together: the plant goes
through the point ``beta1 = beta2 = 0 (mod pi)``, where ``nu1 = u1 / sin(b2 - b1)`` is
unbounded and the vector field of (2) composed with the feedback has a direction that
depends on the direction of approach (a blow-up). The trajectory itself is smooth: with
``B = sin(b1 + b2) / sin(b2 - b1)``,

.. math::
    \\dot\\theta = u_1,\\quad
    \\dot x = -l_r u_1 (B \\sin\\theta + 2A\\cos\\theta),\\quad
    \\dot y = l_r u_1 (B \\cos\\theta - 2A\\sin\\theta),

    \\dot A = (-u_2 - u_1 z_2 + l_r u_1 B) / (2 l_r),\\quad
    \\dot B = (-u_3 - u_1 z_3 - 2 l_r u_1 A) / l_r

is Eq. (2) with ``nu = F(q)^{-1} u`` written in the steering chart ``(A, B)`` (the first
three lines use ``nu1 sin(b2 - b1) = u1`` and the identities of ERRATA section 2; the last
two are the definitions of ``u2`` and the corrected ``u3`` in (3)). It is smooth where the
``beta`` chart is not. Each robot is integrated in the ``beta`` chart, i.e. literally
``dq/dt = plant_rhs(q, u_to_nu(q, u))``, and switches to the ``(A, B)`` chart only inside
the thin neighbourhood where both ``|sin(b2 - b1)|`` and ``|sin b1 sin b2|`` are below
``delta`` (with hysteresis), returning as soon as it has passed.

A state with ``|sin(b2 - b1)|`` small but ``A`` large is the genuine singular set of
Remark 1 (``z4`` or ``z5`` unbounded); no chart helps there and the integration stops
with :class:`~nhfleet.agents.chained.SingularStateError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from nhfleet.agents import libm
from nhfleet.agents.chained import SingularStateError, Transform, omega, q_to_z, u_to_nu
from nhfleet.agents.plant import plant_rhs
from numpy.typing import NDArray

__all__ = [
    "PlantState",
    "ChartSegment",
    "IntegrationBudgetError",
    "integrate_plant",
    "DEFAULT_DELTA",
    "DEFAULT_MAX_NFEV",
]

Array = NDArray[np.float64]

#: Margin below which a robot leaves the beta chart (both margins), and twice which it returns.
DEFAULT_DELTA = 0.02
#: Right-hand-side evaluations one call of :func:`integrate_plant` may spend by default.
#: A regular control period of a paper case takes 17 on average and at most ~350 (a chart
#: switch); near the singular set DOP853 can shrink its step without end, which froze
#: agents for whole periods under load.
DEFAULT_MAX_NFEV = 5000
#: Beyond this |A| (m-free ratio) a tiny sin(b2 - b1) is the true singular set, not the blow-up.
_A_MAX = 1e6


class IntegrationBudgetError(SingularStateError):
    """The integration spent its evaluation budget (``max_nfev``) before reaching ``t1``.

    A subclass of :class:`~nhfleet.agents.chained.SingularStateError`: a step size that collapses
    is what the neighbourhood of the singular set does to an adaptive integrator, and the
    caller handles both alike (saturated fallback, flagged).
    """

    def __init__(self, message: str, t: float, nfev: int) -> None:
        super().__init__(message)
        self.t = float(t)
        self.nfev = int(nfev)


@dataclass
class PlantState:
    """Fleet state: ``x`` (N, 5) in each robot's chart.

    ``chart[i]`` is False for ``(x, y, theta, beta1, beta2)`` and True for
    ``(x, y, theta, A, B)``; ``k`` (N, 2) holds the multiples of pi the steering angles
    sit near while in the ``(A, B)`` chart.
    """

    x: Array
    chart: NDArray[np.bool_] = field(default=None)  # type: ignore[assignment]
    k: Array = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.x = np.array(self.x, dtype=float).reshape(-1, 5)
        n = self.x.shape[0]
        if self.chart is None:
            self.chart = np.zeros(n, dtype=bool)
        if self.k is None:
            self.k = np.zeros((n, 2))

    @classmethod
    def from_q(cls, q: Array) -> PlantState:
        return cls(np.array(q, dtype=float))

    @classmethod
    def of(cls, x: Array, chart: NDArray[np.bool_], k: Array) -> PlantState:
        """A state of arrays already of their shapes and types, taken as they are (no
        copy, no check): ``x`` float (N, 5), ``chart`` bool (N,), ``k`` float (N, 2). The
        compiled step builds one per period; the checked constructor costs it ~4 us."""
        obj = object.__new__(cls)
        obj.x, obj.chart, obj.k = x, chart, k
        return obj

    def copy(self) -> PlantState:
        return PlantState(self.x.copy(), self.chart.copy(), self.k.copy())

    def q(self, x: Array | None = None) -> Array:
        """Plant states ``q`` (N, 5) of a chart-state array ``x`` (default: this state's)."""
        return chart_to_q(self.x if x is None else x.reshape(-1, 5), self.chart, self.k)

    def z(self, t: float, tf: Transform, offsets: Array | None, x: Array | None = None) -> Array:
        """Chained-form states (N, 5); no division by ``sin(b2 - b1)`` in the AB chart."""
        return chart_to_z(self.x if x is None else x.reshape(-1, 5), self.chart, self.k, t, tf,
                          offsets)


@dataclass(frozen=True)
class ChartSegment:
    """One piece of dense output with the charts that were in force on it."""

    t0: float
    t1: float
    sol: Callable[[float], Array]
    chart: NDArray[np.bool_]
    k: Array

    def state(self, t: float) -> PlantState:
        return PlantState(self.sol(t).reshape(-1, 5), self.chart, self.k)


def _ab_of_beta(b1: Array, b2: Array) -> tuple[Array, Array]:
    s21 = np.sin(b2 - b1)
    return np.sin(b1) * np.sin(b2) / s21, np.sin(b1 + b2) / s21


def chart_to_q(x: Array, chart: NDArray[np.bool_], k: Array) -> Array:
    """Plant states from chart states (AB chart: ``tan b1 = 2A/(1+B)``, ``tan b2 = 2A/(B-1)``)."""
    q = x.copy()
    if np.any(chart):
        A, B = x[chart, 3], x[chart, 4]
        # the C library's atan: the same bits on every CPU (agents/libm.py)
        q[chart, 3] = k[chart, 0] * np.pi + libm.atan(2 * A / (1 + B))
        q[chart, 4] = k[chart, 1] * np.pi + libm.atan(2 * A / (B - 1))
    return q


def chart_to_z(
    x: Array, chart: NDArray[np.bool_], k: Array, t: float, tf: Transform, offsets: Array | None
) -> Array:
    """Chained-form states (3)/(34) from chart states."""
    z = q_to_z(chart_to_q(x, chart, k), t, tf, offsets)
    if np.any(chart):
        w = omega(t, tf.rho)
        A, B = x[chart, 3], x[chart, 4]
        z2, z3 = z[chart, 1], z[chart, 2]
        z[chart, 3] = -z3 - 2 * tf.l_r * A + tf.gamma1 * w * z2
        z[chart, 4] = z2 - tf.l_r * B + tf.gamma2 * w * z3
    return z


def _rhs(
    t: float, x: Array, chart: NDArray[np.bool_], k: Array, U: Array, z: Array, tf: Transform,
    offsets: Array | None,
) -> Array:
    dx = np.empty_like(x)
    reg = ~chart
    if np.any(reg):
        q = x[reg]
        off = None if offsets is None else offsets[reg]
        dx[reg] = plant_rhs(q, u_to_nu(q, U[reg], t, tf, off), tf.l_r)
    if np.any(chart):
        u1, u2, u3 = U[chart, 0], U[chart, 1], U[chart, 2]
        th, A, B = x[chart, 2], x[chart, 3], x[chart, 4]
        l_r = tf.l_r
        dx[chart, 0] = -l_r * u1 * (B * np.sin(th) + 2 * A * np.cos(th))
        dx[chart, 1] = l_r * u1 * (B * np.cos(th) - 2 * A * np.sin(th))
        dx[chart, 2] = u1
        dx[chart, 3] = (-u2 - u1 * z[chart, 1] + l_r * u1 * B) / (2 * l_r)
        dx[chart, 4] = (-u3 - u1 * z[chart, 2] - 2 * l_r * u1 * A) / l_r
    return dx


#: ``u_of(t, state_at_t) -> U (N, 3)``: the chained-form input given the fleet state at ``t``.
InputFn = Callable[[float, PlantState], Array]


def _switch(state: PlantState, delta: float) -> bool:
    """Move robots across charts where their margins say so; return True if any moved."""
    moved = False
    q = state.q()
    m_diff = np.abs(np.sin(q[:, 4] - q[:, 3]))
    m_prod = np.abs(np.sin(q[:, 3]) * np.sin(q[:, 4]))
    for i in range(state.x.shape[0]):
        if not state.chart[i] and max(m_diff[i], m_prod[i]) < delta * (1 + 1e-6):
            A, B = _ab_of_beta(q[i, 3], q[i, 4])
            state.k[i] = np.round(q[i, 3:5] / np.pi)
            state.x[i, 3:5] = (A, B)
            state.chart[i] = True
            moved = True
        elif state.chart[i] and m_diff[i] > 2 * delta * (1 - 1e-6):
            state.x[i, 3:5] = q[i, 3:5]
            state.chart[i] = False
            moved = True
    return moved


def integrate_plant(
    state: PlantState,
    t0: float,
    t1: float,
    u_of: InputFn,
    tf: Transform,
    offsets: Array | None = None,
    *,
    rtol: float = 1e-10,
    atol: float = 1e-11,
    delta: float = DEFAULT_DELTA,
    max_step: float = np.inf,
    on_segment: Callable[[ChartSegment], None] | None = None,
    max_nfev: int | None = None,
    on_step: Callable[[Array, Array], None] | None = None,
) -> tuple[PlantState, int]:
    """Integrate the fleet's plants from ``t0`` to ``t1`` with adaptive step control.

    Parameters
    ----------
    state : PlantState
        State at ``t0`` (not modified).
    u_of : callable
        ``u_of(t, state) -> U`` of shape (N, 3): the law, or a held input.
    on_segment : callable, optional
        Receives each :class:`ChartSegment` (dense output), e.g. to keep a delay history.
    max_nfev : int or None
        Budget of right-hand-side evaluations over the whole call (every chart segment),
        counted inside the right-hand side so that even one runaway ``solve_ivp`` call is
        cut short; ``None`` (default): unbounded. Agents pass :data:`DEFAULT_MAX_NFEV` per
        control period; the reference solver integrates whole delay segments unbounded.
    on_step : callable, optional
        ``on_step(t, q)`` with the times (M,) and plant states (M, N, 5) of the accepted
        steps of each segment, e.g. to track the singular margins inside the period.

    Returns
    -------
    (PlantState, int)
        The state at ``t1`` and the number of right-hand-side evaluations.

    Raises
    ------
    SingularStateError
        If a robot reaches the singular set of Remark 1 (``z4``/``z5`` unbounded).
    IntegrationBudgetError
        If ``max_nfev`` evaluations did not reach ``t1``.
    """
    from scipy.integrate import solve_ivp  # lazily: the compiled agent step needs no scipy

    st = state.copy()
    _switch(st, delta)
    nfev = 0
    t = t0
    n = st.x.shape[0]
    budget = np.inf if max_nfev is None else int(max_nfev)
    # counted in the rhs itself: one solve_ivp call can run away between two events
    spent = [0]
    while t < t1:
        chart, k = st.chart.copy(), st.k.copy()
        probe = PlantState(st.x, chart, k)

        def rhs(tt: float, xx: Array, chart=chart, k=k, probe=probe) -> Array:
            spent[0] += 1
            if spent[0] > budget:
                raise IntegrationBudgetError(
                    f"plant integration spent its budget of {budget} evaluations at "
                    f"t = {tt:.6f} s before reaching {t1:.6f} s (step size collapsed, "
                    "near the singular set)", tt, spent[0] - 1)
            probe.x = xx.reshape(n, 5)
            U = u_of(tt, probe)
            z = probe.z(tt, tf, offsets)
            return _rhs(tt, probe.x, chart, k, U, z, tf, offsets).reshape(-1)

        events = []
        for i in range(n):
            if chart[i]:
                ev = _make_exit_event(i, chart, k, 2 * delta)
            else:
                ev = _make_entry_event(i, delta)
            events.append(ev)
        sol = solve_ivp(rhs, (t, t1), st.x.reshape(-1), method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True, events=events, max_step=max_step)
        nfev += sol.nfev
        if on_step is not None and sol.t.size:
            on_step(sol.t, chart_to_q(sol.y.T.reshape(-1, 5), np.tile(chart, sol.t.size),
                                      np.tile(k, (sol.t.size, 1))).reshape(-1, n, 5))
        if sol.status == -1:
            raise SingularStateError(
                f"plant integration stopped at t = {sol.t[-1]:.6f} s: {sol.message} "
                "(a robot reached the singular set sin(beta2 - beta1) = 0 with z4/z5 unbounded)"
            )
        t_end = float(sol.t[-1])
        if on_segment is not None:
            on_segment(ChartSegment(t, t_end, sol.sol, chart, k))
        st.x = sol.y[:, -1].reshape(n, 5).copy()
        if sol.status == 1:
            _switch(st, delta)
            big = st.chart & (np.abs(st.x[:, 3]) > _A_MAX)
            if np.any(big):
                raise SingularStateError(
                    f"robot {int(np.flatnonzero(big)[0]) + 1} reached the singular set "
                    f"sin(beta2 - beta1) = 0 at t = {t_end:.6f} s with z4 unbounded"
                )
        t = t_end
    return st, nfev


def _make_entry_event(i: int, delta: float) -> Callable[[float, Array], float]:
    def event(t: float, x: Array) -> float:
        b1, b2 = x[5 * i + 3], x[5 * i + 4]
        return max(abs(np.sin(b2 - b1)), abs(np.sin(b1) * np.sin(b2))) - delta

    event.terminal = True  # type: ignore[attr-defined]
    event.direction = -1  # type: ignore[attr-defined]
    return event


def _make_exit_event(
    i: int, chart: NDArray[np.bool_], k: Array, level: float
) -> Callable[[float, Array], float]:
    def event(t: float, x: Array) -> float:
        A, B = x[5 * i + 3], x[5 * i + 4]
        b1 = math.atan(2 * A / (1 + B))
        b2 = math.atan(2 * A / (B - 1))
        return abs(np.sin(b2 - b1)) - level

    event.terminal = True  # type: ignore[attr-defined]
    event.direction = 1  # type: ignore[attr-defined]
    return event
