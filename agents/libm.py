"""The C library's ``atan`` and ``atan2``, elementwise: angles with the same bits on every CPU.

numpy computes ``arctan`` and ``arctan2`` with SIMD kernels it picks for the CPU it runs on,
and they round differently from each other and from the C library in the last bit: on an
AMD EPYC with AVX-512, ``np.arctan2(1, -0.7)`` is ``2.1815222911841055`` where the C
library's (``math.atan2``) is ``2.181522291184105``, the value the lockstep trajectories
under ``tests/data`` were recorded with on another machine. One ulp in a robot's initial
steering angle reaches every later sample of the fleet, so a run was bit-identical run to
run on one machine but not from one CPU to another. The two places that turn chained-form
values into angles (the inverse of the transformation (3) and the ``(A, B)`` chart's
angles) take them from here; the compiled step (``agents/_cstep.c``) calls the C library
already. About 0.1 us per element: these run on a robot's state, not in an inner loop.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["atan", "atan2"]

_ATAN = np.frompyfunc(math.atan, 1, 1)
_ATAN2 = np.frompyfunc(math.atan2, 2, 1)


def atan(x: ArrayLike) -> NDArray[np.float64]:
    """``math.atan`` of every element of ``x`` (broadcast as numpy would), as floats."""
    return np.asarray(_ATAN(np.asarray(x, dtype=float)), dtype=float)


def atan2(y: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
    """``math.atan2(y, x)`` elementwise (``y`` and ``x`` broadcast), as floats."""
    return np.asarray(_ATAN2(np.asarray(y, dtype=float), np.asarray(x, dtype=float)),
                      dtype=float)
