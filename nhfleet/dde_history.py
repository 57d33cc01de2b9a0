"""The past of a delay-differential solution: the state ``Z(s)`` at any earlier time.

The method of steps (:mod:`nhfleet.reference`) solves the DDE segment by segment; on each,
the delayed arguments ``z_j(t - tau_ij)`` fall in segments already solved, read here:

* :class:`StepHistory`: from the 7th-order dense output of each solved DOP853 step
  (:class:`Step`, the arithmetic of scipy's ``Dop853DenseOutput``), looked up as scipy's
  ``OdeSolution`` of each segment would, and forgotten past the DDE's memory ``max tau``;
* :class:`History`: from any callables, one per segment (the plant model's chart segments).

Both give the constant history ``Z(s) = Z(0)`` for ``s <= 0`` (MATLAB ``dde23``'s default,
which the paper used).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import DOP853

__all__ = ["History", "Step", "StepHistory", "step_of"]

Array = NDArray[np.float64]
Index = NDArray[np.intp]


class History:
    """Chained-form fleet state ``Z(s)`` from solved segments; ``Z(0)`` for ``s <= 0``
    (any callables: the plant model's chart segments)."""

    def __init__(self, z0: Array) -> None:
        self.z0 = z0
        self.starts: list[float] = []
        self.evals: list[Callable[[float], Array]] = []

    def add(self, t0: float, z_at: Callable[[float], Array]) -> None:
        self.starts.append(t0)
        self.evals.append(z_at)

    def __call__(self, s: float) -> Array:
        if s <= 0.0 or not self.evals:
            return self.z0
        k = max(0, bisect.bisect_right(self.starts, s) - 1)
        return self.evals[k](s)


@dataclass(frozen=True)
class Step:
    """One DOP853 step's 7th-order dense output (``scipy``'s ``Dop853DenseOutput``)."""

    t_old: float
    h: float
    F: Array
    y_old: Array

    def at(self, s: Any, flat: Index | None) -> Array:
        """The interpolant at ``s`` (float, or (T,) array), restricted to ``flat``: the same
        arithmetic as ``Dop853DenseOutput._call_impl``, on the wanted components only."""
        F = self.F if flat is None else self.F[:, flat]
        y0 = self.y_old if flat is None else self.y_old[flat]
        x = (np.asarray(s) - self.t_old) / self.h
        if x.ndim == 0:
            y = np.zeros_like(y0)
        else:
            x = x[:, None]
            y = np.zeros((x.shape[0], y0.size))
        for i, f in enumerate(F[::-1]):
            y += f
            if i % 2 == 0:
                y *= x
            else:
                y *= 1 - x
        y += y0
        return y


class StepHistory:
    """``Z(s)`` from the dense output of the solved DOP853 steps, ``Z(0)`` for ``s <= 0``,
    looked up as ``scipy``'s ``OdeSolution`` of each segment would (a time on a step
    boundary belongs to the earlier step, a segment start to the new segment); segments
    older than the DDE's memory are dropped (:meth:`forget_before`)."""

    def __init__(self, z0: Array) -> None:
        self.z0 = z0.reshape(-1)
        self.starts: list[float] = []
        self.ends: list[float] = []
        self.ts: list[Array] = []
        self.steps: list[list[Step]] = []

    def add(self, ts: Sequence[float], steps: list[Step]) -> None:
        """A solved segment: its step times ``ts`` (len(steps) + 1) and dense outputs."""
        self.starts.append(float(ts[0]))
        self.ends.append(float(ts[-1]))
        self.ts.append(np.asarray(ts, dtype=float))
        self.steps.append(steps)

    def forget_before(self, t: float) -> None:
        """Drop the segments that end before ``t`` (always keep the last one)."""
        while len(self.ends) > 1 and self.ends[0] < t:
            for seq in (self.starts, self.ends, self.ts, self.steps):
                seq.pop(0)

    def _step(self, s: float) -> Step:
        k = bisect.bisect_right(self.starts, s) - 1
        if k < 0:
            raise RuntimeError(f"reference solver: history at s = {s} s was dropped")
        ts = self.ts[k]
        j = int(np.searchsorted(ts, s, side="left")) - 1
        return self.steps[k][min(max(j, 0), len(self.steps[k]) - 1)]

    def at(self, s: Any, flat: Index | None = None) -> Array:
        """The flat state (its ``flat`` components) at ``s``: a float gives (m,), an
        array of times (T,) gives (T, m), evaluated one step at a time."""
        if np.ndim(s) == 0:
            if s <= 0.0 or not self.steps:
                return self.z0 if flat is None else self.z0[flat]
            return self._step(float(s)).at(s, flat)
        s = np.asarray(s, dtype=float)
        m = self.z0.size if flat is None else flat.size
        out = np.empty((s.size, m))
        pending: dict[int, tuple[Step, list[int]]] = {}
        for idx, si in enumerate(s):
            if si <= 0.0 or not self.steps:
                out[idx] = self.z0 if flat is None else self.z0[flat]
                continue
            step = self._step(float(si))
            pending.setdefault(id(step), (step, []))[1].append(idx)
        for step, where in pending.values():
            out[where] = step.at(s[where], flat)
        return out


def step_of(solver: DOP853) -> Step:
    """The dense output of ``solver``'s last step."""
    dense = solver.dense_output()
    return Step(float(dense.t_old), float(dense.h), dense.F, dense.y_old)
