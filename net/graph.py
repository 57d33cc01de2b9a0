"""Algebraic graph theory of Section 2.1: Laplacian, connectivity and consensus values.

Conventions follow the paper: ``a_ij > 0`` iff robot ``i`` receives from robot ``j``
(the edge ``(j, i)``); the in-degree is ``d_i = sum_j a_ij`` and ``L = D - A``. Robots are
indexed ``0..N-1`` in arrays and reported as ``1..N`` in every message.

Every function accepts a dense ``(N, N)`` array (or nested lists) **or** a
``scipy.sparse`` matrix, and ``scipy`` is an implementation detail imported only when it is
needed (every fleet process loads a scenario, and ``scipy.sparse`` with ``csgraph`` costs
about 30 MB of memory per process):

* a dense graph of ``N <= NUMPY_LIMIT`` robots is handled by numpy alone: the connectivity
  checks are breadth-first searches vectorised over the rows of ``A > 0`` (``O(N^2)``,
  a few milliseconds at ``N = NUMPY_LIMIT``);
* a sparse input, or a dense one larger than that, goes through ``scipy.sparse``, imported
  on first use, and nothing ``N x N`` is formed from a sparse input: the connectivity checks
  use :mod:`scipy.sparse.csgraph` (strongly connected components, so each check costs
  ``O(N + links)``), balance and symmetry use sparse row and column sums, and
  :func:`left_eigenvector` solves one sparse linear system for large ``N``.

Both ways give the same answers (``tests/test_reference_scale.py`` compares them).
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

__all__ = [
    "validate_adjacency",
    "as_csr",
    "laplacian",
    "reachable_from",
    "has_spanning_tree",
    "spanning_tree_roots",
    "is_balanced",
    "is_bidirectional",
    "is_strongly_connected",
    "left_eigenvector",
    "edges",
    "in_degrees",
    "out_degrees",
    "is_sparse",
    "DENSE_LIMIT",
    "NUMPY_LIMIT",
]

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
#: An adjacency matrix: dense (N, N) or any ``scipy.sparse`` matrix (forward references:
#: naming the type imports no scipy).
Adjacency = Union[ArrayLike, "sp.spmatrix", "sp.sparray"]

#: Largest N for which :func:`left_eigenvector` of a sparse graph densifies (an N x N
#: eigen-decomposition); above it a sparse solve is used.
DENSE_LIMIT = 500

#: Largest N for which a *dense* adjacency is handled by numpy alone, without importing
#: ``scipy``: the checks of this module (vectorised breadth-first searches) and
#: :class:`nhfleet.agents.law.Law`, which keeps such a graph dense. At N = 500 a dense N x N float
#: matrix is 2 MB, far below the ~30 MB that ``scipy.sparse`` and ``csgraph`` add to each
#: process, and every check takes milliseconds; above it the ``O(N^2)`` scans would start to
#: cost more than the sparse ``O(N + links)`` algorithms. It does not exceed
#: :data:`DENSE_LIMIT`, so a small graph's :func:`left_eigenvector` is the same
#: eigen-decomposition whichever form it comes in.
NUMPY_LIMIT = 500


def _sp() -> Any:
    """:mod:`scipy.sparse`, imported on first use."""
    import scipy.sparse

    return scipy.sparse


def is_sparse(A: Any) -> bool:
    """Whether ``A`` is a ``scipy.sparse`` matrix or array, without importing scipy.

    Parameters
    ----------
    A : object
        Anything.

    Returns
    -------
    bool
        ``scipy.sparse.issparse(A)`` if :mod:`scipy.sparse` is loaded; ``False`` otherwise
        (no sparse matrix can exist before it is).
    """
    sparse = sys.modules.get("scipy.sparse")
    return sparse is not None and bool(sparse.issparse(A))


def _small_dense(A: Any) -> Array | None:
    """``A`` as a float ndarray if it is dense, square and ``N <= NUMPY_LIMIT``, else None."""
    if is_sparse(A):
        return None
    M = np.asarray(A, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or M.shape[0] > NUMPY_LIMIT:
        return None
    return M


def as_csr(A: Adjacency) -> sp.csr_matrix:
    """``A`` as a canonical float CSR matrix (sorted indices, duplicates summed, no explicit
    zeros). A sparse input is converted without densifying (imports ``scipy.sparse``)."""
    sp = _sp()
    if is_sparse(A):
        M = sp.csr_matrix(A, dtype=float, copy=True)
    else:
        M = sp.csr_matrix(np.asarray(A, dtype=float))
    M.sum_duplicates()
    M.eliminate_zeros()
    M.sort_indices()
    return M


def validate_adjacency(A: Adjacency, name: str = "graph.adjacency") -> Any:
    """Return ``A`` as a float array after checking it is a weighted adjacency matrix.

    A dense input is returned as a dense ndarray, a sparse one as a canonical CSR matrix
    (:func:`as_csr`).

    Raises
    ------
    ValueError
        If ``A`` is not square N x N with N >= 2, has a negative or non-finite weight, or
        a self-loop (``a_ii != 0``, which Section 2.1 forbids). The message names ``name``.
    """
    if is_sparse(A):
        shape = A.shape
        if len(shape) != 2 or shape[0] != shape[1]:
            raise ValueError(f"{name} must be a square N x N matrix, got shape {shape}")
        if shape[0] < 2:
            raise ValueError(f"{name} must describe N >= 2 robots, got N = {shape[0]}")
        M = _sp().csr_matrix(A, dtype=float, copy=True)
        M.sum_duplicates()
        M.sort_indices()
        if not np.all(np.isfinite(M.data)):
            raise ValueError(f"{name} has a non-finite weight")
        rows = np.repeat(np.arange(shape[0]), np.diff(M.indptr))
        neg = np.flatnonzero(M.data < 0)
        if neg.size:
            k = int(neg[0])  # CSR order is row-major: the first one as np.argwhere finds it
            raise ValueError(f"{name}[{rows[k]}][{M.indices[k]}] = {M.data[k]} is negative; "
                             "weights must be >= 0")
        loops = np.flatnonzero((rows == M.indices) & (M.data != 0))
        if loops.size:
            i = int(rows[loops[0]])
            raise ValueError(
                f"{name}[{i}][{i}] = {M.data[loops[0]]}: self-loops are not allowed "
                "(Section 2.1); set it to 0")
        M.eliminate_zeros()
        return M
    A = np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"{name} must be a square N x N matrix, got shape {A.shape}")
    if A.shape[0] < 2:
        raise ValueError(f"{name} must describe N >= 2 robots, got N = {A.shape[0]}")
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{name} has a non-finite weight")
    if np.any(A < 0):
        i, j = np.argwhere(A < 0)[0]
        raise ValueError(f"{name}[{i}][{j}] = {A[i, j]} is negative; weights must be >= 0")
    diag = np.flatnonzero(np.diag(A))
    if diag.size:
        i = int(diag[0])
        raise ValueError(
            f"{name}[{i}][{i}] = {A[i, i]}: self-loops are not allowed (Section 2.1); set it to 0"
        )
    return A


def in_degrees(A: Adjacency) -> Array:
    """Row sums ``d_i = sum_j a_ij`` (the in-degrees of Section 2.1)."""
    if is_sparse(A):
        return np.asarray(A.sum(axis=1), dtype=float).ravel()
    return np.asarray(A, dtype=float).sum(axis=1)


def out_degrees(A: Adjacency) -> Array:
    """Column sums ``sum_i a_ij``: what robot ``j`` gives to the others (out-degrees)."""
    if is_sparse(A):
        return np.asarray(A.sum(axis=0), dtype=float).ravel()
    return np.asarray(A, dtype=float).sum(axis=0)


def laplacian(A: Adjacency) -> Any:
    """Laplacian ``L = D - A`` with the in-degree matrix ``D = diag(sum_j a_ij)``.

    Dense in, dense out; a sparse ``A`` gives a sparse CSR ``L``.
    """
    if is_sparse(A):
        sp = _sp()
        M = as_csr(A)
        return sp.csr_matrix(sp.diags(in_degrees(M)) - M)
    A = np.asarray(A, dtype=float)
    return np.diag(A.sum(axis=1)) - A


def edges(A: Adjacency) -> list[tuple[int, int]]:
    """Directed links ``(j, i)`` (sender ``j``, receiver ``i``, 0-based) for every ``a_ij > 0``,
    in row-major order of ``A``."""
    if is_sparse(A):
        M = as_csr(A)
        rows = np.repeat(np.arange(M.shape[0]), np.diff(M.indptr))
        keep = M.data > 0
        return [(int(j), int(i)) for i, j in zip(rows[keep], M.indices[keep], strict=True)]
    A = np.asarray(A)
    return [(int(j), int(i)) for i, j in np.argwhere(A > 0)]


# ------------------------------------------------------------------ numpy (small, dense)
def _dense_flow(A: Array) -> Mask:
    """The information-flow digraph of a dense ``A`` as a boolean matrix: ``F[j, i]`` for
    every link ``a_ij > 0`` (robot ``j`` is heard by robot ``i``)."""
    return np.ascontiguousarray((A > 0).T)


def _dense_reach(F: Mask, root: int, blocked: Mask | None = None) -> Mask:
    """The robots reached from ``root`` along ``F`` (``F[u, v]``: an edge ``u -> v``),
    ``root`` included: a breadth-first search, one vectorised step per level, that never
    enters a robot of ``blocked``."""
    seen = np.zeros(F.shape[0], dtype=bool) if blocked is None else blocked.copy()
    seen[root] = True
    frontier = np.zeros_like(seen)
    frontier[root] = True
    reached = frontier.copy()
    while True:
        new = F[frontier].any(axis=0) & ~seen
        if not new.any():
            return reached
        seen |= new
        reached |= new
        frontier = new


def _dense_roots(F: Mask) -> Mask | None:
    """The roots of a directed spanning tree of ``F`` (robots that reach every robot), or
    ``None`` if there is none.

    The search forest: robots are taken in order, each not yet reached one starting a
    search over the robots not reached before. What a robot reaches is reached by every
    robot that reaches it, so the robots reached so far are closed under ``F`` and the last
    start reaches everything if any robot does (such a robot's search start reaches it).
    The roots are then exactly the robots that reach that last start (``F`` reversed).
    """
    n = F.shape[0]
    visited = np.zeros(n, dtype=bool)
    last = 0
    for s in range(n):
        if not visited[s]:
            last = s
            visited |= _dense_reach(F, s, visited)
    if not _dense_reach(F, last).all():
        return None
    return _dense_reach(np.ascontiguousarray(F.T), last)


def _check_root(root: Any, n: int) -> int:
    r = int(root)
    if not 0 <= r < n:
        raise ValueError(f"root {r} is not a robot of this graph (0..{n - 1})")
    return r


# ------------------------------------------------------------------ scipy (sparse, large)
def _flow(A: Adjacency) -> sp.csr_matrix:
    """The information-flow digraph: entry ``(j, i)`` for every link ``a_ij > 0``."""
    M = as_csr(A)
    M.data = (M.data > 0).astype(float)
    M.eliminate_zeros()
    return _sp().csr_matrix(M.T)


def _source_components(A: Adjacency) -> tuple[int, Any, list[int]]:
    """Strongly connected components of the flow digraph and those no other one feeds."""
    from scipy.sparse import csgraph

    G = _flow(A)
    count, labels = csgraph.connected_components(G, directed=True, connection="strong")
    coo = G.tocoo()
    fed = np.zeros(count, dtype=bool)
    cross = labels[coo.row] != labels[coo.col]
    fed[labels[coo.col[cross]]] = True
    return count, labels, [int(c) for c in np.flatnonzero(~fed)]


# ------------------------------------------------------------------ the checks
def reachable_from(A: Adjacency, root: int) -> set[int]:
    """Robots reached from ``root`` along directed paths (information flows ``j -> i``)."""
    small = _small_dense(A)
    if small is not None:
        reached = _dense_reach(_dense_flow(small), _check_root(root, small.shape[0]))
        return {int(i) for i in np.flatnonzero(reached)}
    from scipy.sparse import csgraph

    order = csgraph.breadth_first_order(_flow(A), int(root), directed=True,
                                        return_predecessors=False)
    return {int(i) for i in order}


def spanning_tree_roots(A: Adjacency) -> list[int]:
    """Robots (0-based) from which a directed path reaches every other robot.

    They are the robots of the condensation's only source component (a strongly
    connected component no other one feeds); with several sources there is no root.
    """
    small = _small_dense(A)
    if small is not None:
        roots = _dense_roots(_dense_flow(small))
        return [] if roots is None else [int(i) for i in np.flatnonzero(roots)]
    _, labels, sources = _source_components(A)
    if len(sources) != 1:
        return []
    return [int(i) for i in np.flatnonzero(labels == sources[0])]


def has_spanning_tree(A: Adjacency) -> bool:
    """True if the digraph has a directed spanning tree (some root reaches all)."""
    small = _small_dense(A)
    if small is not None:
        return _dense_roots(_dense_flow(small)) is not None
    return len(_source_components(A)[2]) == 1


def is_strongly_connected(A: Adjacency) -> bool:
    """True if every robot reaches every other one along directed paths."""
    small = _small_dense(A)
    if small is not None:
        F = _dense_flow(small)
        return bool(_dense_reach(F, 0).all() and
                    _dense_reach(np.ascontiguousarray(F.T), 0).all())
    return _source_components(A)[0] == 1


def is_balanced(A: Adjacency, tol: float = 1e-12) -> bool:
    """True if ``1^T L = 0``: every robot's in-degree equals its out-degree."""
    return bool(np.allclose(out_degrees(A), in_degrees(A), rtol=0, atol=tol))


def is_bidirectional(A: Adjacency, tol: float = 1e-12) -> bool:
    """True if the graph is bidirectional with ``a_ij = a_ji`` (Section 2.1), i.e. ``A = A^T``."""
    if is_sparse(A):
        D = as_csr(A)
        D = _sp().csr_matrix(D - D.T)
        return bool(D.nnz == 0 or np.max(np.abs(D.data)) <= tol)
    A = np.asarray(A, dtype=float)
    return bool(np.allclose(A, A.T, rtol=0, atol=tol))


def left_eigenvector(A: Adjacency) -> Array:
    """The vector ``w`` of Lemma 1: ``w^T L = 0`` and ``w^T 1 = 1``.

    Small graphs (dense input, or sparse with ``N <= DENSE_LIMIT``) use the
    eigen-decomposition of ``L^T``. A large sparse graph uses ``w = 1/N`` if it is balanced
    (``1^T L = 0``), otherwise one sparse solve of ``L^T w = 0`` with one equation replaced
    by ``1^T w = 1``: zero is a simple eigenvalue of ``L`` (a spanning tree), its left null
    space is ``span(w)`` and ``1^T w != 0``, so that system is non-singular.

    Raises
    ------
    ValueError
        If the graph has no spanning tree: zero is then not a simple eigenvalue of ``L``
        and ``w`` is not unique.
    """
    if not has_spanning_tree(A):
        raise ValueError("the graph has no spanning tree: the consensus vector w is not unique")
    if is_sparse(A) and A.shape[0] > DENSE_LIMIT:
        from scipy.sparse.linalg import spsolve

        sp = _sp()
        n = A.shape[0]
        if is_balanced(A):
            return np.full(n, 1.0 / n)
        M = sp.lil_matrix(laplacian(A).T)
        M[0, :] = np.ones(n)
        rhs = np.zeros(n)
        rhs[0] = 1.0
        w = np.asarray(spsolve(sp.csc_matrix(M), rhs), dtype=float)
        return w / w.sum()
    dense = A.toarray() if is_sparse(A) else np.asarray(A, dtype=float)
    L = laplacian(dense)
    vals, vecs = np.linalg.eig(L.T)
    w = np.real(vecs[:, np.argmin(np.abs(vals))])
    return w / w.sum()
