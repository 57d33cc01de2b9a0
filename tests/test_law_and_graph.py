"""Graph theory (Section 2.1, Lemma 1, Eqs. 36-37), the laws (17), (22), (27), (31), their
closed loops (18), (23), (28), the assumption checks of Theorems 1-4, and the consensus
values the theorems predict (Eq. 20 and the delayed invariant)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from config_helpers import load_toml
from config_helpers import with_changes as _with
from independent import A1, A2, PAPER_Z0, Params, eq4_rhs, law_u
from nhfleet.agents.chained import Transform, chained_rhs
from nhfleet.agents.law import EQUATIONS, AssumptionError, Law, control_input
from nhfleet.net.config.scenario import ConfigError, parse_scenario
from nhfleet.net.graph import (
    edges,
    has_spanning_tree,
    is_balanced,
    is_bidirectional,
    is_strongly_connected,
    laplacian,
    left_eigenvector,
    reachable_from,
    spanning_tree_roots,
    validate_adjacency,
)
from scipy.integrate import simpson
from scipy.linalg import expm

from nhfleet.reference import solve_reference

TF = Transform(l_r=0.5, rho=1.0, gamma1=1.0, gamma2=1.0)
TF_ODD = Transform(l_r=0.4, rho=1.4, gamma1=0.6, gamma2=1.7)
PRM = {TF: Params(0.5, 1.0, 1.0, 1.0), TF_ODD: Params(0.4, 1.4, 0.6, 1.7)}

#: A directed chain 1 -> 2 -> 3 (robot 2 hears 1, robot 3 hears 2): spanning tree rooted at
#: robot 1, neither balanced nor strongly connected.
CHAIN = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
#: Two separate pairs {1, 2}, {3, 4}: symmetric but neither connected nor with a spanning tree.
TWO_PAIRS = np.array([[0.0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]])




# --------------------------------------------------------------------------- graph


@pytest.mark.parametrize("A", [A1, A2, CHAIN, TWO_PAIRS], ids=["A1", "A2", "chain", "pairs"])
def test_laplacian_is_in_degree_minus_adjacency(A: np.ndarray) -> None:
    """L = D - A with D = diag(sum_j a_ij) (Section 2.1): L 1 = 0, off-diagonal -a_ij."""
    L = laplacian(A)
    np.testing.assert_allclose(L @ np.ones(len(A)), 0, atol=1e-15)
    off = ~np.eye(len(A), dtype=bool)
    np.testing.assert_array_equal(L[off], -A[off])
    np.testing.assert_allclose(np.diag(L), A.sum(axis=1))


def test_laplacian_of_a_hand_example() -> None:
    """The chain 1 -> 2 -> 3 with weights 1 has L = [[0,0,0],[-1,1,0],[0,-1,1]]."""
    np.testing.assert_array_equal(laplacian(CHAIN), [[0, 0, 0], [-1, 1, 0], [0, -1, 1]])


def test_a1_satisfies_assumption_1() -> None:
    """A1 (Eq. 36) is balanced (row sums = column sums = (1, 1, 1, 0.5), ERRATA section 6)
    and has a spanning tree; it is directed (not bidirectional)."""
    np.testing.assert_allclose(A1.sum(axis=1), [1, 1, 1, 0.5])
    np.testing.assert_allclose(A1.sum(axis=0), [1, 1, 1, 0.5])
    assert is_balanced(A1)
    np.testing.assert_allclose(np.ones(4) @ laplacian(A1), 0, atol=1e-15)  # 1^T L = 0
    assert has_spanning_tree(A1)
    assert is_strongly_connected(A1)
    assert spanning_tree_roots(A1) == [0, 1, 2, 3]
    assert not is_bidirectional(A1)


def test_a2_satisfies_assumption_2() -> None:
    """A2 (Eq. 37) is symmetric, hence bidirectional and balanced, and strongly connected."""
    np.testing.assert_array_equal(A2, A2.T)
    assert is_bidirectional(A2)
    assert is_strongly_connected(A2)
    assert is_balanced(A2)


def test_connectivity_of_simple_graphs() -> None:
    """Edges follow the paper's convention a_ij > 0 iff (j, i) in E (j sends to i)."""
    assert edges(CHAIN) == [(0, 1), (1, 2)]
    assert reachable_from(CHAIN, 0) == {0, 1, 2}
    assert reachable_from(CHAIN, 2) == {2}
    assert spanning_tree_roots(CHAIN) == [0]
    assert has_spanning_tree(CHAIN) and not is_strongly_connected(CHAIN)
    assert not is_balanced(CHAIN)
    assert not has_spanning_tree(TWO_PAIRS) and is_bidirectional(TWO_PAIRS)


@pytest.mark.parametrize(
    "A, match",
    [
        (np.zeros((3, 4)), "square"),
        (np.zeros((1, 1)), "N >= 2"),
        (np.array([[0, -1.0], [1, 0]]), "negative"),
        (np.array([[1.0, 1], [1, 0]]), "self-loop"),
        (np.array([[0, np.nan], [1, 0]]), "non-finite"),
    ],
)
def test_validate_adjacency_rejects(A: np.ndarray, match: str) -> None:
    """Section 2.1: N >= 2, weights >= 0, no self-loops."""
    with pytest.raises(ValueError, match=match):
        validate_adjacency(A)


def test_left_eigenvector_of_balanced_graph_is_uniform() -> None:
    """Lemma 1 with a balanced graph: w = 1/N, so Eq. (20) gives the plain averages."""
    np.testing.assert_allclose(left_eigenvector(A1), np.full(4, 0.25), atol=1e-14)
    np.testing.assert_allclose(left_eigenvector(A2), np.full(4, 0.25), atol=1e-14)


@pytest.mark.parametrize("A", [CHAIN, np.array([[0, 2.0, 0], [0, 0, 1], [1, 0, 0]])],
                         ids=["chain", "unbalanced-cycle"])
def test_left_eigenvector_matches_lemma_1(A: np.ndarray) -> None:
    """w^T L = 0, w^T 1 = 1 and exp(-L t) -> 1 w^T (Lemma 1); for the chain w = e_1."""
    w = left_eigenvector(A)
    L = laplacian(A)
    np.testing.assert_allclose(w @ L, 0, atol=1e-14)
    assert w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(expm(-L * 80.0), np.outer(np.ones(len(A)), w), atol=1e-12)
    if A is CHAIN:
        np.testing.assert_allclose(w, [1, 0, 0], atol=1e-14)


def test_left_eigenvector_needs_spanning_tree() -> None:
    with pytest.raises(ValueError, match="spanning tree"):
        left_eigenvector(TWO_PAIRS)


# --------------------------------------------------------------------------- the laws


def _random_fleet(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(-3, 3, (n, 5)), rng.uniform(-3, 3, (n, 5))


@pytest.mark.parametrize("tf", [TF, TF_ODD], ids=["paper", "odd"])
@pytest.mark.parametrize("A, pinned", [(A1, False), (A1, True), (A2, False), (A2, True)],
                         ids=["17", "22", "27", "31"])
def test_closed_loop_is_the_consensus_system(tf: Transform, A: np.ndarray, pinned: bool) -> None:
    """The law substituted into (4) gives (18) / (23) / (28): lines 1, 4, 5 of
    ``chained_rhs(z, control_input(...))`` are ``-sum_j a_ij (z_iq - z_jq(t - tau)) - p_i z_iq``
    (the cancelling terms of Remark 5 remove everything else), and lines 2, 3 are those of
    Eq. (4) with the law's u1. ``Zd`` stands for the neighbours' delayed states."""
    rng = np.random.default_rng(17 if not pinned else 22)
    n = len(A)
    prm = PRM[tf]
    for _ in range(50):
        Z, Zd = _random_fleet(rng, n)
        if A is A1:  # no delay: the neighbours' values are current
            Zd = Z
        t = rng.uniform(0, 30)
        gains = rng.uniform(0, 2, (3, n)) if pinned else np.zeros((3, n))
        u = control_input(t, Z, A @ Zd, A.sum(axis=1), *gains, tf)
        np.testing.assert_allclose(u, law_u(t, Z, Zd, A, *gains, prm), rtol=1e-12, atol=1e-12)
        dz = chained_rhs(Z, u, t, tf)
        for c, g in zip((0, 3, 4), gains, strict=True):
            consensus = -np.array([sum(A[i, j] * (Z[i, c] - Zd[j, c]) for j in range(n))
                                   for i in range(n)]) - g * Z[:, c]
            np.testing.assert_allclose(dz[:, c], consensus, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(dz, eq4_rhs(Z, u, t, prm), rtol=1e-12, atol=1e-12)


def test_law_fleet_input_uses_graph_and_gains() -> None:
    """``Law.fleet_input`` with ``Law.neighbour_sum`` is the law (22) on the law's own graph."""
    rng = np.random.default_rng(5)
    p, q, k = rng.uniform(0, 1, (3, 4))
    law = Law(equation=22, adjacency=A1, p=p, q=q, k=k)
    Z = rng.uniform(-2, 2, (4, 5))
    u = law.fleet_input(1.3, Z, law.neighbour_sum(Z), TF)
    np.testing.assert_allclose(u, law_u(1.3, Z, Z, A1, p, q, k, PRM[TF]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(law.laplacian(), laplacian(A1))
    np.testing.assert_allclose(law.degree, A1.sum(axis=1))


def test_law_rejects_malformed_parameters() -> None:
    with pytest.raises(ValueError, match="17, 22, 27, 31"):
        Law(equation=18, adjacency=A1)
    with pytest.raises(ValueError, match="negative"):
        Law(equation=22, adjacency=A1, p=[-1.0, 0, 0, 0])
    with pytest.raises(ValueError, match="delay"):
        Law(equation=27, adjacency=A2, tau=-np.ones((4, 4)))
    with pytest.raises(ValueError, match="one entry per robot"):
        Law(equation=22, adjacency=A1, p=[1.0, 0.0])


def test_equations_table_names_the_theorems() -> None:
    """(17) -> Theorem 1, (22) -> Theorem 2, (27) -> Theorem 3, (31) -> Theorem 4."""
    assert {e: EQUATIONS[e].theorem for e in EQUATIONS} == {
        17: "Theorem 1", 22: "Theorem 2", 27: "Theorem 3", 31: "Theorem 4"}
    assert Law(equation=31, adjacency=A2, p=1, q=1, k=1).theorem == "Theorem 4"


# --------------------------------------------------------------------------- assumptions




UNBALANCED_A1 = (A1 + np.array([[0, 0, 1.0, 0], [0] * 4, [0] * 4, [0] * 4])).tolist()

REFUSALS = [
    pytest.param("paper-case1-eq17", {"graph__adjacency_per_s": UNBALANCED_A1},
                 ["Theorem 1", "Assumption 1", "not balanced"], id="17-unbalanced"),
    pytest.param("paper-case1-eq17", {"graph__adjacency_per_s": CHAIN.tolist(),
                                      "initial__z": PAPER_Z0[:3].tolist()},
                 ["Theorem 1", "Assumption 1", "not balanced"], id="17-chain"),
    pytest.param("paper-case1-eq17", {"graph__adjacency_per_s": TWO_PAIRS.tolist()},
                 ["Theorem 1", "spanning tree"], id="17-no-spanning-tree"),
    pytest.param("paper-case1-eq22", {"graph__adjacency_per_s": UNBALANCED_A1},
                 ["Theorem 2", "Assumption 1", "not balanced"], id="22-unbalanced"),
    pytest.param("paper-case1-eq22", {"law__p_per_s": [0.0] * 4},
                 ["Theorem 2", "p_per_s", "> 0"], id="22-zero-p"),
    pytest.param("paper-case1-eq22", {"law__p_per_s": None, "law__q_per_s": None,
                                      "law__k_per_s": None},
                 ["Theorem 2", "p_per_s", "q_per_s", "k_per_s"], id="22-no-pinning"),
    pytest.param("case2-eq27-tau0.5", {"graph__adjacency_per_s": A1.tolist()},
                 ["Theorem 3", "Assumption 2", "not bidirectional"], id="27-directed"),
    pytest.param("case2-eq27-tau0.5", {"graph__adjacency_per_s": TWO_PAIRS.tolist()},
                 ["Theorem 3", "Assumption 2", "not strongly connected"], id="27-disconnected"),
    pytest.param("paper-case2-eq31-tau0.5", {"graph__adjacency_per_s": A1.tolist()},
                 ["Theorem 4", "Assumption 2", "not bidirectional"], id="31-directed"),
    pytest.param("paper-case2-eq31-tau0.5", {"law__k_per_s": [0.0] * 4},
                 ["Theorem 4", "k_per_s"], id="31-zero-k"),
    pytest.param("paper-case1-eq17", {"delay__tau_s": 0.5},
                 ["Theorem 1", "delay", "law 27"], id="17-with-delay"),
    pytest.param("paper-case1-eq17", {"law__p_per_s": 0.5},
                 ["law (17)", "p_per_s", "law 22"], id="17-with-pinning"),
]


@pytest.mark.parametrize("config, changes, words", REFUSALS)
def test_broken_assumption_is_refused_with_theorem_and_property(
    config: str, changes: dict[str, Any], words: list[str]
) -> None:
    """Each law checks its theorem's assumption (Assumption 1 for 17/22, Assumption 2 for
    27/31, sum of gains > 0 for 22/31) and the refusal names the theorem and property."""
    data = _with(load_toml(config), **changes)
    with pytest.raises(ConfigError) as info:
        parse_scenario(data, source=config)
    message = str(info.value)
    for word in words:
        assert word in message, f"{word!r} not in: {message}"
    assert "enforce_assumptions = false" in message


@pytest.mark.parametrize("config, changes, words", REFUSALS[:1] + REFUSALS[4:5] + REFUSALS[6:7])
def test_unproven_configuration_runs_when_allowed(
    config: str, changes: dict[str, Any], words: list[str]
) -> None:
    """``law.enforce_assumptions = false`` or ``allow_unproven=True`` accepts the scenario,
    records the violations, and the reference solver runs it."""
    data = _with(load_toml(config), scenario__duration_s=2.0, **changes)
    sc = parse_scenario(_with(data, law__enforce_assumptions=False), source=config)
    assert not sc.enforce_assumptions
    assert sc.law.violations() and sc.raw["law"]["assumption_violations"]
    assert words[0] in " ".join(sc.law.violations())
    sc2 = parse_scenario(data, source=config, allow_unproven=True)
    assert sc2.law.violations() == sc.law.violations()
    with pytest.raises(AssumptionError, match=words[0]):
        sc2.law.require_assumptions()
    res = solve_reference(sc2, model="z")
    assert res.z.shape == (201, 4, 5) and np.all(np.isfinite(res.z))


def test_shipped_paper_configs_satisfy_their_theorems() -> None:
    for name in ("paper-case1-eq17", "paper-case1-eq22", "paper-case2-eq31-tau0.5",
                 "paper-case2-eq31-tau2.5", "case2-eq27-tau0.5"):
        sc = parse_scenario(load_toml(name), source=name)
        assert sc.enforce_assumptions and sc.law.violations() == []


# --------------------------------------------------------------------------- predicted consensus


def test_predicted_consensus_without_delay_is_eq_20() -> None:
    """Law (17) on A1: c = w^T Z_q(0) with w = 1/N, the printed initial z: c1 = 0.05,
    c4 = 1.525, c5 = 0.425 (ERRATA section 7). Pinned laws (22), (31): zero."""
    law = Law(equation=17, adjacency=A1)
    np.testing.assert_allclose(law.predicted_consensus(PAPER_Z0), [0.05, 1.525, 0.425],
                               atol=1e-14)
    np.testing.assert_allclose(PAPER_Z0[:, [0, 3, 4]].mean(axis=0), [0.05, 1.525, 0.425],
                               atol=1e-14)
    chain = Law(equation=17, adjacency=CHAIN)
    np.testing.assert_allclose(chain.predicted_consensus(PAPER_Z0[:3]), PAPER_Z0[0, [0, 3, 4]])
    assert Law(equation=17, adjacency=TWO_PAIRS).predicted_consensus(PAPER_Z0) is None
    assert not np.any(Law(equation=22, adjacency=A1, p=1, q=1, k=1).predicted_consensus(PAPER_Z0))
    assert not np.any(Law(equation=31, adjacency=A2, p=1, q=1, k=1,
                          tau=np.full((4, 4), 0.5)).predicted_consensus(PAPER_Z0))


def delayed_invariant_limit(A: np.ndarray, tau: np.ndarray, Z0: np.ndarray) -> np.ndarray:
    """Consensus of (28) with the constant history z_j(s) = z_j(0), s <= 0, derived here:

    along (28) on a balanced graph,
    d/dt [sum_i z_i + sum_ij a_ij int_{t - tau_ij}^t z_j]
    = -sum_ij a_ij z_i(t) + sum_ij a_ij z_j(t) = sum_j (colsum_j - rowsum_j) z_j = 0,
    so N c + sum_ij a_ij tau_ij c = sum_j z_j(0) + sum_ij a_ij tau_ij z_j(0)."""
    at = A * tau
    total = Z0.sum(axis=0) + np.einsum("ij,jc->c", at, Z0)
    return total / (len(A) + at.sum())


def _delayed_scenario(tau_ij: np.ndarray, duration: float, dt: float) -> Any:
    data = load_toml("case2-eq27-tau0.5")
    data["delay"] = {"tau_ij_s": tau_ij.tolist()}
    data["scenario"]["duration_s"] = duration
    data["scenario"]["output_dt_s"] = dt
    return parse_scenario(data, source="per-link")


#: Per-link delays on A2 (multiples of 0.1 s, different in each direction).
TAU_IJ = np.array([[0, 0.3, 0.5, 0.8], [0.6, 0, 0.2, 0], [0.4, 0.7, 0, 0], [0.2, 0, 0, 0]])


def test_predicted_consensus_with_delays_matches_invariant() -> None:
    """Law (27) with per-link delays tau_ij on A2: ``Law.predicted_consensus`` equals the
    limit derived independently (:func:`delayed_invariant_limit`), and the quantity derived
    there is conserved along the reference solution (Simpson's rule on the 0.01 s grid)."""
    sc = _delayed_scenario(TAU_IJ, 12.0, 0.01)
    law = sc.law
    np.testing.assert_array_equal(law.tau, TAU_IJ)
    expected = delayed_invariant_limit(A2, TAU_IJ, PAPER_Z0[:, [0, 3, 4]])
    np.testing.assert_allclose(law.predicted_consensus(PAPER_Z0), expected, atol=1e-14)
    # the plain average is not the limit: delays weight the robots differently
    assert np.max(np.abs(expected - PAPER_Z0[:, [0, 3, 4]].mean(axis=0))) > 1e-2
    res = solve_reference(sc, model="z")
    Zq = res.z[:, :, [0, 3, 4]]
    for t_check in (0.0, 0.5, 3.0, 7.5, 12.0):
        n = round(t_check / 0.01)
        total = Zq[n].sum(axis=0)
        for i, j in zip(*np.nonzero(A2), strict=True):
            m = round(float(TAU_IJ[i, j]) / 0.01)
            # history: z_j(s) = z_j(0) for s < 0
            window = np.concatenate([np.repeat(Zq[:1, j], max(0, m - n), axis=0),
                                     Zq[max(0, n - m): n + 1, j]])
            total += A2[i, j] * simpson(window, dx=0.01, axis=0)
        np.testing.assert_allclose(total / (4 + (A2 * TAU_IJ).sum()), expected, atol=1e-8)


def test_delayed_consensus_reached_by_long_run() -> None:
    """A 60 s run of law (27) with the per-link delays reaches the predicted limit: the
    formula is checked against the dynamics, not only against its own derivation."""
    sc = _delayed_scenario(TAU_IJ, 60.0, 0.05)
    expected = delayed_invariant_limit(A2, TAU_IJ, PAPER_Z0[:, [0, 3, 4]])
    zf = solve_reference(sc, model="z").z[-1][:, [0, 3, 4]]
    np.testing.assert_allclose(zf, np.broadcast_to(expected, zf.shape), atol=1e-8)


def test_predicted_consensus_for_common_delay_reduces_to_weights() -> None:
    """With a common delay tau the weights are 1 + tau * (out-degree of j); tau -> 0 gives
    Eq. (20) with w = 1/N."""
    law0 = Law(equation=27, adjacency=A2)
    np.testing.assert_allclose(law0.predicted_consensus(PAPER_Z0),
                               PAPER_Z0[:, [0, 3, 4]].mean(axis=0), atol=1e-14)
    law = Law(equation=27, adjacency=A2, tau=np.full((4, 4), 0.5))
    weight = 1 + 0.5 * A2.sum(axis=0)
    np.testing.assert_allclose(law.predicted_consensus(PAPER_Z0),
                               weight @ PAPER_Z0[:, [0, 3, 4]] / weight.sum(), atol=1e-14)
