"""The reference solver and the graph layer at scale: sparse neighbour sums equal the dense
ones (the arithmetic of earlier versions) on generated scenarios, with and without delay
(common, per receiver, per link); 1,000-robot fleets run under laws (22) and (31); the
graph checks of Section 2.1 and Lemma 1 give the dense answers on sparse input without
forming an N x N array; the breakpoints of the method of steps stay bounded. No timing is
asserted anywhere (``nhfleet.bench_reference`` measures)."""

from __future__ import annotations

import itertools
import tracemalloc
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from independent import A1, A2, PAPER_Z0
from nhfleet.agents.law import Law
from nhfleet.net.config.scenario import parse_scenario
from nhfleet.net.graph import (
    edges,
    has_spanning_tree,
    in_degrees,
    is_balanced,
    is_bidirectional,
    is_strongly_connected,
    laplacian,
    left_eigenvector,
    out_degrees,
    reachable_from,
    spanning_tree_roots,
    validate_adjacency,
)

from nhfleet.bench_reference import bench_reference
from nhfleet.generate import generate_data
from nhfleet.reference import MAX_BREAKPOINT_SUMS, breakpoints, solve_reference


def _scenario(n: int, law: int, tau: float | None, duration: float,
              tables: dict[str, Any] | None = None) -> Any:
    """A generated random graph of mean degree 4, tables replaced by ``tables``."""
    data = generate_data(n, "random", law=law, delay=tau, seed=5, duration=duration, degree=4)
    data["scenario"]["output_dt_s"] = 0.05
    data.update(tables or {})
    return parse_scenario(data, source=f"n{n}-eq{law}")


CASES = {
    "22-no-delay": (22, None, {}),
    "31-common-0.5": (31, 0.5, {}),
    "27-common-0.5": (27, 0.5, {}),
    "31-per-receiver": (31, 0.5, {"delay": {"tau_i_s": [[0.3, 0.5, 0.7][i % 3]
                                                         for i in range(20)]}}),
    "27-per-link": (27, 0.5, {"delay": {"tau_ij_s": (0.2 + 0.1 * (np.add.outer(
        np.arange(20), 2 * np.arange(20)) % 4)).tolist()}}),
}


@pytest.mark.parametrize("name", list(CASES))
def test_sparse_solver_equals_dense_on_20_robots(name: str) -> None:
    """``coupling="sparse"`` (CSR blocks per delay value, gathered on the senders) and
    ``coupling="dense"`` (one N x N matrix per delay, as before) agree to 1e-10 in z and
    u over 15 s of a generated 20-robot scenario."""
    law, delay, changes = CASES[name]
    sc = _scenario(20, law, delay, 15.0, changes)
    assert sc.law.violations() == []
    dense = solve_reference(sc, model="z", coupling="dense")
    sparse = solve_reference(sc, model="z", coupling="sparse")
    assert np.max(np.abs(dense.z - sparse.z)) < 1e-10
    assert np.max(np.abs(dense.u - sparse.u)) < 1e-10
    assert np.max(np.abs(dense.q - sparse.q)) < 1e-9


def test_per_link_delays_are_grouped_by_value() -> None:
    """Four distinct per-link delays: the breakpoints are their sums, and the solution's
    recorded u is the law evaluated with each link's own delayed sender state (checked at
    grid times against the recorded z, where the delay is a multiple of the grid step)."""
    law, delay, changes = CASES["27-per-link"]
    sc = _scenario(20, law, delay, 4.0, changes)
    tau = sc.law.tau
    A = sc.law.adjacency
    assert sorted({float(x) for x in tau[A > 0]}) == pytest.approx([0.2, 0.3, 0.4, 0.5])
    res = solve_reference(sc, model="z", coupling="sparse")
    dt = sc.output_dt
    for k in (60, 61, 80):  # t = 3.0, 3.05, 4.0 s: every t - tau_ij on the grid
        S = np.zeros((20, 5))
        for i, j in zip(*np.nonzero(A), strict=True):
            S[i] += A[i, j] * res.z[k - round(tau[i, j] / dt), j]
        u = sc.law.fleet_input(res.t[k], res.z[k], S, sc.transform)
        np.testing.assert_allclose(res.u[k], u, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("law, delay", [(22, None), (31, 0.5)], ids=["22", "31-tau0.5"])
def test_thousand_robots_run(law: int, delay: float | None) -> None:
    """N = 1,000 on a random graph of mean degree 4: the sparse solver runs, the arrays
    have the documented shapes, u is the law on the recorded z (no delay), and the pinned
    laws drive max |z1, z4, z5| down (Theorems 2 and 4)."""
    sc = _scenario(1000, law, delay, 6.0)
    assert sc.law.links == pytest.approx(4000, rel=0.01)
    res = solve_reference(sc, model="z")
    T = sc.time_grid().size
    assert res.z.shape == (T, 1000, 5) and res.u.shape == (T, 1000, 3)
    assert res.q.shape == (T, 1000, 5) and res.nu.shape == (T, 1000, 3)
    assert np.all(np.isfinite(res.z)) and np.all(np.isfinite(res.u))
    np.testing.assert_array_equal(res.z[0], sc.z0)
    if delay is None:
        k = T // 2
        u = sc.law.fleet_input(res.t[k], res.z[k], sc.law.neighbour_sum(res.z[k]),
                               sc.transform)
        np.testing.assert_allclose(res.u[k], u, rtol=1e-12, atol=1e-12)
    zq = np.abs(res.z[:, :, [0, 3, 4]]).max(axis=(1, 2))
    assert zq[-1] < zq[0]


def test_bench_reference_quick_rows() -> None:
    """The benchmark's rows carry the documented keys (values not asserted: no timing)."""
    rows = bench_reference(ns=(10, 50), quick=True, echo=False)
    assert [(r["n"], r["law"], r["tau_s"]) for r in rows] == [
        (10, 22, None), (10, 31, 0.5), (50, 22, None), (50, 31, 0.5)]
    for r in rows:
        assert {"n", "law", "tau_s", "links", "wall_s", "nfev", "passed"} <= set(r)
        assert r["links"] > 0 and r["nfev"] > 0 and isinstance(r["passed"], bool)


# --------------------------------------------------------------------------- graph, sparse


def _random_digraphs() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    out = [A1, A2, np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]),
           np.array([[0.0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]])]
    for _ in range(40):
        n = int(rng.integers(2, 9))
        A = (rng.random((n, n)) < rng.uniform(0.1, 0.6)) * rng.uniform(0.2, 1.0, (n, n))
        np.fill_diagonal(A, 0.0)
        if rng.random() < 0.3:
            A = np.triu(A) + np.triu(A).T
        out.append(A)
    return out


@pytest.mark.parametrize("k", range(44))
def test_graph_checks_agree_on_sparse_and_dense(k: int) -> None:
    """Section 2.1's checks and Lemma 1's w on a CSR matrix give the dense answers."""
    A = _random_digraphs()[k]
    S = sp.csr_matrix(A)
    assert has_spanning_tree(S) == has_spanning_tree(A)
    assert spanning_tree_roots(S) == spanning_tree_roots(A)
    assert is_strongly_connected(S) == is_strongly_connected(A)
    assert is_balanced(S) == is_balanced(A)
    assert is_bidirectional(S) == is_bidirectional(A)
    assert edges(S) == edges(A)
    assert reachable_from(S, 0) == reachable_from(A, 0)
    np.testing.assert_allclose(laplacian(S).toarray(), laplacian(A))
    np.testing.assert_allclose(in_degrees(S), A.sum(axis=1))
    np.testing.assert_allclose(out_degrees(S), A.sum(axis=0))
    if has_spanning_tree(A):
        np.testing.assert_allclose(left_eigenvector(S), left_eigenvector(A), atol=1e-12)
    for equation in (17, 22, 27, 31):
        dense = Law(equation=equation, adjacency=A, p=1, q=1, k=1)
        sparse = Law(equation=equation, adjacency=S, p=1, q=1, k=1)
        assert sparse.violations() == dense.violations()


def test_reachability_by_hand() -> None:
    """The chain 1 -> 2 -> 3 as CSR: robot 1 reaches all, robot 3 none (edges j -> i)."""
    S = sp.csr_matrix(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]))
    assert reachable_from(S, 0) == {0, 1, 2} and reachable_from(S, 2) == {2}
    assert spanning_tree_roots(S) == [0] and not is_strongly_connected(S)


@pytest.mark.parametrize("A, match", [
    (sp.csr_matrix(np.zeros((3, 4))), "square"),
    (sp.csr_matrix(np.zeros((1, 1))), "N >= 2"),
    (sp.csr_matrix(np.array([[0, -1.0], [1, 0]])), r"\[0\]\[1\] = -1.0 is negative"),
    (sp.csr_matrix(np.array([[0, 1.0], [1, 1.0]])), r"\[1\]\[1\] = 1.0: self-loops"),
    (sp.csr_matrix(np.array([[0, np.nan], [1, 0]])), "non-finite"),
])
def test_validate_sparse_adjacency_rejects(A: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        validate_adjacency(A)


def test_large_unbalanced_left_eigenvector_by_sparse_solve() -> None:
    """N = 800 > DENSE_LIMIT, a directed ring with extra forward chords and weights that
    break the balance: w^T L = 0, w^T 1 = 1, w > 0 (Lemma 1), equal to the dense answer."""
    n = 800
    rng = np.random.default_rng(1)
    i = np.r_[np.arange(n), np.arange(n)]
    j = np.r_[(np.arange(n) - 1) % n, (np.arange(n) - 7) % n]
    S = sp.csr_matrix((rng.uniform(0.2, 1.0, 2 * n), (i, j)), shape=(n, n))
    assert not is_balanced(S) and has_spanning_tree(S)
    w = left_eigenvector(S)
    assert abs(w.sum() - 1) < 1e-12 and np.all(w > 0)
    assert np.max(np.abs(laplacian(S).T @ w)) < 1e-12
    np.testing.assert_allclose(w, left_eigenvector(S.toarray()), rtol=1e-8, atol=1e-14)


def test_checks_of_a_large_sparse_graph_form_nothing_n_by_n() -> None:
    """A bidirectional ring of 50,000 robots: every check of Law (Assumption 2, pinning,
    delays) and the predicted consensus run in memory far below one dense N x N matrix
    (50,000^2 floats are 20 GB; the peak here must stay below 100 MB)."""
    n = 50_000
    i = np.r_[np.arange(n), np.arange(n)]
    j = np.r_[(np.arange(n) - 1) % n, (np.arange(n) + 1) % n]
    S = sp.csr_matrix((np.full(2 * n, 0.5), (i, j)), shape=(n, n))
    tracemalloc.start()
    try:
        law = Law(equation=31, adjacency=S, tau=0.5, p=1.0, q=1.0, k=1.0)
        assert law.violations() == []
        law27 = Law(equation=27, adjacency=S, tau=np.full(n, 0.25))
        assert law27.violations() == []
        c = law27.predicted_consensus(np.ones((n, 5)))
        assert c is not None and np.allclose(c, 1.0)
        assert Law(equation=17, adjacency=sp.triu(S, format="csr")).violations() != []
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100e6, peak


def test_sparse_law_equals_dense_law() -> None:
    """Law from a CSR matrix and a common / per-receiver / per-link delay: the same dense
    attributes, degrees, checks and predicted consensus as from the dense matrices."""
    tau_ij = np.array([[0, 0.3, 0.5, 0.8], [0.6, 0, 0.2, 0], [0.4, 0.7, 0, 0],
                       [0.2, 0, 0, 0]])
    for tau_dense, tau_given in ((np.full((4, 4), 0.5), 0.5),
                                 (np.repeat([[0.1], [0.2], [0.3], [0.4]], 4, axis=1),
                                  np.array([0.1, 0.2, 0.3, 0.4])),
                                 (tau_ij, sp.csr_matrix(tau_ij))):
        dense = Law(equation=27, adjacency=A2, tau=tau_dense)
        sparse = Law(equation=27, adjacency=sp.csr_matrix(A2), tau=tau_given)
        np.testing.assert_array_equal(sparse.adjacency, dense.adjacency)
        np.testing.assert_array_equal(sparse.tau, dense.tau)
        np.testing.assert_array_equal(sparse.degree, dense.degree)
        assert sparse.links == 8 and sparse.has_delay
        np.testing.assert_allclose(sparse.predicted_consensus(PAPER_Z0),
                                   dense.predicted_consensus(PAPER_Z0), atol=1e-15)
    msg = Law(equation=27, adjacency=sp.csr_matrix(A1)).violations()
    assert msg == Law(equation=27, adjacency=A1).violations()
    assert "a_12 = 0.0 but a_21 = 0.5" in msg[0]
    with pytest.raises(ValueError, match="delay"):
        Law(equation=27, adjacency=sp.csr_matrix(A2), tau=-0.5)
    with pytest.raises(ValueError, match="delay"):
        Law(equation=27, adjacency=sp.csr_matrix(A2), tau=np.ones(3))
    with pytest.raises(AttributeError):
        dense.equation = 31  # type: ignore[misc]


def test_unbalanced_message_stays_short_for_a_large_fleet() -> None:
    """A directed chain of 500 robots under (17): not balanced; the message names the first
    robots that differ, not 1,000 numbers."""
    n = 500
    S = sp.csr_matrix((np.ones(n - 1), (np.arange(1, n), np.arange(n - 1))), shape=(n, n))
    (msg,) = Law(equation=17, adjacency=S).violations()
    assert "not balanced" in msg and "robot 1: 0 in, 1 out" in msg and len(msg) < 400


# --------------------------------------------------------------------------- breakpoints


def _combinatorial(taus: list[float], t_end: float, order: int) -> set[float]:
    """The breakpoint sums as earlier versions enumerated them."""
    out = set()
    for r in range(1, order + 1):
        for combo in itertools.combinations_with_replacement(sorted(taus), r):
            if sum(combo) < t_end:
                out.add(float(sum(combo)))
    return out


@pytest.mark.parametrize("taus", [[0.5], [2.5], [0.3, 0.7], [0.2, 0.3, 0.5, 0.8]])
def test_breakpoints_contain_every_delay_sum(taus: list[float]) -> None:
    """Every sum of up to six delays below t_end is a cut, no segment is longer than the
    smallest delay, and 0 and t_end are the ends."""
    cuts = breakpoints(np.array(taus), 30.0)
    assert cuts[0] == 0.0 and cuts[-1] == 30.0
    assert max(np.diff(cuts)) <= min(taus) * (1 + 1e-9)
    for s in _combinatorial(taus, 30.0, 6):
        assert min(abs(np.array(cuts) - s)) < 1e-9


def test_breakpoints_stay_bounded_with_many_distinct_delays() -> None:
    """500 distinct delays: the order is lowered so that at most MAX_BREAKPOINT_SUMS sums
    are cut (the grid of min tau remains)."""
    taus = np.linspace(0.4, 0.6, 500)
    cuts = breakpoints(taus, 30.0)
    assert len(cuts) <= MAX_BREAKPOINT_SUMS + 30.0 / 0.4 + 2
    assert max(np.diff(cuts)) <= 0.4 * (1 + 1e-9)
    assert all(min(abs(np.array(cuts) - t)) < 1e-9 for t in taus[::50])
