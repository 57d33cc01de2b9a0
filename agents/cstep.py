"""The compiled per-period step (``nhfleet.agents._cstep``, written in C) and how an agent picks it.

One call of :meth:`CompiledStep.run` does for one robot and one control period
``[t0, t1]`` what :meth:`nhfleet.agents.sampled.SampledAgent.step` does on the scipy path: the
neighbour sum of the hold (``"foh"``: each delivered sample extrapolated with its published
derivative, ``z_j + zdot_j min(t - td_j, horizon)``; ``"zoh"``: ``z_j`` held and the whole
input held at its value at ``t0``), the distributed law (17)/(22)/(27)/(31) on the robot's
chained-form state of Eq. (3) (or the barred Eq. (34) with a formation offset), the inverse
feedback ``u -> nu`` of Eq. (3) with the ERRATA-corrected ``u3``, the plant (2) in the two
charts of :mod:`nhfleet.agents.plant_integrator` (the ``beta`` chart and the steering chart
``(A, B)`` near the blow-up point, with the same entry, hysteresis and genuine-singular-set
rules), and the saturated fallback of :meth:`~nhfleet.agents.sampled.SampledAgent._saturated_step`.

The integrator is Dormand & Prince's 8(5,3) pair (DOP853), the method of the scipy path
and of the reference solver, with the same error norm, step-size control and ``rtol`` /
``atol`` semantics; the chart switches are located as roots of the event functions on its
7th-order continuous extension, computed (3 more evaluations) only in a step where an
event function changes sign. Why DOP853 and not the 5(4) pair: the cost is about the same
at ``rtol = 1e-10`` (measured on Cases 1 and 2: 15 evaluations per 20 ms period for this
DOP853, one step plus the starting step; scipy's RK45 on the same periods, 17, two to
three steps), so the choice rests on the rest: it is the scipy path's own method, so that
comparing the two paths (``tests/test_cstep.py``) tests the implementation rather than two
methods' truncation errors (measured agreement: 1e-10 over 30 s); its continuous extension
is of order 7 where the 5(4) pair's is of order 4, so the state at a located chart switch
is as accurate as the steps themselves; and with one step per period there are fewer
error-control decisions near the singular sets.

Selection: :func:`select_step` reads ``NHFLEET_STEP`` (``c``, ``python`` or unset/``auto``:
the compiled step where ``nhfleet.agents._cstep`` imports, else the scipy path). This module
imports neither scipy nor the scipy path.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from nhfleet.agents.chained import SingularStateError, Transform
from nhfleet.agents.plant_integrator import (
    DEFAULT_DELTA,
    DEFAULT_MAX_NFEV,
    IntegrationBudgetError,
    PlantState,
)
from numpy.typing import ArrayLike, NDArray

try:
    from nhfleet.agents import _cstep
except ImportError as exc:  # not built: the scipy path is used
    _cstep = None
    _IMPORT_ERROR: str = str(exc)
else:
    _IMPORT_ERROR = ""

__all__ = [
    "ENV",
    "STEPS",
    "SATURATED_RTOL",
    "SATURATED_ATOL",
    "CStepUnavailableError",
    "available",
    "select_step",
    "CompiledStep",
    "StepOutcome",
    "RoundResult",
    "RoundLink",
    "integrate_period",
    "evaluate",
]

Array = NDArray[np.float64]
#: Neighbour snapshot entry handed to the C step: ``(a_ij, z_j, zdot_j, td_j)``.
NeighbourEntry = tuple[float, Sequence[float], Sequence[float], float]

#: The environment variable that forces a step implementation.
ENV = "NHFLEET_STEP"
#: The implementations: compiled, and the scipy path.
STEPS: tuple[str, str] = ("c", "python")
#: Tolerances of the saturated fallback (looser: the clipped vector field has kinks).
SATURATED_RTOL = 1e-8
SATURATED_ATOL = 1e-9

# Layout of the parameter and output vectors of agents/_cstep.c (its P_* and O_* enums).
(P_LR, P_RHO, P_G1, P_G2, P_DEGREE, P_P, P_Q, P_K, P_PX, P_PY, P_HOLD, P_HORIZON, P_RTOL,
 P_ATOL, P_DELTA, P_MAX_NFEV, P_NU1, P_NU2, P_NU3, P_SAT_RTOL, P_SAT_ATOL, P_U1, P_U2, P_U3,
 P_MAX_STEP, P_COUNT) = range(26)
O_X, O_CHART, O_K, O_Z, O_Q, O_U, O_ZDOT, O_NU = 0, 5, 6, 8, 13, 18, 21, 26
O_MARGINS, O_MMIN, O_NFEV, O_STATUS, O_T_FAIL, O_NFEV_FAIL = 29, 31, 33, 34, 35, 36
O_SAT_STATUS, O_SAT_T_FAIL, O_HELD, O_NONFINITE_STATE, O_NONFINITE_INPUT = 37, 38, 39, 40, 41
O_SWITCHES, O_NFEV_MAIN, O_NFEV_SAT, O_COUNT = 42, 43, 44, 45
#: The output columns of a sample's floats in the wire's order (z, q, zdot, u, nu,
#: margins, margins_min): :attr:`StepOutcome.flat`.
O_WIRE = np.r_[O_Z:O_U, O_ZDOT:O_NU, O_U:O_ZDOT, O_NU:O_MMIN + 2]
HOLD_CODES = {"zoh": 0, "foh": 1, "given": 2}
#: Integration outcomes of the C step.
ST_OK, ST_STEP_TOO_SMALL, ST_SINGULAR, ST_BUDGET, ST_NONFINITE = range(5)

#: The interface version of agents/_cstep.c this wrapper calls (2: ``round``; 3: its
#: pending samples as :attr:`nhfleet.agents.held.NeighbourLink.pending` rows).
ABI = 3

if _cstep is not None and (_cstep.P_COUNT, _cstep.O_COUNT, getattr(_cstep, "ABI", 1)) != (
        P_COUNT, O_COUNT, ABI):
    _IMPORT_ERROR = (f"nhfleet.agents._cstep is stale (layout {_cstep.P_COUNT}/{_cstep.O_COUNT}, "
                     f"interface {getattr(_cstep, 'ABI', 1)}; expected {P_COUNT}/{O_COUNT}, "
                     f"{ABI}): rebuild it")
    _cstep = None


class CStepUnavailableError(ImportError):
    """``NHFLEET_STEP=c`` (or ``step="c"``) asks for the compiled step, which is not built."""


def available() -> bool:
    """True if the compiled step ``nhfleet.agents._cstep`` imports (and matches this wrapper)."""
    return _cstep is not None


def select_step(requested: str | None = None) -> str:
    """The step implementation to use: ``"c"`` or ``"python"``.

    Parameters
    ----------
    requested : {"c", "python", "auto"} or None
        ``None``: the environment variable ``NHFLEET_STEP`` decides (unset or ``auto``:
        compiled if built, else the scipy path).

    Raises
    ------
    CStepUnavailableError
        ``"c"`` is asked for and ``nhfleet.agents._cstep`` is not built.
    ValueError
        An unknown value.
    """
    source = "step" if requested is not None else ENV
    value = (requested if requested is not None else os.environ.get(ENV, "")).strip().lower()
    if value in ("", "auto"):
        return "c" if available() else "python"
    if value == "python":
        return "python"
    if value == "c":
        if not available():
            src = Path(__file__).with_name("_cstep.c")
            raise CStepUnavailableError(
                f"{source}=c asks for the compiled step, but nhfleet.agents._cstep is not built "
                f"({_IMPORT_ERROR}). Build it from {src} with `pip install -e .` in the "
                "project directory (`make test` does it), which needs a C compiler and the "
                f"Python headers; or set {ENV}=python to use the scipy path")
        return "c"
    raise ValueError(f"{source} = {value!r}: must be one of 'c', 'python' or 'auto'")


def _require() -> Any:
    if _cstep is None:
        select_step("c")  # raises with the build hint
    return _cstep


def make_params(
    tf: Transform,
    *,
    degree: float = 0.0,
    gains: tuple[float, float, float] = (0.0, 0.0, 0.0),
    offset: ArrayLike | None = None,
    hold: str = "foh",
    horizon: float = math.inf,
    rtol: float = 1e-10,
    atol: float = 1e-11,
    delta: float = DEFAULT_DELTA,
    max_nfev: int | None = DEFAULT_MAX_NFEV,
    nu_limit: ArrayLike = (np.inf, np.inf, np.inf),
    u_given: ArrayLike | None = None,
    max_step: float = math.inf,
) -> Array:
    """The parameter vector of the C step.

    Parameters
    ----------
    tf : Transform
        Constants of the transformation (3).
    degree : float
        In-degree ``d_i = sum_j a_ij`` of the law (17)/(22)/(27)/(31).
    gains : (p, q, k)
        Pinning gains of (22)/(31).
    offset : array_like (2,), optional
        Formation offset ``(p_x, p_y)`` of Eq. (34).
    hold : {"zoh", "foh", "given"}
        ``"given"``: the input ``u_given`` held over the period (tests, open loop).
    horizon, rtol, atol, delta, max_nfev, nu_limit, max_step
        As in :class:`nhfleet.agents.sampled.SampledAgent` and
        :func:`nhfleet.agents.plant_integrator.integrate_plant` (``max_nfev=None``: unbounded).
    """
    if hold not in HOLD_CODES:
        raise ValueError(f"hold must be one of {tuple(HOLD_CODES)}, got {hold!r}")
    P = np.zeros(P_COUNT)
    P[[P_LR, P_RHO, P_G1, P_G2]] = tf.l_r, tf.rho, tf.gamma1, tf.gamma2
    P[P_DEGREE] = degree
    P[[P_P, P_Q, P_K]] = gains
    if offset is not None:
        P[[P_PX, P_PY]] = np.asarray(offset, dtype=float).reshape(2)
    P[P_HOLD] = HOLD_CODES[hold]
    P[P_HORIZON] = horizon
    P[[P_RTOL, P_ATOL, P_DELTA]] = rtol, atol, delta
    P[P_MAX_NFEV] = -1.0 if max_nfev is None else float(max_nfev)
    P[[P_NU1, P_NU2, P_NU3]] = np.asarray(nu_limit, dtype=float).reshape(3)
    P[[P_SAT_RTOL, P_SAT_ATOL]] = SATURATED_RTOL, SATURATED_ATOL
    if u_given is not None:
        P[[P_U1, P_U2, P_U3]] = np.asarray(u_given, dtype=float).reshape(3)
    P[P_MAX_STEP] = max_step
    return P


def _failure(status: int, t: float, t1: float, budget: float, robot: int) -> str:
    """The message of an integration that did not reach ``t1`` (as on the scipy path)."""
    if status == ST_BUDGET:
        return (f"plant integration spent its budget of {int(budget)} evaluations at "
                f"t = {t:.6f} s before reaching {t1:.6f} s (step size collapsed, near the "
                "singular set)")
    if status == ST_SINGULAR:
        return (f"robot {robot} reached the singular set sin(beta2 - beta1) = 0 at "
                f"t = {t:.6f} s with z4 unbounded")
    if status == ST_NONFINITE:
        return (f"plant integration stopped at t = {t:.6f} s: the input or the state is not "
                "finite")
    return (f"plant integration stopped at t = {t:.6f} s: Required step size is less than "
            "spacing between numbers. (a robot reached the singular set sin(beta2 - beta1) "
            "= 0 with z4/z5 unbounded)")


def _saturated_failure(status: int, t: float, budget: float) -> str:
    if status == ST_BUDGET:
        return f"saturated step spent its budget of {int(budget)} evaluations at t = {t:.6f} s"
    if status == ST_NONFINITE:
        return "not finite"
    return "Required step size is less than spacing between numbers."


#: A state's chart array, (1,) bool, for each chart (copied into every new state).
_CHART = {False: np.array([False]), True: np.array([True])}


@dataclass(slots=True)
class StepOutcome:
    """What one compiled period produced (the arrays are views of a private buffer).

    Attributes
    ----------
    state : PlantState
        State at ``t1`` (``None`` if the result was not finite and the caller must hold).
    z, q : ndarray (5,)
        Chained-form (Eq. 3/34) and plant state at ``t1``.
    u : ndarray (3,)
        Input at ``t1`` (zero if it was not finite); ``zdot`` (5,): Eq. (4) there.
    nu : ndarray (3,)
        Wheel input matching ``u`` at ``t1`` (may be non-finite on a singular set).
    margins, margins_min : (float, float)
        Singular margins at ``t1``, and their minimum over the accepted steps.
    nfev : int
        Right-hand-side evaluations (integration and fallback).
    error : str
        Why the integration failed ("" if it did not): the saturated fallback was used.
    budget, held, nonfinite_state, nonfinite_input : bool
        The budget ran out; even the fallback failed (state held); the state (held) or the
        input (published as zero) was not finite.
    switches : int
        Chart switches inside the period.
    flat : list of float
        The sample's 25 floats at ``t1`` in the wire's order.
    """

    state: PlantState | None
    z: Array
    q: Array
    u: Array
    zdot: Array
    nu: Array
    margins: tuple[float, float]
    margins_min: tuple[float, float]
    nfev: int
    error: str
    budget: bool
    held: bool
    nonfinite_state: bool
    nonfinite_input: bool
    switches: int
    #: the floats of a sample at ``t1`` in the wire's order (z, q, zdot, u, nu, margins,
    #: margins_min): what :mod:`nhfleet.agents.reporting` puts, without one numpy call each
    flat: list[float]


#: A link of :meth:`CompiledStep.round`: (a_ij, current sample or None, pending sorted),
#: a sample being (td, t, seq, z, zdot), a pending one that or a row (td, t, n, seq, z,
#: zdot) of :attr:`nhfleet.agents.held.NeighbourLink.pending`.
RoundLink = tuple[float, Any, Sequence[Any]]


@dataclass(frozen=True)
class RoundResult:
    """What :meth:`CompiledStep.round` integrated.

    Attributes
    ----------
    done : int
        Periods integrated (the last of them not ok if ``why == 1``).
    why : int
        0: every period asked, each ok; 1: period ``done - 1`` was not ok; 2: stopped
        before period ``done``: an in-neighbour had no usable sample.
    rows : ndarray (n, O_COUNT)
        Each period's outputs, as :meth:`CompiledStep.run`'s.
    flags : ndarray (n, 3 + links)
        Each period's (deferred, noncausal, stale count, a stale flag per link), as
        :meth:`nhfleet.agents.sampled.SampledAgent.step` counts them.
    links : ndarray (links, 2)
        Per link after the last period looked at: the index of its current sample in its
        pending ones (-1: the one it had), and how many of them were made usable.
    """

    done: int
    why: int
    rows: Array
    flags: Array
    links: Array


class CompiledStep:
    """One robot's compiled period: its fixed parameters and output buffer.

    Parameters
    ----------
    robot : int
        Robot number (1-based; used in messages).
    tf, degree, gains, offset, hold, horizon, rtol, atol, max_nfev, nu_limit
        As in :func:`make_params`.

    Raises
    ------
    CStepUnavailableError
        If ``nhfleet.agents._cstep`` is not built.
    """

    def __init__(self, robot: int, tf: Transform, *, degree: float,
                 gains: tuple[float, float, float], offset: ArrayLike | None, hold: str,
                 horizon: float, rtol: float, atol: float, max_nfev: int | None,
                 nu_limit: ArrayLike, delta: float = DEFAULT_DELTA) -> None:
        self._mod = _require()
        self.robot = int(robot)
        self.params = make_params(tf, degree=degree, gains=gains, offset=offset, hold=hold,
                                  horizon=horizon, rtol=rtol, atol=atol, delta=delta,
                                  max_nfev=max_nfev, nu_limit=nu_limit)
        self.budget = math.inf if max_nfev is None else int(max_nfev)
        self.out = np.zeros(O_COUNT)
        self._own: PlantState | None = None  # the state of the last outcome

    def _arrays(self, state: PlantState) -> tuple[Array, Array]:
        """``state``'s ``x`` and ``k`` as the C code takes them (float64, C order)."""
        x, k = state.x, state.k
        if state is not self._own:  # the state of its last outcome is its own kind already
            if x.dtype != np.float64 or not x.flags.c_contiguous:
                x = np.ascontiguousarray(x, dtype=float)
            if k.dtype != np.float64 or not k.flags.c_contiguous:
                k = np.ascontiguousarray(k, dtype=float)
        return x, k

    def run(self, state: PlantState, t0: float, t1: float,
            neighbours: Sequence[NeighbourEntry]) -> StepOutcome:
        """Integrate the period ``[t0, t1]`` from ``state`` (not modified).

        Parameters
        ----------
        state : PlantState
            One robot's state at ``t0`` (shape (1, 5), its chart and ``k``).
        neighbours : sequence of (a_ij, z_j, zdot_j, td_j)
            The snapshot of the newest usable sample of every in-neighbour.
        """
        x, k = self._arrays(state)
        self._mod.step(self.params, x, bool(state.chart[0]), k, t0, t1, neighbours, self.out)
        return self.outcome(self.out.copy(), t1)  # its own buffer: its views stay valid

    def round(self, state: PlantState, k0: int, h: float, n: int, horizon: float,
              links: Sequence[RoundLink], *, block: Array | None = None,
              received: Array | None = None, merged: Array | None = None) -> RoundResult:
        """Integrate periods ``k0 .. k0 + n - 1`` (``t_k = k h``) from ``state`` in one
        call, each as :meth:`run` integrates it, each in-neighbour's samples made usable at
        each period start as :meth:`nhfleet.agents.held.NeighbourLink.advance` does.

        Parameters
        ----------
        links : sequence of (a_ij, current, pending)
            Per in-neighbour, in the order of the law's sum: its current sample (``None``:
            none yet), ``(td, t, seq, z, zdot)``, and its pending ones sorted by ``(td, t,
            arrival)``, each that or a row ``(td, t, n, seq, z, zdot)`` of
            :attr:`nhfleet.agents.held.NeighbourLink.pending` (``n`` unused).
        horizon : float
            The foh horizon, s: a sample older than that at a period's end is stale.
        block : ndarray (m, DELIVERY_ROW), optional
            Deliveries not yet in ``links`` (:meth:`SampledAgent.deliver_rows`), added to
            each link's pending ones first, numbered on from its ``received`` count as
            :meth:`nhfleet.agents.held.NeighbourLink.add_fields` numbers them, and sorted
            with them; then ``received`` (float64, a count per link) is updated and
            ``merged`` (float64, a row ``(td, t, n, seq, z, zdot)`` per pending sample,
            link after link) holds what the result's link indices index.

        Returns
        -------
        RoundResult
            It stops after a period that was not ok (a failure or a non-finite value) or
            before one with an in-neighbour of no usable sample.
        """
        x, k = self._arrays(state)
        out = np.empty(n * O_COUNT)
        nl = len(links)
        aux = np.empty(n * (3 + nl) + 2 * nl)
        extra = () if block is None else (block, received, merged)
        done, why = self._mod.round(self.params, x, bool(state.chart[0]), k, int(k0), float(h),
                                    int(n), float(horizon), links, out, aux, *extra)
        per = n * (3 + nl)
        return RoundResult(done, why, out.reshape(n, O_COUNT), aux[:per].reshape(n, 3 + nl),
                           aux[per:].reshape(nl, 2))

    def outcome(self, o: Array, t1: float) -> StepOutcome:
        """The outcome of a period from its output vector ``o`` (:data:`O_COUNT` values,
        kept: the outcome's arrays are views of it), the period ending at ``t1``."""
        v = o.tolist()  # every scalar as a Python float in one call
        status = int(v[O_STATUS])
        error = ""
        if status != ST_OK:
            error = _failure(status, v[O_T_FAIL], t1, self.budget, self.robot)
            if v[O_HELD]:
                reason = _saturated_failure(int(v[O_SAT_STATUS]), v[O_SAT_T_FAIL], self.budget)
                error += f"; saturated step failed too ({reason}): state held"
        nonfinite_state = bool(v[O_NONFINITE_STATE])
        new = None
        if not nonfinite_state:
            # (1, 5) and (1, 2) views in one indexing each; the chart a copy of a ready array
            new = self._own = PlantState.of(o[None, O_X:O_X + 5], _CHART[v[O_CHART] != 0].copy(),
                                            o[None, O_K:O_K + 2])
        return StepOutcome(
            new, o[O_Z:O_Z + 5], o[O_Q:O_Q + 5], o[O_U:O_U + 3], o[O_ZDOT:O_ZDOT + 5],
            o[O_NU:O_NU + 3], (v[O_MARGINS], v[O_MARGINS + 1]), (v[O_MMIN], v[O_MMIN + 1]),
            int(v[O_NFEV]), error, status == ST_BUDGET, bool(v[O_HELD]), nonfinite_state,
            bool(v[O_NONFINITE_INPUT]), int(v[O_SWITCHES]),
            # a sample's vectors in wire order: z, q, zdot, u, nu, margins, margins_min
            v[O_Z:O_U] + v[O_ZDOT:O_NU] + v[O_U:O_ZDOT] + v[O_NU:O_MMIN + 2])


def _as_state(state: PlantState | ArrayLike) -> PlantState:
    if isinstance(state, PlantState):
        if state.x.shape != (1, 5):
            raise ValueError("the compiled step integrates one robot: state.x must be (1, 5)")
        return state
    return PlantState.from_q(np.asarray(state, dtype=float).reshape(1, 5))


def integrate_period(
    state: PlantState | ArrayLike,
    t0: float,
    t1: float,
    tf: Transform,
    *,
    hold: str = "given",
    u: ArrayLike | None = None,
    neighbours: Sequence[NeighbourEntry] = (),
    robot: int = 1,
    **params: Any,
) -> tuple[PlantState, int, tuple[float, float], int]:
    """Integrate one robot's plant (2) over ``[t0, t1]`` in C, without the fallback.

    The compiled counterpart of :func:`nhfleet.agents.plant_integrator.integrate_plant` for one
    robot whose input is the law (``hold="foh"``/``"zoh"`` with ``neighbours``) or a
    constant ``u`` (``hold="given"``).

    Parameters
    ----------
    state : PlantState or array_like (5,)
        State at ``t0``.
    **params
        Further keywords of :func:`make_params` (``degree``, ``gains``, ``offset``,
        ``rtol``, ``atol``, ``delta``, ``max_nfev`` (default unbounded), ``horizon``,
        ``max_step``).

    Returns
    -------
    (PlantState, int, (float, float), int)
        State at ``t1``, right-hand-side evaluations, smallest singular margins over the
        accepted steps, chart switches.

    Raises
    ------
    SingularStateError
        The robot reached the genuine singular set (Remark 1), or the step size collapsed.
    IntegrationBudgetError
        ``max_nfev`` evaluations did not reach ``t1``.
    """
    mod = _require()
    st = _as_state(state)
    params.setdefault("max_nfev", None)
    P = make_params(tf, hold=hold, u_given=u, **params)
    out = np.zeros(14)
    status = mod.integrate(P, np.ascontiguousarray(st.x, dtype=float), bool(st.chart[0]),
                           np.ascontiguousarray(st.k, dtype=float), t0, t1, neighbours, out)
    nfev = int(out[8])
    if status != ST_OK:
        budget = P[P_MAX_NFEV]
        msg = _failure(status, out[10], t1, budget, robot)
        if status == ST_BUDGET:
            raise IntegrationBudgetError(msg, out[10], nfev)
        raise SingularStateError(msg)
    new = PlantState(out[:5].reshape(1, 5), np.array([out[5] != 0]), out[6:8].reshape(1, 2))
    return new, nfev, (float(out[11]), float(out[12])), int(out[13])


def evaluate(
    t: float,
    state: PlantState | ArrayLike,
    tf: Transform,
    *,
    hold: str = "foh",
    u: ArrayLike | None = None,
    neighbours: Sequence[NeighbourEntry] = (),
    **params: Any,
) -> dict[str, Array]:
    """The C step's pieces at one time and state (for tests).

    Returns
    -------
    dict
        ``z`` (Eq. 3/34, in the state's chart), ``S`` (the neighbour sum of the hold),
        ``u`` (the law (17)-(31), or the held/given input), ``nu`` (the inverse feedback
        of Eq. 3 at the plant state), ``dx`` (the right-hand side in the state's chart:
        Eq. 2 composed with the feedback, or the steering-chart form), ``zdot`` (Eq. 4),
        ``margins`` (both singular margins).
    """
    mod = _require()
    st = _as_state(state)
    P = make_params(tf, hold=hold, u_given=u, **params)
    out = np.zeros(28)
    mod.evaluate(P, np.ascontiguousarray(st.x, dtype=float), bool(st.chart[0]),
                 np.ascontiguousarray(st.k, dtype=float), float(t), float(t), neighbours, out)
    return {"z": out[0:5], "S": out[5:10], "u": out[10:13], "nu": out[13:16],
            "dx": out[16:21], "zdot": out[21:26], "margins": out[26:28]}
