"""One robot's sampled-data controller and plant: the computation inside an agent process.

The laws (17)/(22)/(27)/(31) are continuous-time; a networked robot sees its neighbours
only through messages. This module is what one robot does between two messages, free of
any networking (the agent process, :mod:`agents.process`, feeds it what the network
delivered), so the same code runs in the networked fleet and in unit tests.

Control period ``h``: robot ``i`` holds a plant state at ``t_k = k h`` and integrates its
own plant (2) over ``[t_k, t_{k+1}]`` with adaptive step control
(:func:`agents.plant_integrator.integrate_plant`), the input given by its law on

* its own state, evaluated continuously inside the period (hold ``"foh"``) or sampled at
  ``t_k`` and held with the whole input ``u`` (hold ``"zoh"``);
* the neighbour sum ``S_i = sum_j a_ij z_j(t - tau_ij)`` built from the newest sample of
  each neighbour that the network has delivered by ``t_k``. ``"zoh"`` holds the sample's
  value; ``"foh"`` extrapolates it with the sample's published derivative over the time
  since its delivery, ``z_j(s) + zdot_j(s) (t - t_delivered)``, which is
  ``z_j(t - tau_ij) + O(h^2)`` when the link's delay is constant.

ERRATA section 5 gives the resulting errors on Case 1: O(h) for ``"zoh"``, O(h^2) for
``"foh"``.

The constant history of the paper (``z_j(s) = z_j(0)`` for ``s <= 0``) is an ``init``
sample: delivered at once, its derivative taken as zero.

Singular states: :func:`integrate_plant` raises :class:`SingularStateError` where a robot
reaches the singular set of Remark 1. The robot then does not die: it integrates that
period with its wheel inputs saturated (``nu_limit``, or :data:`FALLBACK_NU_LIMIT` where the
scenario sets none), flags the sample and goes on.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from agents.chained import (
    SingularStateError,
    Transform,
    chained_rhs,
    singular_margins,
    u_to_nu,
)
from agents.law import control_input
from agents.plant import plant_rhs
from agents.plant_integrator import PlantState, integrate_plant

__all__ = [
    "HOLDS",
    "FALLBACK_NU_LIMIT",
    "TIME_EPS",
    "Sample",
    "NeighbourLink",
    "SampledAgent",
]

Array = NDArray[np.float64]

#: The holds an agent can apply between messages.
HOLDS: tuple[str, str] = ("zoh", "foh")
#: Wheel-input bound (rad/s) used in the saturated fallback when the scenario sets none.
FALLBACK_NU_LIMIT = 50.0
#: Tolerance on sim-time comparisons (delivery time <= t), s.
TIME_EPS = 1e-9


@dataclass(frozen=True, order=True)
class Sample:
    """One neighbour sample as delivered by the network.

    Attributes
    ----------
    td : float
        Simulated time at which it was delivered (usable from then on), s.
    t : float
        Simulated time it was taken at by the sender, s.
    z : tuple of float
        The sender's chained-form state at ``t``.
    zdot : tuple of float
        Its time derivative (zero for a history sample).
    seq : int
        The sender's sequence number (-1 for the history sample).
    """

    td: float
    t: float
    z: tuple[float, ...] = field(compare=False)
    zdot: tuple[float, ...] = field(compare=False)
    seq: int = field(default=0, compare=False)


class NeighbourLink:
    """What robot ``i`` knows of one in-neighbour ``j``: pending and current samples."""

    def __init__(self, sender: int, weight: float) -> None:
        self.sender = sender
        self.weight = float(weight)
        self.pending: list[Sample] = []
        self.current: Sample | None = None
        self.received = 0

    def add(self, sample: Sample) -> None:
        """Queue a delivered sample; it becomes usable once the clock reaches ``td``."""
        heapq.heappush(self.pending, sample)
        self.received += 1

    def advance(self, t: float | None) -> None:
        """Make every sample delivered by ``t`` usable (all of them if ``t`` is None);
        the current one is the newest by sample time."""
        while self.pending and (t is None or self.pending[0].td <= t + TIME_EPS):
            s = heapq.heappop(self.pending)
            if self.current is None or s.t > self.current.t or (
                s.t == self.current.t and self.current.seq < 0 <= s.seq
            ):
                self.current = s

    def value(self, t: float, hold: str) -> Array:
        """The neighbour's value the law uses at ``t``."""
        c = self.current
        if c is None:
            raise RuntimeError(f"no sample of robot {self.sender} has been delivered yet")
        z = np.asarray(c.z)
        if hold == "foh":
            return z + np.asarray(c.zdot) * (t - c.td)
        return z


class SampledAgent:
    """Robot ``robot`` (1-based) of a fleet under sampled-data control.

    Parameters
    ----------
    robot : int
        Robot number, 1..N.
    adjacency_row : array_like, shape (N,)
        ``a_ij`` for this robot ``i``: the in-neighbours it hears.
    p, q, k : float
        This robot's pinning gains.
    tf : Transform
        Transformation constants.
    q0 : array_like, shape (5,)
        Initial plant state.
    offset : array_like, shape (2,), optional
        Formation offset ``(p_x, p_y)``, m.
    hold : {"zoh", "foh"}
        How inputs and neighbour values are held inside a period.
    period : float
        Control period ``h``, s.
    nu_limit : array_like, shape (3,)
        Wheel-input bounds for the saturated fallback (inf: use :data:`FALLBACK_NU_LIMIT`).
    rtol, atol : float
        Tolerances of the adaptive plant integration inside each period.
    """

    def __init__(
        self,
        robot: int,
        adjacency_row: Array,
        p: float,
        q: float,
        k: float,
        tf: Transform,
        q0: Array,
        offset: Array | None = None,
        *,
        hold: str = "foh",
        period: float = 0.02,
        nu_limit: Array | None = None,
        rtol: float = 1e-10,
        atol: float = 1e-11,
    ) -> None:
        if hold not in HOLDS:
            raise ValueError(f"hold must be one of {HOLDS}, got {hold!r}")
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        self.robot = int(robot)
        row = np.asarray(adjacency_row, dtype=float)
        self.links: dict[int, NeighbourLink] = {
            j + 1: NeighbourLink(j + 1, row[j]) for j in np.flatnonzero(row > 0)
        }
        self.degree = float(row.sum())
        self.gains = (float(p), float(q), float(k))
        self.tf = tf
        self.offset = None if offset is None else np.asarray(offset, dtype=float).reshape(1, 2)
        self.hold = hold
        self.period = float(period)
        limit = np.full(3, np.inf) if nu_limit is None else np.asarray(nu_limit, dtype=float)
        self.nu_limit = np.where(np.isfinite(limit), limit, FALLBACK_NU_LIMIT)
        self.rtol, self.atol = rtol, atol
        self.state = PlantState.from_q(np.asarray(q0, dtype=float).reshape(1, 5))
        self.k = 0
        self.u = np.zeros(3)  # input in effect at t_k (left limit for k >= 1)
        self.zdot = np.zeros(5)
        self.saturated_periods = 0
        self.last_error = ""
        self.nfev = 0

    # ------------------------------------------------------------------ time and state
    @property
    def t(self) -> float:
        """Current simulated time ``t_k = k h``, s."""
        return self.k * self.period

    def z(self) -> Array:
        """Chained-form state (5,) at ``t_k``."""
        return self.state.z(self.t, self.tf, self.offset)[0]

    def q(self) -> Array:
        """Plant state (5,) at ``t_k``."""
        return self.state.q()[0]

    def margins(self) -> tuple[float, float]:
        """Distances of the current state to both singular sets."""
        m1, m2 = singular_margins(self.q())
        return float(m1), float(m2)

    def nu(self) -> Array:
        """Wheel input (3,) matching :attr:`u` at ``t_k``."""
        with np.errstate(all="ignore"):
            nu = u_to_nu(self.q(), self.u, self.t, self.tf,
                         None if self.offset is None else self.offset[0])
        return np.asarray(nu, dtype=float)

    # ------------------------------------------------------------------ neighbours
    def deliver(self, sender: int, sample: Sample) -> bool:
        """Hand a delivered sample of robot ``sender`` to its link; False if not a neighbour."""
        link = self.links.get(int(sender))
        if link is None:
            return False
        link.add(sample)
        return True

    def missing_neighbours(self) -> list[int]:
        """In-neighbours of which no sample is usable yet."""
        return [j for j, link in self.links.items() if link.current is None]

    def advance_links(self, t: float | None) -> None:
        """Make every sample delivered by ``t`` usable (``None``: all received)."""
        for link in self.links.values():
            link.advance(t)

    def neighbour_sum(self, t: float) -> Array:
        """``S_i(t) = sum_j a_ij z_j(t - tau_ij)`` as the hold reconstructs it."""
        S = np.zeros(5)
        for link in self.links.values():
            S += link.weight * link.value(t, self.hold)
        return S

    def _law(self, t: float, z: Array, S: Array) -> Array:
        p, q, k = self.gains
        return control_input(t, z, S, self.degree, p, q, k, self.tf)

    # ------------------------------------------------------------------ stepping
    def start(self) -> None:
        """Input and derivative at ``t = 0`` from the delivered history samples."""
        self.advance_links(0.0)
        z0 = self.z()
        self.u = self._law(0.0, z0, self.neighbour_sum(0.0))
        self.zdot = chained_rhs(z0, self.u, 0.0, self.tf)

    def step(self) -> bool:
        """Integrate over ``[t_k, t_{k+1}]`` with what is usable at ``t_k``.

        The caller makes the samples delivered by ``t_k`` usable first
        (:meth:`advance_links`). Returns False if the period hit the singular set and was
        integrated with saturated wheel inputs instead (the agent reports it).
        """
        t0 = self.t
        t1 = (self.k + 1) * self.period
        if self.hold == "zoh":
            z0 = self.z()
            u_held = self._law(t0, z0, self.neighbour_sum(t0)).reshape(1, 3)

            def u_of(t: float, st: PlantState) -> Array:
                return u_held
        else:
            snapshot = [(link.weight, np.asarray(link.current.z), np.asarray(link.current.zdot),
                         link.current.td) for link in self.links.values()
                        if link.current is not None]
            if len(snapshot) != len(self.links):
                raise RuntimeError(f"robot {self.robot}: neighbours {self.missing_neighbours()} "
                                   f"have no delivered sample at t = {t0:.6f} s")

            def u_of(t: float, st: PlantState) -> Array:
                S = np.zeros(5)
                for w, z, zd, td in snapshot:
                    S += w * (z + zd * (t - td))
                return self._law(t, st.z(t, self.tf, self.offset), S[None, :])

        ok = True
        try:
            new, used = integrate_plant(self.state, t0, t1, u_of, self.tf, self.offset,
                                        rtol=self.rtol, atol=self.atol)
            self.nfev += used
        except (SingularStateError, ArithmeticError, ValueError) as exc:
            # the singular set of Remark 1, or a numerical failure near it: saturate, flag
            ok = False
            self.last_error = f"t = {t0:.4f} s: {exc}"
            self.saturated_periods += 1
            new = self._saturated_step(t0, t1, u_of)
        self.state = new
        self.k += 1
        z1 = self.z()
        self.u = np.asarray(u_of(t1, self.state), dtype=float).reshape(3)
        self.zdot = chained_rhs(z1, self.u, t1, self.tf)
        return ok

    def _saturated_step(self, t0: float, t1: float, u_of) -> PlantState:
        """Integrate one period of the plant with the wheel inputs clipped to ``nu_limit``."""
        off = None if self.offset is None else self.offset[0]
        lim = self.nu_limit
        q_start = self.q()

        def rhs(t: float, qq: Array) -> Array:
            st = PlantState.from_q(qq.reshape(1, 5))
            with np.errstate(all="ignore"):
                u = np.asarray(u_of(t, st), dtype=float).reshape(3)
                nu = u_to_nu(qq, u, t, self.tf, off)
            nu = np.where(np.isfinite(nu), np.clip(nu, -lim, lim), 0.0)
            return plant_rhs(qq, nu, self.tf.l_r)

        sol = solve_ivp(rhs, (t0, t1), q_start, method="RK45", rtol=1e-8, atol=1e-9,
                        max_step=(t1 - t0) / 8)
        q_end = sol.y[:, -1]
        if not (sol.success and np.all(np.isfinite(q_end))):
            self.last_error += f"; saturated step failed too ({sol.message}): state held"
            q_end = q_start
        return PlantState.from_q(q_end.reshape(1, 5))
