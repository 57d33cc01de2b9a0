"""One robot's sampled-data controller and plant: the computation inside an agent process.

The laws (17)/(22)/(27)/(31) are continuous-time; a networked robot sees its neighbours
only through messages. This module is what one robot does between two messages, free of
any networking (the agent process, :mod:`nhfleet.agents.process`, feeds it what the network
delivered), so the same code runs in the networked fleet and in unit tests.

Control period ``h``: robot ``i`` holds a plant state at ``t_k = k h`` and integrates its
own plant (2) over ``[t_k, t_{k+1}]`` with adaptive step control, the input given by its
law on

* its own state, evaluated continuously inside the period (hold ``"foh"``) or sampled at
  ``t_k`` and held with the whole input ``u`` (hold ``"zoh"``);
* the neighbour sum ``S_i = sum_j a_ij z_j(t - tau_ij)`` built from the newest sample of
  each neighbour that the network has delivered by ``t_k``. ``"zoh"`` holds the sample's
  value; ``"foh"`` extrapolates it with the sample's published derivative over the time
  since its delivery, ``z_j(s) + zdot_j(s) (t - t_delivered)``, which is
  ``z_j(t - tau_ij) + O(h^2)`` when the link's delay is constant.

ERRATA section 5 gives the resulting errors on Case 1: O(h) for ``"zoh"``, O(h^2) for
``"foh"``.

The extrapolation has a horizon: a sample is extrapolated over at most ``foh_horizon``
seconds past its delivery (by default ``2 h``; the agent process adds twice the network's
jitter), then held at the value it reached there. In normal operation the next sample is
usable before that (``t - t_delivered < 2 h + 2 jitter``); only a lost burst, an outage or
a stalled neighbour reaches it, and a linear extrapolation over such a gap drifts without
bound (Case 2, tau = 0.5 s, robot 2 cut off for 2.5 s: 1.8 off the unperturbed run with an
unbounded extrapolation, 0.3 with the zero-order hold). A neighbour whose sample is older
than the horizon is **stale**; the agent lists and counts them.

The constant history of the paper (``z_j(s) = z_j(0)`` for ``s <= 0``) is an ``init``
sample: delivered at once, its derivative taken as zero.

Two implementations of the period, the same mathematics: the compiled step
(:mod:`nhfleet.agents.cstep`, C: law, transform, plant, DOP853 with the chart events and the
saturated fallback in one call, about 0.02 ms per period) and the scipy path
(:func:`nhfleet.agents.plant_integrator.integrate_plant` with Python right-hand sides, a few ms).
An agent uses the compiled step where ``nhfleet.agents._cstep`` is built, else the scipy path;
``NHFLEET_STEP=c|python`` (or ``SampledAgent(..., step=...)``) forces one. scipy is
imported only on the scipy path.

Singular states: :func:`integrate_plant` raises :class:`SingularStateError` where a robot
reaches the singular set of Remark 1, and its subclass :class:`IntegrationBudgetError`
where the period's evaluation budget (``max_nfev``) runs out, which is what a collapsing
step size near that set does. The robot then does not die: it integrates that period with
its wheel inputs saturated (``nu_limit``, or :data:`FALLBACK_NU_LIMIT` where the scenario
sets none), under a budget as well, flags the sample and goes on; if even that fails it
holds its state over the period. A state that is not finite is never kept: the robot
holds its last finite state and counts it (``nonfinite_periods``), so it never publishes
``inf`` or ``nan``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from nhfleet.agents import cstep
from nhfleet.agents.chained import (
    SingularStateError,
    Transform,
    chained_rhs,
    singular_margins,
    u_to_nu,
)
from nhfleet.agents.held import (
    DELIVERY_ROW,
    HOLDS,
    TIME_EPS,
    NeighbourLink,
    Sample,
    held_value,
)
from nhfleet.agents.law import control_input
from nhfleet.agents.plant import plant_rhs
from nhfleet.agents.plant_integrator import (
    DEFAULT_MAX_NFEV,
    IntegrationBudgetError,
    PlantState,
    integrate_plant,
)
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "HOLDS",
    "FALLBACK_NU_LIMIT",
    "TIME_EPS",
    "Sample",
    "held_value",
    "NeighbourLink",
    "RoundSamples",
    "SampledAgent",
]

Array = NDArray[np.float64]

#: Wheel-input bound (rad/s) used in the saturated fallback when the scenario sets none.
FALLBACK_NU_LIMIT = 50.0
#: The counters of a :class:`SampledAgent` its snapshot carries.
_COUNTERS = ("saturated_periods", "budget_periods", "held_periods", "nonfinite_periods",
             "stale_periods", "deferred_periods", "noncausal_periods", "last_error", "nfev")


@dataclass(frozen=True)
class RoundSamples:
    """The samples of a round's periods (:meth:`SampledAgent.step_round_block`), as the
    compiled round left them: one row per period, samples ``k0, k0 + 1, ...``.

    Attributes
    ----------
    k0 : int
        The first sample's number.
    wire : ndarray (n, 25)
        Each sample's floats in the wire's order (:meth:`SampledAgent.sample_values`).
    chart : ndarray (n,)
        Each sample's chart (0.0: the beta chart).
    stale : ndarray (n, links)
        Per sample, 1.0 for each in-neighbour (in the order of ``senders``) stale then.
    senders : list of int
        The in-neighbours, in the order of the links.
    stale_of : dict
        The stale in-neighbours of each period that had some (its index in the round).
    """

    k0: int
    wire: Array
    chart: Array
    stale: Array
    senders: list[int]
    stale_of: dict[int, list[int]]

    def periods(self) -> list[tuple[int, list[float], list[int], int]]:
        """Each ``(k, flat, stale, chart)``: as Python lists and ints."""
        flats, charts = self.wire.tolist(), (self.chart != 0).tolist()
        return [(self.k0 + p, flats[p], self.stale_of.get(p, []), int(charts[p]))
                for p in range(len(flats))]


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
    foh_horizon : float, optional
        Longest extrapolation of a neighbour sample past its delivery, s (default
        ``2 * period``; add twice the network jitter). Beyond it the sample is stale.
    max_nfev : int or None
        Evaluation budget of one period's integration, and of its saturated fallback.
    step : {"c", "python", "auto"}, optional
        The implementation of a period: compiled (:mod:`nhfleet.agents.cstep`) or the scipy path;
        default (``None``): the environment variable ``NHFLEET_STEP``, else compiled where
        built. The chosen one is :attr:`implementation`.

    Raises
    ------
    nhfleet.agents.cstep.CStepUnavailableError
        The compiled step is asked for and not built.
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
        foh_horizon: float | None = None,
        max_nfev: int | None = DEFAULT_MAX_NFEV,
        step: str | None = None,
    ) -> None:
        if hold not in HOLDS:
            raise ValueError(f"hold must be one of {HOLDS}, got {hold!r}")
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        self.robot = int(robot)
        row = np.asarray(adjacency_row, dtype=float)
        self.links: dict[int, NeighbourLink] = {
            int(j) + 1: NeighbourLink(int(j) + 1, row[j]) for j in np.flatnonzero(row > 0)
        }
        self.degree = float(row.sum())
        #: blocks of deliveries not yet in the links (:meth:`deliver_rows`)
        self._rows: list[Array] = []
        self.gains = (float(p), float(q), float(k))
        self.tf = tf
        self.offset = None if offset is None else np.asarray(offset, dtype=float).reshape(1, 2)
        self.hold = hold
        self.period = float(period)
        limit = np.full(3, np.inf) if nu_limit is None else np.asarray(nu_limit, dtype=float)
        self.nu_limit = np.where(np.isfinite(limit), limit, FALLBACK_NU_LIMIT)
        self.rtol, self.atol = rtol, atol
        self.horizon = 2.0 * self.period if foh_horizon is None else float(foh_horizon)
        if not self.horizon >= 0:
            raise ValueError(f"foh_horizon must be >= 0 s, got {foh_horizon!r}")
        self.max_nfev = max_nfev
        self.state = PlantState.from_q(np.asarray(q0, dtype=float).reshape(1, 5))
        # what the compiled step computed at t_k for this state: (state, k, u, outcome)
        self._cached: tuple[PlantState, int, Array, cstep.StepOutcome] | None = None
        self.k = 0
        self.u = np.zeros(3)  # input in effect at t_k (left limit for k >= 1)
        self.zdot = np.zeros(5)
        self.saturated_periods = 0
        self.budget_periods = 0  # of which the evaluation budget ran out
        self.held_periods = 0  # even the saturated fallback failed: state held
        self.nonfinite_periods = 0  # a non-finite state or input replaced by the last finite
        self.stale: list[int] = []  # neighbours stale during the last period
        self.stale_periods = 0  # periods with at least one stale neighbour
        self.deferred_periods = 0  # periods begun with a received sample not yet usable
        self.noncausal_periods = 0  # periods begun with a sample in use before its td
        self.margins_min = self.margins()  # smallest margins over the last period's steps
        self.last_error = ""
        self.nfev = 0
        self.implementation = cstep.select_step(step)
        self._compiled: cstep.CompiledStep | None = None
        if self.implementation == "c":
            self._compiled = cstep.CompiledStep(
                self.robot, tf, degree=self.degree, gains=self.gains,
                offset=None if self.offset is None else self.offset[0], hold=hold,
                horizon=self.horizon, rtol=rtol, atol=atol, max_nfev=max_nfev,
                nu_limit=self.nu_limit)

    # ------------------------------------------------------------------ time and state
    @property
    def t(self) -> float:
        """Current simulated time ``t_k = k h``, s."""
        return self.k * self.period

    def _outcome(self) -> cstep.StepOutcome | None:
        """The compiled step's values at ``t_k`` if they still describe the current state."""
        c = self._cached
        if c is not None and c[0] is self.state and c[1] == self.k:
            return c[3]
        return None

    def sample_values(self) -> list[float] | None:
        """The floats of the sample at ``t_k`` in the wire's order (``z``, ``q``, ``zdot``,
        ``u``, ``nu``, margins, smallest margins) as the compiled period left them, or
        None when they are not all its own (the Python step, or a state set since)."""
        c = self._cached
        if c is None or c[0] is not self.state or c[1] != self.k or c[2] is not self.u:
            return None
        out = c[3]
        if self.zdot is not out.zdot or self.margins_min is not out.margins_min:
            return None
        return out.flat

    def z(self) -> Array:
        """Chained-form state (5,) at ``t_k``: Eq. (3), or (34) with a formation offset."""
        out = self._outcome()
        if out is not None:
            return out.z.copy()
        return self.state.z(self.t, self.tf, self.offset)[0]

    def q(self) -> Array:
        """Plant state (5,) at ``t_k``."""
        out = self._outcome()
        if out is not None:
            return out.q.copy()
        return self.state.q()[0]

    def margins(self) -> tuple[float, float]:
        """Distances of the current state to both singular sets."""
        out = self._outcome()
        if out is not None:
            return out.margins
        m1, m2 = singular_margins(self.q())
        return float(m1), float(m2)

    def nu(self) -> Array:
        """Wheel input (3,) matching :attr:`u` at ``t_k`` (inverse feedback of Eq. 3)."""
        out = self._outcome()
        if out is not None and self._cached is not None and self._cached[2] is self.u:
            return out.nu.copy()
        with np.errstate(all="ignore"):
            nu = u_to_nu(self.q(), self.u, self.t, self.tf,
                         None if self.offset is None else self.offset[0])
        return np.asarray(nu, dtype=float)

    # ------------------------------------------------------------------ neighbours
    def deliver(self, sender: int, sample: Sample) -> bool:
        """Hand a delivered sample of robot ``sender`` to its link; False if not a neighbour."""
        self.flush_rows()
        link = self.links.get(int(sender))
        if link is None:
            return False
        link.add(sample)
        return True

    def drop_link(self, sender: int) -> bool:
        """Remove the link from ``sender``: a switching topology after a robot is lost.

        From the next period on, the in-degree ``d_i`` and the neighbour sum ``S_i`` of the
        law run over the links that remain. Returns False if ``sender`` was no neighbour.
        """
        self.flush_rows()  # their link indices are those of the links before the drop
        link = self.links.pop(int(sender), None)
        if link is None:
            return False
        self.degree = float(sum(ln.weight for ln in self.links.values()))
        if self._compiled is not None:
            self._compiled.params[cstep.P_DEGREE] = self.degree
        return True

    def deliver_rows(self, rows: Array, checked: bool = False) -> None:
        """Hand a block of deliveries to the links: rows of
        :data:`~nhfleet.agents.held.DELIVERY_ROW` columns (:func:`nhfleet.net.wire.bundle_rows`),
        each sender's link index the one of ``list(self.links)`` (every sender an
        in-neighbour), in the order they came. The next :meth:`step_round_block` takes
        them as they are (~100 a round without an object each); whatever reads the links
        first takes them row by row (:meth:`flush_rows`): the same samples, numbered alike.
        ``checked``: the caller has made every row's link index one of the links
        (:func:`nhfleet.net.wire.bundle_rows` with no unknown sender); not looked at again.

        Raises
        ------
        ValueError
            A row whose link index is not one of the links (a sender not an in-neighbour).
        """
        if not len(rows):
            return
        links = rows[:, 0]
        if not checked and not (links.min() >= 0 and links.max() < len(self.links)):
            raise ValueError(f"robot {self.robot}: deliveries of link indices outside "
                             f"0..{len(self.links) - 1} (senders not in-neighbours)")
        self._rows.append(rows)

    def flush_rows(self) -> None:
        """The blocks of :meth:`deliver_rows` into the links, as :meth:`deliver` of each
        row in turn would put them."""
        if not self._rows:
            return
        blocks, self._rows = self._rows, []
        links = list(self.links.values())
        for rows in blocks:
            for r in rows.tolist():
                links[int(r[0])].add_fields(r[1], r[2], int(r[3]), tuple(r[4:9]),
                                            tuple(r[9:14]))

    def missing_neighbours(self) -> list[int]:
        """In-neighbours of which no sample is usable yet."""
        self.flush_rows()
        return [j for j, link in self.links.items() if link.current is None]

    def advance_links(self, t: float | None) -> None:
        """Make every sample delivered by ``t`` usable (``None``: all received)."""
        self.flush_rows()
        for link in self.links.values():
            link.advance(t)

    def neighbour_sum(self, t: float) -> Array:
        """``S_i(t) = sum_j a_ij z_j(t - tau_ij)`` as the hold reconstructs it."""
        self.flush_rows()
        S = np.zeros(5)
        for link in self.links.values():
            S += link.weight * link.value(t, self.hold, self.horizon)
        return S

    def _law(self, t: float, z: Array, S: Array) -> Array:
        p, q, k = self.gains
        return control_input(t, z, S, self.degree, p, q, k, self.tf)

    # ------------------------------------------------------------------ stepping
    def resume(self, q: ArrayLike, k: int) -> None:
        """Continue from plant state ``q`` at period ``k`` (a restarted robot process).

        The input and derivative at ``t_k`` come from the neighbour samples usable then,
        as :meth:`start` does at ``t = 0``.
        """
        self.state = PlantState.from_q(np.asarray(q, dtype=float).reshape(1, 5))
        self.k = int(k)
        self._cached = None
        t = self.t
        self.advance_links(t)
        z = self.z()
        self.u = self._law(t, z, self.neighbour_sum(t))
        self.zdot = chained_rhs(z, self.u, t, self.tf)
        self.margins_min = self.margins()

    def snapshot(self) -> dict[str, Any]:
        """The stepper's whole state at ``t_k`` as data (no I/O): :meth:`restore` of it
        continues exactly as this agent would, bit for bit.

        It holds the plant (its chart and the multiples of pi), the input and derivative
        at ``t_k``, every link's current and pending samples (the heap as it is), the links
        a "drop" removed (through the ones kept and the in-degree), the compiled step's
        values at ``t_k`` (what :meth:`z` and :meth:`q` publish: not recomputed, which
        could differ in the last bit) and every counter. Copies, never views: a later
        :meth:`step` leaves it unchanged. Picklable (floats, tuples, numpy arrays).
        """
        self.flush_rows()
        cached = None
        if self._cached is not None and self._cached[0] is self.state \
                and self._cached[1] == self.k:
            cached = (copy.deepcopy(self._cached[3]), self._cached[2] is self.u)
        return {
            "robot": self.robot, "k": self.k, "degree": self.degree,
            "x": self.state.x.copy(), "chart": self.state.chart.copy(),
            "chart_k": self.state.k.copy(), "u": np.array(self.u, dtype=float),
            "zdot": np.array(self.zdot, dtype=float),
            "links": {j: (ln.weight, list(ln.pending), ln.current, ln.received)
                      for j, ln in self.links.items()},
            "cached": cached,
            "counters": {name: getattr(self, name) for name in _COUNTERS},
            "stale": list(self.stale), "margins_min": tuple(self.margins_min),
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Take the state :meth:`snapshot` gave (of this robot, same configuration).

        Raises
        ------
        ValueError
            A snapshot of another robot, or with a link this agent does not have.
        """
        if int(snap["robot"]) != self.robot:
            raise ValueError(f"a snapshot of robot {snap['robot']}, not of robot {self.robot}")
        unknown = set(snap["links"]) - set(self.links)
        if unknown:
            raise ValueError(f"robot {self.robot}: a snapshot with links from robots "
                             f"{sorted(unknown)}, not in-neighbours")
        self._rows = []  # deliveries of the state this one replaces
        for j in [j for j in self.links if j not in snap["links"]]:
            self.drop_link(j)  # removed by a "drop" before the snapshot
        self.degree = float(snap["degree"])
        if self._compiled is not None:
            self._compiled.params[cstep.P_DEGREE] = self.degree
        for j, (weight, pending, current, received) in snap["links"].items():
            link = self.links[j]
            link.weight, link.pending = float(weight), list(pending)
            link.current, link.received = current, int(received)
        self.state = PlantState(np.array(snap["x"], dtype=float),
                                np.array(snap["chart"], dtype=bool),
                                np.array(snap["chart_k"], dtype=float))
        self.k = int(snap["k"])
        self.u = np.array(snap["u"], dtype=float)
        self.zdot = np.array(snap["zdot"], dtype=float)
        for name, value in snap["counters"].items():
            setattr(self, name, value)
        self.stale = list(snap["stale"])
        self.margins_min = tuple(snap["margins_min"])
        self._cached = None
        if snap["cached"] is not None:
            out, u_is_out = snap["cached"]
            out = copy.deepcopy(out)
            if u_is_out:
                self.u = out.u  # the published nu belongs to this very input
            self._cached = (self.state, self.k, self.u, out)

    def set_pose(self, x: float, y: float, theta: float) -> None:
        """Replace the plant's ``(x, y, theta)`` by measured ones (a MAVLink bridge's
        feedback), at the start of a period; the steering angles stay modelled.

        ``theta`` is taken within ``pi`` of the current heading (the chained form (3) is
        not periodic in it).
        """
        x_new = self.state.x.copy()
        th = float(x_new[0, 2])
        x_new[0, :3] = (x, y, th + (theta - th + math.pi) % (2.0 * math.pi) - math.pi)
        # a new state object: the compiled step's cached values belong to the old one
        self.state = PlantState(x_new, self.state.chart.copy(), self.state.k.copy())

    def start(self) -> None:
        """Input and derivative at ``t = 0`` from the delivered history samples."""
        self.advance_links(0.0)
        z0 = self.z()
        self.u = self._law(0.0, z0, self.neighbour_sum(0.0))
        self.zdot = chained_rhs(z0, self.u, 0.0, self.tf)

    def step(self) -> bool:
        """Integrate over ``[t_k, t_{k+1}]`` with what is usable at ``t_k``.

        The caller makes the samples delivered by ``t_k`` usable first
        (:meth:`advance_links`). Returns False if the period hit the singular set (or ran
        out of its evaluation budget) and was integrated with saturated wheel inputs
        instead, or if its result was not finite and the last finite state was held (the
        agent reports both).
        """
        self.flush_rows()
        t0 = self.t
        t1 = (self.k + 1) * self.period
        # one pass over the links (a period's bookkeeping): what is pending, a sample in
        # use before its td, the stale ones (NeighbourLink.stale), and what the period uses
        old_by, soon = self.horizon + TIME_EPS, t0 + TIME_EPS
        deferred = noncausal = False
        stale: list[int] = []
        entries = []
        for j, link in self.links.items():
            c = link.current
            if link.pending:
                deferred = True
            if c is None:
                stale.append(j)
                continue
            if c.td > soon:
                noncausal = True  # the caller made a sample usable too early
            if c.seq >= 0 and t1 - c.td > old_by:
                stale.append(j)
            entries.append((link.weight, c))
        self.deferred_periods += deferred
        self.noncausal_periods += noncausal
        self.stale = stale
        if stale:
            self.stale_periods += 1
        if len(entries) != len(self.links):
            raise RuntimeError(f"robot {self.robot}: neighbours {self.missing_neighbours()} "
                               f"have no delivered sample at t = {t0:.6f} s")
        if self._compiled is not None:
            return self._step_compiled(t0, t1, entries)
        return self._step_python(t0, t1, entries)

    def step_round(self, n: int) -> list[tuple[int, list[float], list[int], int]]:
        """:meth:`step_round_block`'s periods one by one, each ``(k, flat, stale, chart)``
        after it: the sample's floats in the wire's order (:meth:`sample_values`), the
        stale in-neighbours, the chart (``[]``: none integrated)."""
        got = self.step_round_block(n)
        return [] if got is None else got.periods()

    def step_round_block(self, n: int) -> RoundSamples | None:
        """Integrate up to ``n`` periods in one compiled call (a lockstep round), each with
        what is usable at its start, as :meth:`advance_links` then :meth:`step` would.

        Returns the samples of the periods integrated (:class:`RoundSamples`). It stops
        short of ``n`` before a period that is not ok (a failure, a non-finite value) or
        that an in-neighbour has no sample for; that period is left to :meth:`step` (the
        same inputs, so the same outcome), with its samples made usable already. None:
        none integrated (or no compiled step).
        """
        c = self._compiled
        if c is None or n <= 0:
            return None
        links = list(self.links.values())
        pend = [sorted(link.pending) for link in links]  # rows the compiled round reads
        spec = [(link.weight,
                 None if (s := link.current) is None else (s.td, s.t, s.seq, s.z, s.zdot),
                 ps)
                for link, ps in zip(links, pend, strict=True)]
        if self._rows:
            res = self._round_rows(c, n, links, pend, spec)
        else:
            res = c.round(self.state, self.k, self.period, n, self.horizon, spec)
            for link, ps, (cur, used) in zip(links, pend, res.links.tolist(), strict=True):
                if cur >= 0:
                    link.current = link.sample_of(ps[int(cur)])
                link.pending = ps[int(used):]  # sorted: a heap as it is
        ok = res.done - (res.why == 1)  # a period not ok: left to step()
        if ok <= 0:
            return None
        rows, flags = res.rows[:ok], res.flags[:ok]
        self.deferred_periods += int(np.count_nonzero(flags[:, 0]))
        self.noncausal_periods += int(np.count_nonzero(flags[:, 1]))
        self.nfev += int(rows[:, cstep.O_NFEV].sum())  # whole numbers: summed exactly
        senders = list(self.links)
        stale_of = {int(p): [j for j, s in zip(senders, flags[p, 3:].tolist(), strict=True) if s]
                    for p in np.flatnonzero(flags[:, 2])}
        self.stale_periods += len(stale_of)
        # copies in C order (what the packer reads): the columns' indexing gives neither
        out = RoundSamples(self.k + 1, np.ascontiguousarray(rows[:, cstep.O_WIRE]),
                           np.ascontiguousarray(rows[:, cstep.O_CHART]),
                           np.ascontiguousarray(flags[:, 3:]), senders, stale_of)
        self.stale = stale_of.get(ok - 1, [])
        # the state after the last period, as _step_compiled leaves it
        self._take(c.outcome(res.rows[ok - 1].copy(), (self.k + ok) * self.period),
                   self.k + ok)
        return out

    def _round_rows(self, c: cstep.CompiledStep, n: int, links: list[NeighbourLink],
                    pend: list[list[Any]], spec: list[Any]) -> cstep.RoundResult:
        """:meth:`step_round`'s compiled call with the blocks of :meth:`deliver_rows`: the
        round adds them to the links' pending rows itself (numbered on from each link's
        count, sorted as ``sorted`` sorts rows) and hands back every link's rows merged;
        the links then end as with the rows delivered one by one."""
        block = self._rows[0] if len(self._rows) == 1 else np.concatenate(self._rows)
        received = np.array([float(link.received) for link in links])
        merged = np.empty((sum(map(len, pend)) + len(block), DELIVERY_ROW))
        res = c.round(self.state, self.k, self.period, n, self.horizon, spec,
                      block=block, received=received, merged=merged)
        self._rows = []
        off = 0
        for link, ps, (cur, used), count in zip(links, pend, res.links.tolist(),
                                                received.tolist(), strict=True):
            size = len(ps) + int(count) - link.received
            link.received = int(count)
            # only the rows kept become objects: the current one and those still pending
            # (none, mostly: a grant brings what its round uses)
            if cur >= 0:
                r = merged[off + int(cur)].tolist()
                link.current = Sample(r[0], r[1], tuple(r[4:9]), tuple(r[9:14]), int(r[3]))
            link.pending = [(r[0], r[1], int(r[2]), int(r[3]), tuple(r[4:9]), tuple(r[9:14]))
                            for r in merged[off + int(used):off + size].tolist()]
            off += size
        return res

    def _step_compiled(self, t0: float, t1: float,
                       snapshot: list[tuple[float, Sample]]) -> bool:
        """The period in C (:mod:`nhfleet.agents.cstep`): the same rules as :meth:`_step_python`."""
        assert self._compiled is not None
        out = self._compiled.run(self.state, t0, t1,
                                 [(w, s.z, s.zdot, s.td) for w, s in snapshot])
        ok = True
        self.nfev += out.nfev
        if out.error:
            # the singular set of Remark 1, the budget, or a numerical failure near it: the
            # step saturated (and, if even that failed, held the state); flag
            ok = False
            if out.budget:
                self.budget_periods += 1
            self.saturated_periods += 1
            self.held_periods += out.held
            self.last_error = f"t = {t0:.4f} s: {out.error}"
        if out.nonfinite_state or out.state is None:
            ok = False
            self.nonfinite_periods += 1
            self.last_error = f"t = {t0:.4f} s: non-finite state after the period: state held"
        if out.nonfinite_input:
            ok = False
            self.nonfinite_periods += 1
            self.last_error = f"t = {t1:.4f} s: non-finite input: published as held (zero)"
        self._take(out, self.k + 1)
        return ok

    def _take(self, out: cstep.StepOutcome, k: int) -> None:
        """The compiled step's outcome at ``t_k`` as the current state (a non-finite one
        not taken: the last finite state held), input and derivative."""
        if not (out.nonfinite_state or out.state is None):
            self.state = out.state
        self.k = k
        self.margins_min = out.margins_min
        self.u, self.zdot = out.u, out.zdot
        self._cached = (self.state, self.k, self.u, out)

    def _step_python(self, t0: float, t1: float,
                     snapshot: list[tuple[float, Sample]]) -> bool:
        """The period on the scipy path (:func:`.plant_integrator.integrate_plant`)."""
        horizon = self.horizon
        if self.hold == "zoh":
            z0 = self.z()
            u_held = self._law(t0, z0, self.neighbour_sum(t0)).reshape(1, 3)

            def u_of(t: float, st: PlantState) -> Array:
                return u_held
        else:
            def u_of(t: float, st: PlantState) -> Array:
                S = np.zeros(5)
                for w, sample in snapshot:
                    S += w * held_value(sample, t, "foh", horizon)
                return self._law(t, st.z(t, self.tf, self.offset), S[None, :])

        ok = True
        lowest = list(self.margins())

        def track(ts: Array, qs: Array) -> None:
            m1, m2 = singular_margins(qs)
            lowest[0] = min(lowest[0], float(np.min(m1)))
            lowest[1] = min(lowest[1], float(np.min(m2)))

        old = self.state
        try:
            new, used = integrate_plant(self.state, t0, t1, u_of, self.tf, self.offset,
                                        rtol=self.rtol, atol=self.atol,
                                        max_nfev=self.max_nfev, on_step=track)
            self.nfev += used
        except (SingularStateError, ArithmeticError, ValueError) as exc:
            # the singular set of Remark 1, a step size collapsing near it (the budget),
            # or a numerical failure near it: saturate, flag
            ok = False
            if isinstance(exc, IntegrationBudgetError):
                self.budget_periods += 1
                self.nfev += exc.nfev
            self.last_error = f"t = {t0:.4f} s: {exc}"
            self.saturated_periods += 1
            new = self._saturated_step(t0, t1, u_of)
            track(np.array([t1]), new.q()[None])
        with np.errstate(all="ignore"):
            z1 = new.z(t1, self.tf, self.offset)[0]
        if not (np.all(np.isfinite(new.q())) and np.all(np.isfinite(z1))):
            # never keep (and so never publish) a non-finite state: hold the last finite one
            ok = False
            self.nonfinite_periods += 1
            self.last_error = f"t = {t0:.4f} s: non-finite state after the period: state held"
            new = old
        self.state = new
        self.k += 1
        self.margins_min = (lowest[0], lowest[1])
        z1 = self.z()
        with np.errstate(all="ignore"):
            try:
                u = np.asarray(u_of(t1, self.state), dtype=float).reshape(3)
            except (ArithmeticError, ValueError):
                u = np.full(3, np.nan)
            zdot = chained_rhs(z1, u, t1, self.tf)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(zdot))):
            # a neighbour must not extrapolate with it: hold (zero input, zero derivative)
            ok = False
            self.nonfinite_periods += 1
            self.last_error = f"t = {t1:.4f} s: non-finite input: published as held (zero)"
            u, zdot = np.zeros(3), np.zeros(5)
        self.u, self.zdot = u, np.asarray(zdot, dtype=float).reshape(5)
        return ok

    def _saturated_step(self, t0: float, t1: float, u_of) -> PlantState:
        """Integrate one period of the plant with the wheel inputs clipped to ``nu_limit``.

        The scipy path's fallback (the compiled step has its own, in C, with the same
        rules); ``u_of(t, state) -> u``.
        """
        from scipy.integrate import solve_ivp  # lazily: only the scipy path needs scipy

        off = None if self.offset is None else self.offset[0]
        lim = self.nu_limit
        q_start = self.q()
        budget = math.inf if self.max_nfev is None else int(self.max_nfev)
        spent = [0]

        def rhs(t: float, qq: Array) -> Array:
            spent[0] += 1
            if spent[0] > budget:
                raise IntegrationBudgetError(
                    f"saturated step spent its budget of {budget} evaluations at "
                    f"t = {t:.6f} s", t, spent[0] - 1)
            st = PlantState.from_q(qq.reshape(1, 5))
            with np.errstate(all="ignore"):
                u = np.asarray(u_of(t, st), dtype=float).reshape(3)
                nu = u_to_nu(qq, u, t, self.tf, off)
            nu = np.where(np.isfinite(nu), np.clip(nu, -lim, lim), 0.0)
            return plant_rhs(qq, nu, self.tf.l_r)

        try:
            sol = solve_ivp(rhs, (t0, t1), q_start, method="RK45", rtol=cstep.SATURATED_RTOL,
                            atol=cstep.SATURATED_ATOL, max_step=(t1 - t0) / 8)
            q_end, failed = sol.y[:, -1], None if sol.success else sol.message
        except (ArithmeticError, ValueError) as exc:  # the budget, or a numerical failure
            q_end, failed = q_start, str(exc)
        self.nfev += spent[0]
        if failed is not None or not np.all(np.isfinite(q_end)):
            self.last_error += f"; saturated step failed too ({failed or 'not finite'}): " \
                "state held"
            self.held_periods += 1
            q_end = q_start
        return PlantState.from_q(q_end.reshape(1, 5))
