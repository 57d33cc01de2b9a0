"""The distributed cooperative law: Eqs. (17), (22), (27), (31) and the formation variant.

All four printed laws are one law with parameters. For robot ``i``

.. math::
    u_{i1} = -\\sum_j a_{ij}(z_{i1} - z_{j1}(t-\\tau_{ij})) - p_i z_{i1} + \\omega,

    u_{i2} = -\\sum_j a_{ij}(z_{i4} - z_{j4}(t-\\tau_{ij})) - q_i z_{i4}
             - \\gamma_1\\dot\\omega z_{i2} - \\gamma_1\\omega u_{i1} z_{i4}
             + \\gamma_1^2\\omega^2 u_{i1} z_{i2},

    u_{i3} = -\\sum_j a_{ij}(z_{i5} - z_{j5}(t-\\tau_{ij})) - k_i z_{i5}
             - \\gamma_2\\dot\\omega z_{i3} - \\gamma_2\\omega u_{i1} z_{i5}
             + \\gamma_2^2\\omega^2 u_{i1} z_{i3}

* (17): no pinning (``p = q = k = 0``), no delay; Theorem 1 under Assumption 1.
* (22): pinning gains, no delay; Theorem 2 under Assumption 1.
* (27): no pinning, delays ``tau_ij = tau_i`` (per receiver); Theorem 3 under Assumption 2.
* (31): pinning and delays; Theorem 4 under Assumption 2.
* Section 4: any of them applied to the barred coordinates (34) of formation offsets;
  the law itself is unchanged, only the transform sees the offsets.

A per-link delay matrix ``tau_ij`` generalises the paper's ``tau_i``; the Lyapunov-Krasovskii
functional of Theorem 3 with ``int_{t - tau_ij}^t`` carries over unchanged on a
bidirectional graph.

The consensus term enters only through the in-degree ``d_i = sum_j a_ij`` and the delayed
neighbour sum ``S_i = sum_j a_ij z_j(t - tau_ij)``, so the same function serves a
centralized solver (``S = A @ Z`` without delay) and a networked agent (``S`` from received
messages).

:class:`Law` holds a small dense graph (``N <= nhfleet.net.graph.NUMPY_LIMIT``) dense and works
on it with numpy alone: every fleet process loads a scenario, and none of them needs
``scipy``. A sparse graph, or a larger one, is kept sparse (``scipy.sparse`` CSR of
``a_ij`` and of ``tau_ij`` on the same pattern, imported on first use): its checks,
degrees and neighbour sums cost time and memory linear in the number of links, and the
dense ``adjacency`` and ``tau`` matrices are built only when a caller asks for them. The
CSR forms of a small graph (``adjacency_sparse``, ``tau_sparse``) are built, and scipy
imported, when a caller asks for them (the reference solver does). Both ways give the same
numbers, bit for bit: the degrees and neighbour sums of a dense graph add its links in the
CSR order, as the sparse products do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from nhfleet.agents.chained import Transform, omega, omega_dot
from nhfleet.agents.errors import AssumptionError
from nhfleet.net.graph import (
    NUMPY_LIMIT,
    as_csr,
    has_spanning_tree,
    in_degrees,
    is_bidirectional,
    is_sparse,
    is_strongly_connected,
    laplacian,
    left_eigenvector,
    out_degrees,
    validate_adjacency,
)
from nhfleet.net.links import Links, link_delays
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

__all__ = [
    "EQUATIONS",
    "PARAMETERS",
    "AssumptionError",
    "Violation",
    "Law",
    "control_input",
    "consensus_components",
]

Array = NDArray[np.float64]

#: The components of ``z`` the law drives to consensus directly (0-based: z1, z4, z5).
consensus_components: tuple[int, int, int] = (0, 3, 4)


@dataclass(frozen=True)
class _Theorem:
    theorem: str
    assumption: int
    pinning: bool
    delays: bool


#: What each printed law is: its theorem, the graph assumption, pinning and delays.
EQUATIONS: dict[int, _Theorem] = {
    17: _Theorem("Theorem 1", 1, pinning=False, delays=False),
    22: _Theorem("Theorem 2", 1, pinning=True, delays=False),
    27: _Theorem("Theorem 3", 2, pinning=False, delays=True),
    31: _Theorem("Theorem 4", 2, pinning=True, delays=True),
}


#: How messages name each parameter of the law by default (the math's symbols). A
#: configuration layer renders :class:`Violation` with its own field names instead.
PARAMETERS: dict[str, str] = {
    "adjacency": "the adjacency matrix A",
    "p": "the pinning gains p",
    "q": "the pinning gains q",
    "k": "the pinning gains k",
    "tau": "the delays tau",
    "offsets": "the formation offsets",
}
#: The pinned (zero-consensus) counterpart of each unpinned law.
_PINNED = {17: 22, 27: 31}


@dataclass(frozen=True)
class Violation:
    """One broken assumption: a message with ``{parameter}`` placeholders.

    ``str(v)`` names the parameters as the math does (:data:`PARAMETERS`);
    ``v.render(names)`` as a configuration file does (e.g. ``[law] p_per_s``).
    """

    template: str

    def render(self, names: dict[str, str] | None = None) -> str:
        """The message with each ``{parameter}`` replaced by ``names[parameter]``."""
        return self.template.format(**{**PARAMETERS, **(names or {})})

    def __str__(self) -> str:
        return self.render()


def control_input(
    t: ArrayLike,
    z: ArrayLike,
    neighbour_sum: ArrayLike,
    degree: ArrayLike,
    p: ArrayLike,
    q: ArrayLike,
    k: ArrayLike,
    tf: Transform,
) -> Array:
    """The distributed law (17)/(22)/(27)/(31) for one robot or a fleet (broadcasts).

    Parameters
    ----------
    t : float
        Time, s.
    z : array_like, shape (..., 5)
        The robot's own (possibly barred) chained-form state at ``t``.
    neighbour_sum : array_like, shape (..., 5)
        ``S_i = sum_j a_ij z_j(t - tau_ij)`` over the neighbours' (delayed) states.
    degree : array_like, shape (...)
        In-degree ``d_i = sum_j a_ij``.
    p, q, k : array_like, shape (...)
        Pinning gains of (22)/(31); zero for (17)/(27).
    tf : Transform
        Transformation constants (``rho``, ``gamma1``, ``gamma2``).

    Returns
    -------
    ndarray, shape (..., 3)
        ``u = (u1, u2, u3)``.
    """
    z = np.asarray(z, dtype=float)
    S = np.asarray(neighbour_sum, dtype=float)
    d = np.asarray(degree, dtype=float)
    w, wd = omega(t, tf.rho), omega_dot(t, tf.rho)
    g1, g2 = tf.gamma1, tf.gamma2
    z1, z2, z3, z4, z5 = (z[..., c] for c in range(5))
    u = np.empty(z.shape[:-1] + (3,))
    u1 = -(d * z1 - S[..., 0]) - np.asarray(p) * z1 + w
    u[..., 0] = u1
    # The cancelling terms of Remark 5 make dz4/dt, dz5/dt of (4) the consensus term alone.
    u[..., 1] = (
        -(d * z4 - S[..., 3]) - np.asarray(q) * z4
        - g1 * wd * z2 - g1 * w * u1 * z4 + g1**2 * w**2 * u1 * z2
    )
    u[..., 2] = (
        -(d * z5 - S[..., 4]) - np.asarray(k) * z5
        - g2 * wd * z3 - g2 * w * u1 * z5 + g2**2 * w**2 * u1 * z3
    )
    return u


def _as_vector(value: ArrayLike | None, n: int, name: str) -> Array:
    if value is None:
        return np.zeros(n)
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must have one entry per robot ({n}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has a non-finite entry")
    return arr


class Law:
    """One distributed law: graph, delays, pinning gains and formation offsets.

    A dense graph of ``N <= nhfleet.net.graph.NUMPY_LIMIT`` robots (every paper case, every
    hand-written scenario) is held dense and everything here is computed with numpy alone,
    so a fleet process that loads a scenario imports no scipy. A sparse graph, or a larger
    one, is held as a sparse matrix (``scipy.sparse`` CSR of ``a_ij``, and the delays
    ``tau_ij`` on the same pattern), so a fleet costs memory and time linear in its number
    of links; its dense matrices are built on first use and cached. The sparse forms of a
    small graph are built, and scipy imported, on first use too. Both ways give the same
    results, bit for bit.

    Parameters
    ----------
    equation : int
        Which printed law this is: 17, 22, 27 or 31 (see :data:`EQUATIONS`).
    adjacency : array_like (N, N) or scipy.sparse matrix
        Weights ``a_ij >= 0`` (robot ``i`` hears robot ``j``), no self-loops.
    tau : None, float, array_like (N,), array_like (N, N) or scipy.sparse matrix
        Constant delays in s: none, common to every link, per receiver (the paper's
        ``tau_i``), or per link ``tau_ij`` (only its entries on links count).
    p, q, k : float or array_like (N,), optional
        Pinning gains on ``z1``, ``z4``, ``z5`` (Eqs. 22, 31); zero if omitted.
    offsets : array_like (N, 2), optional
        Formation offsets ``(p_ix, p_iy)`` in m (Section 4).

    Attributes
    ----------
    equation : int
        The printed law.
    adjacency_sparse : scipy.sparse.csr_matrix, shape (N, N)
        ``a_ij`` on the links (canonical CSR: sorted, no explicit zeros). Read-only.
    tau_sparse : scipy.sparse.csr_matrix, shape (N, N)
        ``tau_ij`` on exactly the pattern of :attr:`adjacency_sparse` (a zero delay is
        an explicit entry), ``tau_sparse.data`` aligned with ``adjacency_sparse.data``.
    adjacency : ndarray, shape (N, N)
        Dense ``a_ij`` (for a sparse graph built on first use; prefer the sparse form for
        large N).
    tau : ndarray, shape (N, N)
        Dense per-link delays, zero where there is no link (built on first use).
    p, q, k : ndarray, shape (N,)
        Pinning gains on ``z1``, ``z4``, ``z5``.
    offsets : ndarray, shape (N, 2) or None
        Formation offsets in m; ``None`` for consensus.
    """

    equation: int
    p: Array
    q: Array
    k: Array
    offsets: Array | None

    def __init__(
        self,
        equation: int,
        adjacency: Any,
        tau: Any = None,
        p: ArrayLike | None = None,
        q: ArrayLike | None = None,
        k: ArrayLike | None = None,
        offsets: ArrayLike | None = None,
    ) -> None:
        if equation not in EQUATIONS:
            raise ValueError(
                f"law.equation = {equation!r}: must be one of {sorted(EQUATIONS)} "
                "(the paper's Eqs. 17, 22, 27, 31)"
            )
        put = super().__setattr__
        put("equation", equation)
        checked = validate_adjacency(adjacency, PARAMETERS["adjacency"])
        n = int(checked.shape[0])
        cache: dict[str, Any]
        if is_sparse(checked):
            cache = {"adjacency_sparse": checked}
            links = Links.of_csr(checked)
        elif n > NUMPY_LIMIT:
            A = as_csr(checked)
            cache = {"adjacency": checked, "adjacency_sparse": A}
            links = Links.of_csr(A)
        else:
            cache = {"adjacency": checked}
            links = Links.of_dense(checked)
        put("_n", n)
        put("_small", "adjacency_sparse" not in cache)
        put("_links", links)
        put("_tau_data", link_delays(tau, n, links, PARAMETERS["tau"]))
        put("_cache", cache)
        for name, value in (("p", p), ("q", q), ("k", k)):
            vec = _as_vector(value, n, PARAMETERS[name])
            if np.any(vec < 0):
                raise ValueError(
                    f"{PARAMETERS[name]} has a negative gain; Theorems 2 and 4 need >= 0")
            put(name, vec)
        off = None
        if offsets is not None:
            off = np.asarray(offsets, dtype=float)
            if off.shape != (n, 2) or not np.all(np.isfinite(off)):
                raise ValueError(
                    f"{PARAMETERS['offsets']} must be {n} pairs [p_x, p_y], got {off.shape}"
                )
        put("offsets", off)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"Law is immutable: cannot set {name!r}")

    def __repr__(self) -> str:
        return (f"Law(equation={self.equation}, robots={self.n}, links={self.links}, "
                f"delays={'yes' if self.has_delay else 'no'})")

    # ------------------------------------------------------------------ the graph
    @property
    def adjacency_sparse(self) -> sp.csr_matrix:
        """``a_ij`` as a canonical CSR matrix (do not modify it); for a small dense graph
        built, and ``scipy.sparse`` imported, on first use."""
        cache = self._cache  # type: ignore[attr-defined]
        if "adjacency_sparse" not in cache:
            cache["adjacency_sparse"] = as_csr(cache["adjacency"])
        return cache["adjacency_sparse"]  # type: ignore[no-any-return]

    @property
    def tau_sparse(self) -> sp.csr_matrix:
        """``tau_ij`` on the links, CSR with the pattern of :attr:`adjacency_sparse`
        (built, and ``scipy.sparse`` imported, on first use)."""
        cache = self._cache  # type: ignore[attr-defined]
        if "tau_sparse" not in cache:
            from scipy.sparse import csr_matrix

            A = self.adjacency_sparse
            cache["tau_sparse"] = csr_matrix(
                (self._tau_data, A.indices.copy(), A.indptr.copy()),  # type: ignore[attr-defined]
                shape=(self.n, self.n))
        return cache["tau_sparse"]  # type: ignore[no-any-return]

    @property
    def adjacency(self) -> Array:
        """Dense ``a_ij`` (N, N); for a sparse graph built on first use and cached."""
        cache = self._cache  # type: ignore[attr-defined]
        if "adjacency" not in cache:
            cache["adjacency"] = self.adjacency_sparse.toarray()
        return cache["adjacency"]  # type: ignore[no-any-return]

    @property
    def tau(self) -> Array:
        """Dense per-link delays ``tau_ij`` (N, N) in s, zero off the links; cached."""
        cache = self._cache  # type: ignore[attr-defined]
        if "tau" not in cache:
            links: Links = self._links  # type: ignore[attr-defined]
            T = np.zeros((self.n, self.n))
            T[links.rows, links.cols] = self._tau_data  # type: ignore[attr-defined]
            cache["tau"] = T
        return cache["tau"]  # type: ignore[no-any-return]

    @property
    def n(self) -> int:
        """Number of robots N."""
        return self._n  # type: ignore[attr-defined,no-any-return]

    @property
    def links(self) -> int:
        """Number of links ``a_ij > 0``."""
        return int(self._links.data.size)  # type: ignore[attr-defined]

    @property
    def degree(self) -> Array:
        """In-degrees ``d_i = sum_j a_ij``."""
        cache = self._cache  # type: ignore[attr-defined]
        if "degree" not in cache:
            if self._small:  # type: ignore[attr-defined]
                cache["degree"] = self._links.row_sums(self.n)  # type: ignore[attr-defined]
            else:
                cache["degree"] = in_degrees(self.adjacency_sparse)
        return cache["degree"]  # type: ignore[no-any-return]

    @property
    def has_delay(self) -> bool:
        """True if any link has a positive delay."""
        return bool(np.any(self._tau_data > 0))  # type: ignore[attr-defined]

    @property
    def theorem(self) -> str:
        """The theorem of the paper this law relies on."""
        return EQUATIONS[self.equation].theorem

    def _graph(self) -> Any:
        """The graph the checks of :mod:`nhfleet.net.graph` run on: the dense matrix of a small
        graph (numpy alone), the CSR matrix otherwise."""
        if self._small:  # type: ignore[attr-defined]
            return self._cache["adjacency"]  # type: ignore[attr-defined]
        return self.adjacency_sparse

    def _out_degrees(self, values: Array | None = None) -> Array:
        """Column sums ``sum_i a_ij`` or, with ``values`` on the links, ``sum_i v_ij``."""
        links: Links = self._links  # type: ignore[attr-defined]
        if self._small:  # type: ignore[attr-defined]
            return links.column_sums(links.data if values is None else values, self.n)
        A = self.adjacency_sparse
        if values is None:
            return out_degrees(A)
        return out_degrees(A.multiply(self.tau_sparse))

    def _balanced(self) -> bool:
        """:func:`nhfleet.net.graph.is_balanced` of this graph (its default tolerance)."""
        return bool(np.allclose(self._out_degrees(), self.degree, rtol=0, atol=1e-12))

    # ------------------------------------------------------------------ the theorems
    def check(self) -> list[Violation]:
        """Every way this configuration breaks its theorem's assumptions (empty if none).

        Linear in the number of links on a sparse graph (:mod:`nhfleet.net.graph`); numpy alone on
        a small dense one.
        """
        spec = EQUATIONS[self.equation]
        A = self._graph()
        where = f"law ({self.equation}) relies on {spec.theorem}"
        out: list[str] = []
        if spec.assumption == 1:
            if not has_spanning_tree(A):
                out.append(f"{where}, Assumption 1: {{adjacency}} has no directed spanning tree")
            if not self._balanced():
                out.append(f"{where}, Assumption 1: {{adjacency}} is not balanced "
                           f"({_degree_mismatch(self.degree, self._out_degrees())})")
        else:
            if not is_bidirectional(A):
                i, j = _first_asymmetry(A)
                # + 0.0: a dense -0.0 reads 0.0, as the CSR matrix (no such entry) does
                out.append(
                    f"{where}, Assumption 2: {{adjacency}} is not bidirectional "
                    f"(a_{i + 1}{j + 1} = {A[i, j] + 0.0} but a_{j + 1}{i + 1} = {A[j, i] + 0.0})"
                )
            if not is_strongly_connected(A):
                out.append(f"{where}, Assumption 2: {{adjacency}} is not strongly connected")
        if spec.pinning:
            for name in ("p", "q", "k"):
                if not np.sum(getattr(self, name)) > 0:
                    out.append(
                        f"{where}: the sum of {{{name}}} must be > 0 (at least one robot "
                        "pinned); got all zero"
                    )
        else:
            for name in ("p", "q", "k"):
                if np.any(getattr(self, name) != 0):
                    out.append(
                        f"law ({self.equation}) has no pinning gains but {{{name}}} is "
                        f"non-zero; use law {_PINNED[self.equation]} (pinning) or set it to zero"
                    )
        if not spec.delays and self.has_delay:
            out.append(
                f"{where}, which assumes no communication delay, but {{tau}} are configured; "
                f"use law {27 if self.equation == 17 else 31} for delayed links, or remove them"
            )
        return [Violation(text) for text in out]

    def violations(self, names: dict[str, str] | None = None) -> list[str]:
        """:meth:`check` as messages, parameters named by ``names`` (default: the math's)."""
        return [v.render(names) for v in self.check()]

    def require_assumptions(self, names: dict[str, str] | None = None,
                            how_to_override: str = "") -> None:
        """Raise :class:`AssumptionError` listing every violated assumption.

        ``how_to_override`` is appended, e.g. the configuration field that lifts the check.
        """
        problems = self.violations(names)
        if problems:
            raise AssumptionError("; ".join(problems) + (
                f". {how_to_override}" if how_to_override else "."))

    # ------------------------------------------------------------------ the law
    def neighbour_sum(self, Z: ArrayLike) -> Array:
        """``S = A Z``: the undelayed neighbour sums for a fleet state ``Z`` of shape (N, 5)
        (cost linear in the links; the same bits from a small dense graph as from CSR)."""
        Z = np.asarray(Z, dtype=float)
        if self._small:  # type: ignore[attr-defined]
            return self._links.product(Z)  # type: ignore[attr-defined,no-any-return]
        return np.asarray(self.adjacency_sparse @ Z)

    def fleet_input(self, t: ArrayLike, Z: ArrayLike, S: ArrayLike, tf: Transform) -> Array:
        """The law for every robot: ``u`` (..., N, 3) from states ``Z`` (..., N, 5) and sums
        ``S`` (..., N, 5); ``t`` a float, or an array broadcasting against ``Z[..., 0]``."""
        return control_input(t, Z, S, self.degree, self.p, self.q, self.k, tf)

    def predicted_consensus(self, Z0: ArrayLike) -> Array | None:
        """Limits of ``z1, z4, z5`` the theorems predict, or ``None`` where they predict none.

        * (22), (31): zero (Theorems 2 and 4);
        * (17): ``c = w^T Z_q(0)``, Eq. (20), ``w`` the left eigenvector of Lemma 1;
        * (27) on a balanced graph with a constant history ``z_j(s) = z_j(0)``, ``s <= 0``:
          ``sum_i z_i(t) + sum_ij a_ij int_{t - tau_ij}^t z_j`` is invariant along (28), so
          ``c = sum_j (1 + sum_i a_ij tau_ij) z_j(0) / (N + sum_ij a_ij tau_ij)``
          (reduces to Eq. 20 with ``w = 1/N`` when the delays vanish).

        Returns
        -------
        ndarray of shape (3,) for ``(c1, c4, c5)``, or ``None``.
        """
        Z0 = np.asarray(Z0, dtype=float)[:, list(consensus_components)]
        spec = EQUATIONS[self.equation]
        if spec.pinning:
            return np.zeros(3)
        A = self._graph()
        if not self.has_delay:
            if not has_spanning_tree(A):
                return None
            return left_eigenvector(A) @ Z0
        if not (self._balanced() and is_strongly_connected(A)):
            return None
        links: Links = self._links  # type: ignore[attr-defined]
        weight = 1.0 + self._out_degrees(links.data * self._tau_data)  # type: ignore[attr-defined]
        return weight @ Z0 / weight.sum()

    def laplacian(self) -> Array:
        """The Laplacian ``L = D - A`` of this law's graph (dense; ``nhfleet.net.graph.laplacian``
        of :attr:`adjacency_sparse` gives the sparse one)."""
        return laplacian(self.adjacency)


def _degree_mismatch(rows: Array, cols: Array, shown: int = 20) -> str:
    """``in-degrees [...] != out-degrees [...]`` for a small fleet, the first robots that
    differ for a large one (a message never grows with N)."""
    if rows.size <= shown:
        return (f"in-degrees {np.round(rows, 6).tolist()} != "
                f"out-degrees {np.round(cols, 6).tolist()}")
    bad = np.flatnonzero(~np.isclose(rows, cols, rtol=0, atol=1e-12))
    first = ", ".join(f"robot {i + 1}: {rows[i]:.6g} in, {cols[i]:.6g} out" for i in bad[:3])
    more = f"; {bad.size - 3} more robots differ" if bad.size > 3 else ""
    return f"in-degree != out-degree at {first}{more}"


def _first_asymmetry(A: Any) -> tuple[int, int]:
    """The first ``(i, j)`` in row-major order with ``|a_ij - a_ji| > 1e-12`` (a dense
    matrix or a CSR one)."""
    if not is_sparse(A):
        i, j = np.argwhere(np.abs(A - A.T) > 1e-12)[0]
        return int(i), int(j)
    from scipy.sparse import coo_matrix

    D = coo_matrix(A - A.T)
    bad = np.abs(D.data) > 1e-12
    rows, cols = D.row[bad], D.col[bad]
    k = int(np.lexsort((cols, rows))[0])
    return int(rows[k]), int(cols[k])
