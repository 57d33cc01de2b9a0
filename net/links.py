"""The links of a graph as plain numpy arrays, in CSR order: what the law computes with.

A graph's links ``a_ij != 0`` are kept row by row (receiver ``i``), senders ascending, as a
``scipy.sparse`` CSR matrix keeps its entries (:class:`Links`), and the delays ``tau_ij``
on the same links (:func:`link_delays`). Degrees, column sums and the neighbour sum
``A @ Z`` are added in that order, so a small dense graph computed here without scipy
gives the same numbers, bit for bit, as the CSR products of a large or sparse one
(:class:`nhfleet.agents.law.Law` holds either). Conventions are :mod:`nhfleet.net.graph`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from nhfleet.net.graph import is_sparse
from numpy.typing import NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

__all__ = ["Links", "link_rows", "link_delays"]

Array = NDArray[np.float64]


def link_rows(A: sp.csr_matrix) -> NDArray[np.intp]:
    """The receiver ``i`` of every stored link of a CSR matrix, aligned with ``A.data``."""
    return np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))


@dataclass(frozen=True, eq=False)
class Links:
    """The links ``a_ij != 0`` of a graph in CSR order (row by row, senders ascending), as
    plain numpy arrays: what :class:`nhfleet.agents.law.Law` computes with, on a dense graph
    without scipy.

    Attributes
    ----------
    rows, cols : ndarray of int, shape (links,)
        Receiver ``i`` and sender ``j`` of every link.
    data : ndarray, shape (links,)
        ``a_ij``.
    indptr : ndarray of int, shape (N + 1,)
        Row ``i``'s links are ``indptr[i]:indptr[i + 1]`` (as a CSR matrix's).
    """

    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    data: Array
    indptr: NDArray[np.intp]

    @classmethod
    def of_dense(cls, A: Array) -> Links:
        """The links of a dense ``A`` (``np.nonzero`` is row-major: the CSR order)."""
        rows, cols = np.nonzero(A)
        indptr = np.zeros(A.shape[0] + 1, dtype=np.intp)
        np.cumsum(np.bincount(rows, minlength=A.shape[0]), out=indptr[1:])
        return cls(rows, cols, A[rows, cols], indptr)

    @classmethod
    def of_csr(cls, A: sp.csr_matrix) -> Links:
        """The stored entries of a canonical CSR matrix (views of its arrays)."""
        return cls(link_rows(A), A.indices, A.data, A.indptr)

    def row_sums(self, n: int) -> Array:
        """``sum_j a_ij`` per row, added as ``scipy.sparse`` adds a CSR matrix's rows
        (``np.add.reduceat`` over each non-empty row's links): the same bits."""
        out = np.zeros(n)
        nonempty = np.flatnonzero(np.diff(self.indptr))
        if nonempty.size:
            out[nonempty] = np.add.reduceat(self.data, self.indptr[nonempty])
        return out

    def column_sums(self, values: Array, n: int) -> Array:
        """``sum_i v_ij`` per column of the values ``v`` on the links, added row by row as
        ``1^T M`` of a CSR matrix adds them: the same bits."""
        return np.bincount(self.cols, weights=values, minlength=n).astype(float)

    def product(self, Z: Array) -> Array:
        """``A @ Z`` for ``Z`` of shape (N, ...): each row's products added in CSR order
        from zero, as the CSR matrix product adds them: the same bits."""
        n = self.indptr.size - 1
        if Z.ndim == 0 or Z.shape[0] != n:
            raise ValueError(f"dimension mismatch: the graph has {n} robots, "
                             f"got an operand of shape {Z.shape}")
        S = np.zeros(Z.shape)
        counts = np.diff(self.indptr)
        column = (-1,) + (1,) * (Z.ndim - 1)
        for r in range(int(counts.max(initial=0))):
            rows = np.flatnonzero(counts > r)
            k = self.indptr[rows] + r
            S[rows] += self.data[k].reshape(column) * Z[self.cols[k]]
        return S


def link_delays(tau: Any, n: int, links: Links, name: str = "tau") -> Array:
    """The delay of every link (aligned with ``links.data``) from any accepted ``tau``.

    ``tau``: None (no delay), a number (every link), one per receiver ``tau_i`` (the
    paper's), or an ``N x N`` matrix ``tau_ij``, dense or ``scipy.sparse`` (a link with no
    stored entry: 0). ``name`` names it in the ``ValueError`` a bad one raises.
    """
    rows, cols = links.rows, links.cols
    bad = ValueError(f"{name} must be {n} x {n}, finite and >= 0 s")
    if tau is None:
        return np.zeros(cols.size)
    if is_sparse(tau):
        from scipy.sparse import csr_matrix  # a sparse tau: scipy is loaded already

        if tau.shape != (n, n):
            raise bad
        T = csr_matrix(tau, dtype=float, copy=True)
        T.sum_duplicates()
        if not np.all(np.isfinite(T.data)) or np.any(T.data < 0):
            raise bad
        T.sort_indices()
        # look every link up among the stored entries of tau (missing: 0)
        t_rows = link_rows(T)
        keys = t_rows.astype(np.int64) * n + T.indices
        want = rows.astype(np.int64) * n + cols
        out = np.zeros(cols.size)
        if keys.size:
            pos = np.minimum(np.searchsorted(keys, want), keys.size - 1)
            hit = keys[pos] == want
            out[hit] = T.data[pos[hit]]
        return out
    arr = np.asarray(tau, dtype=float)
    if arr.ndim == 0:
        if not (np.isfinite(arr) and arr >= 0):
            raise ValueError(f"{name} must be finite and >= 0 s, got {float(arr)}")
        return np.full(cols.size, float(arr))
    if arr.ndim == 1:
        if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name} per receiver must have {n} entries, "
                             "finite and >= 0 s")
        return arr[rows].copy()
    if arr.shape != (n, n) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise bad
    return arr[rows, cols].copy()
