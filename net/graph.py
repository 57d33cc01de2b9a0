"""Algebraic graph theory of Section 2.1: Laplacian, connectivity and consensus values.

Conventions follow the paper: ``a_ij > 0`` iff robot ``i`` receives from robot ``j``
(the edge ``(j, i)``); the in-degree is ``d_i = sum_j a_ij`` and ``L = D - A``. Robots are
indexed ``0..N-1`` in arrays and reported as ``1..N`` in every message.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "validate_adjacency",
    "laplacian",
    "reachable_from",
    "has_spanning_tree",
    "spanning_tree_roots",
    "is_balanced",
    "is_bidirectional",
    "is_strongly_connected",
    "left_eigenvector",
    "edges",
]

Array = NDArray[np.float64]


def validate_adjacency(A: ArrayLike, name: str = "graph.adjacency") -> Array:
    """Return ``A`` as a float array after checking it is a weighted adjacency matrix.

    Raises
    ------
    ValueError
        If ``A`` is not square N x N with N >= 2, has a negative or non-finite weight, or
        a self-loop (``a_ii != 0``, which Section 2.1 forbids). The message names ``name``.
    """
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


def laplacian(A: ArrayLike) -> Array:
    """Laplacian ``L = D - A`` with the in-degree matrix ``D = diag(sum_j a_ij)``."""
    A = np.asarray(A, dtype=float)
    return np.diag(A.sum(axis=1)) - A


def edges(A: ArrayLike) -> list[tuple[int, int]]:
    """Directed links ``(j, i)`` (sender ``j``, receiver ``i``, 0-based) for every ``a_ij > 0``."""
    A = np.asarray(A)
    return [(int(j), int(i)) for i, j in np.argwhere(A > 0)]


def reachable_from(A: ArrayLike, root: int) -> set[int]:
    """Robots reached from ``root`` along directed paths (information flows ``j -> i``)."""
    A = np.asarray(A)
    seen = {root}
    todo = deque([root])
    while todo:
        j = todo.popleft()
        for i in np.flatnonzero(A[:, j] > 0):
            if int(i) not in seen:
                seen.add(int(i))
                todo.append(int(i))
    return seen


def spanning_tree_roots(A: ArrayLike) -> list[int]:
    """Robots (0-based) from which a directed path reaches every other robot."""
    n = np.asarray(A).shape[0]
    return [r for r in range(n) if len(reachable_from(A, r)) == n]


def has_spanning_tree(A: ArrayLike) -> bool:
    """True if the digraph has a directed spanning tree (some root reaches all)."""
    return bool(spanning_tree_roots(A))


def is_strongly_connected(A: ArrayLike) -> bool:
    """True if every robot reaches every other one along directed paths."""
    return len(spanning_tree_roots(A)) == np.asarray(A).shape[0]


def is_balanced(A: ArrayLike, tol: float = 1e-12) -> bool:
    """True if ``1^T L = 0``: every robot's in-degree equals its out-degree."""
    A = np.asarray(A, dtype=float)
    return bool(np.allclose(A.sum(axis=0), A.sum(axis=1), rtol=0, atol=tol))


def is_bidirectional(A: ArrayLike, tol: float = 1e-12) -> bool:
    """True if the graph is bidirectional with ``a_ij = a_ji`` (Section 2.1), i.e. ``A = A^T``."""
    A = np.asarray(A, dtype=float)
    return bool(np.allclose(A, A.T, rtol=0, atol=tol))


def left_eigenvector(A: ArrayLike) -> Array:
    """The vector ``w`` of Lemma 1: ``w^T L = 0`` and ``w^T 1 = 1``.

    Raises
    ------
    ValueError
        If the graph has no spanning tree: zero is then not a simple eigenvalue of ``L``
        and ``w`` is not unique.
    """
    A = np.asarray(A, dtype=float)
    if not has_spanning_tree(A):
        raise ValueError("the graph has no spanning tree: the consensus vector w is not unique")
    L = laplacian(A)
    vals, vecs = np.linalg.eig(L.T)
    w = np.real(vecs[:, np.argmin(np.abs(vals))])
    return w / w.sum()
