"""``nhfleet scenario`` (nhfleet.generate): every law with every graph kind that can meet
its theorem's assumption (Assumption 1 for (17)/(22), Assumption 2 for (27)/(31), pinning
for (22)/(31)) gives a scenario that loads and has no violation; the impossible requests
are refused with the reason and exit status 2; the output is reproducible from the seed;
large fleets are written as an edge list and load without any N x N matrix; and a
reference run of a generated scenario converges as its theorem says (Eq. 20, Theorems
2-4 and the delayed invariant of law (27))."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from nhfleet.agents.chained import singular_margins
from nhfleet.agents.law import EQUATIONS, Law
from nhfleet.net.config.scenario import load_scenario, parse_scenario
from nhfleet.net.graph import is_balanced, is_bidirectional, is_strongly_connected

from nhfleet.cli import main
from nhfleet.generate import (
    COMPLETE_MAX,
    DENSE_MAX,
    GRAPHS,
    MIN_MARGIN,
    GenerateError,
    generate,
    generate_data,
)
from nhfleet.reference import solve_reference

#: What each law can be given: every kind except a directed star or line under Assumption 1.
POSSIBLE = [(law, kind) for law in sorted(EQUATIONS) for kind in GRAPHS
            if not (EQUATIONS[law].assumption == 1 and kind in ("star", "line"))]


def _delay(law: int) -> float | None:
    return 0.5 if EQUATIONS[law].delays else None


@pytest.mark.parametrize("n", [12, 45], ids=["dense", "edges"])
@pytest.mark.parametrize("law, kind", POSSIBLE, ids=[f"{law}-{k}" for law, k in POSSIBLE])
def test_generated_scenario_meets_its_theorem(law: int, kind: str, n: int) -> None:
    """Loads with parse_scenario, no assumption violation, the graph has the property of
    its assumption (checked here again with nhfleet.net.graph), gains and delays as the law has
    them, a dense matrix up to DENSE_MAX robots and an edge list above."""
    data = generate_data(n, kind, law=law, delay=_delay(law), seed=7)
    sc = parse_scenario(data, source=f"{kind}-{law}")
    assert sc.n == n and sc.law.equation == law
    assert sc.law.violations() == [] and sc.violations() == []
    A = sc.law.adjacency_sparse
    spec = EQUATIONS[law]
    if spec.assumption == 1:
        assert is_balanced(A) and is_strongly_connected(A)
    else:
        assert is_bidirectional(A) and is_strongly_connected(A)
    assert np.mean(sc.law.degree) == pytest.approx(1.0)  # weights 1 / mean in-degree
    if spec.pinning:
        assert sc.law.p.sum() > 0 and sc.law.q.sum() > 0 and sc.law.k.sum() > 0
    else:
        assert not np.any(sc.law.p) and "p_per_s" not in data["law"]
    assert sc.law.has_delay == spec.delays
    if spec.delays:
        np.testing.assert_array_equal(sc.law.tau_sparse.data, 0.5)
    assert ("adjacency_per_s" in data["graph"]) == (n <= DENSE_MAX)
    assert ("edges" in data["graph"]) == (n > DENSE_MAX)


def test_initial_state_is_regular_and_bounded() -> None:
    """|z(0)| <= 1 and both singular margins of (3) >= MIN_MARGIN for every robot."""
    sc = parse_scenario(generate_data(300, "random", law=22, seed=11), source="z0")
    assert np.max(np.abs(sc.z0)) <= 1.0
    m1, m2 = singular_margins(sc.q0)
    assert np.all(m1 >= MIN_MARGIN) and np.all(m2 >= MIN_MARGIN)


@pytest.mark.parametrize("formation", ["circle", "line", "grid"])
def test_formation_offsets_are_spaced(formation: str) -> None:
    """Section 4 offsets: N distinct slots, nearest neighbours 1..3 m apart; the initial z is
    the barred one (34), so the robots start within a few metres of their slots."""
    n = 9
    sc = parse_scenario(generate_data(n, "ring", law=22, formation=formation), source="f")
    off = sc.offsets
    assert off is not None and off.shape == (n, 2)
    d = np.linalg.norm(off[:, None] - off[None], axis=-1) + np.eye(n) * 1e9
    assert np.all((d.min(axis=1) >= 1.0) & (d.min(axis=1) <= 3.0))
    assert np.max(np.linalg.norm(sc.q0[:, :2] - off, axis=1)) < 3.0


REFUSALS = [
    pytest.param(dict(robots=8, graph="star", law=17),
                 ["Theorem 1", "Assumption 1", "not balanced", "bidirectional", "--law 27"],
                 id="star-17"),
    pytest.param(dict(robots=8, graph="star", law=22),
                 ["Theorem 2", "not balanced", "--law 31"], id="star-22"),
    pytest.param(dict(robots=8, graph="line", law=17),
                 ["Theorem 1", "not balanced", "bidirectional"], id="line-17"),
    pytest.param(dict(robots=8, graph="line", law=22), ["Theorem 2", "--law 31"],
                 id="line-22"),
    pytest.param(dict(robots=8, graph="ring", law=17, delay=0.5),
                 ["Theorem 1", "no communication delay", "--law 27"], id="delay-17"),
    pytest.param(dict(robots=8, graph="ring", law=22, delay=0.5),
                 ["Theorem 2", "no communication delay", "--law 31"], id="delay-22"),
    pytest.param(dict(robots=8, graph="ring", law=27, delay=-1.0), ["--delay", "positive"],
                 id="negative-delay"),
    pytest.param(dict(robots=1, graph="ring", law=22), ["--robots", ">= 2"], id="one-robot"),
    pytest.param(dict(robots=COMPLETE_MAX + 1, graph="complete", law=22),
                 ["complete", "links", "random"], id="complete-too-large"),
    pytest.param(dict(robots=10, graph="random", law=27, degree=1),
                 ["connected", "N - 1", "--degree 2"], id="random-too-sparse"),
    pytest.param(dict(robots=10, graph="random", law=22, degree=10),
                 ["--degree", "1..9"], id="random-too-dense"),
    pytest.param(dict(robots=10, graph="ring-chords", law=31, degree=3),
                 ["even --degree", "Assumption 2"], id="chords-odd"),
    pytest.param(dict(robots=10, graph="ring-chords", law=22, degree=1),
                 ["at least one chord"], id="chords-none"),
    pytest.param(dict(robots=10, graph="ring", law=22, degree=3),
                 ["--degree applies to"], id="degree-for-ring"),
]


@pytest.mark.parametrize("kwargs, words", REFUSALS)
def test_impossible_requests_are_refused(kwargs: dict[str, Any], words: list[str]) -> None:
    """A combination that cannot meet the law's assumption (or a bad parameter) raises
    GenerateError whose message says why and what to use instead."""
    robots, graph = kwargs.pop("robots"), kwargs.pop("graph")
    with pytest.raises(GenerateError) as info:
        generate_data(robots, graph, **kwargs)
    for word in words:
        assert word in str(info.value), f"{word!r} not in: {info.value}"


def test_cli_refusal_exits_2_and_writes_nothing(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "star.toml"
    assert main(["scenario", "--robots", "6", "--graph", "star", "--law", "17",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot generate" in err and "balanced only if" in err and "--law 27" in err
    assert not out.exists()
    assert main(["scenario", "--robots", "6", "--graph", "ring", "--law", "22",
                 "--delay", "0.5", "--out", str(out)]) == 2
    assert "--law 31" in capsys.readouterr().err and not out.exists()


def test_cli_writes_a_commented_file_that_loads(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``nhfleet scenario ... --out FILE``: a commented TOML file that load_scenario reads;
    its mapping is generate_data's, and it names the command, the theorem and why the
    graph meets the assumption."""
    out = tmp_path / "sub" / "fleet.toml"
    argv = ["scenario", "--robots", "10", "--graph", "ring-chords", "--degree", "4",
            "--law", "31", "--delay", "0.25", "--formation", "grid", "--seed", "3",
            "--duration", "12", "--out", str(out)]
    assert main(argv) == 0
    assert str(out) in capsys.readouterr().out
    text = out.read_text()
    assert text.startswith("# Generated by: nhfleet scenario --robots 10 --graph ring-chords")
    assert "Theorem 4" in text and "Assumption 2" in text and "# Graph: a symmetric" in text
    sc = load_scenario(out)
    assert sc.n == 10 and sc.law.equation == 31 and sc.duration == 12.0
    assert sc.law.violations() == [] and sc.offsets is not None
    np.testing.assert_array_equal(sc.law.tau_sparse.data, 0.25)
    expected = generate_data(10, "ring-chords", degree=4, law=31, delay=0.25,
                             formation="grid", seed=3, duration=12.0)
    assert tomllib.loads(text) == expected


@pytest.mark.parametrize("n", [12, 60])
def test_text_and_mapping_agree(n: int) -> None:
    """``tomllib.loads(generate(...)) == generate_data(...)``, dense and edge-list forms."""
    kwargs: dict[str, Any] = dict(law=22, degree=3, seed=5)
    assert tomllib.loads(generate(n, "random", **kwargs)) == generate_data(n, "random",
                                                                           **kwargs)


def test_reproducible_from_seed() -> None:
    """The same seed gives the same file; another seed another graph and initial state."""
    a = generate(40, "random", law=27, delay=0.5, seed=2)
    assert generate(40, "random", law=27, delay=0.5, seed=2) == a
    b = generate_data(40, "random", law=27, delay=0.5, seed=3)
    da = tomllib.loads(a)
    assert da["graph"]["edges"] != b["graph"]["edges"]
    assert da["initial"]["z"] != b["initial"]["z"]
    assert da["scenario"]["seed"] == 2 and b["scenario"]["seed"] == 3


def test_large_fleet_loads_without_a_dense_matrix(monkeypatch: pytest.MonkeyPatch) -> None:
    """An edge-list scenario of 2,000 robots: the graph is [graph] robots + edges, loading
    it, checking its theorem and a short reference run never build ``Law.adjacency`` or
    ``Law.tau`` (they are made to fail here), and the resolved configuration written to
    summary.json grows with the links (tau_s as given, no N x N tau_ij_s)."""
    n = 2000
    data = generate_data(n, "random", law=31, delay=0.5, seed=4, duration=1.0)
    assert set(data["graph"]) == {"robots", "edges"}

    def dense(self: Law) -> None:
        raise AssertionError("a dense N x N matrix was built")

    monkeypatch.setattr(Law, "adjacency", property(dense))
    monkeypatch.setattr(Law, "tau", property(dense))
    sc = parse_scenario(data, source="large")
    assert sc.law.violations() == [] and sc.law.links == len(data["graph"]["edges"])
    assert sc.raw["delay"] == {"tau_s": 0.5, "history": "constant"}
    assert "adjacency_per_s" not in sc.raw["graph"]
    size = len(json.dumps(sc.raw))
    assert size < 200 * (n + sc.law.links)  # linear, far below N^2 = 4e6 numbers
    res = solve_reference(sc, model="z")
    assert res.z.shape == (sc.time_grid().size, n, 5) and np.all(np.isfinite(res.z))


def test_edge_list_scenario_with_per_robot_delays_records_them_as_given() -> None:
    """``tau_i_s`` with an edge list: one delay per receiver on its links, recorded as the N
    values given; a dense ``tau_ij_s`` with an edge list is recorded per edge."""
    data = generate_data(40, "ring", law=27, delay=0.5, seed=1)
    tau_i = np.round(np.linspace(0.2, 0.6, 40), 3)
    data["delay"] = {"tau_i_s": tau_i.tolist()}
    sc = parse_scenario(data, source="tau_i")
    A = sc.law.adjacency_sparse
    rows = np.repeat(np.arange(40), np.diff(A.indptr))
    np.testing.assert_array_equal(sc.law.tau_sparse.data, tau_i[rows])
    assert sc.raw["delay"]["tau_i_s"] == tau_i.tolist()
    tau_ij = np.full((40, 40), 0.3)
    data["delay"] = {"tau_ij_s": tau_ij.tolist()}
    sc2 = parse_scenario(data, source="tau_ij")
    assert sc2.raw["delay"]["tau_per_edge_s"] == [0.3] * len(data["graph"]["edges"])
    assert "tau_ij_s" not in sc2.raw["delay"]


def _run(law: int, kind: str, tau: float | None, duration: float = 60.0) -> tuple[Any, Any]:
    data = generate_data(8, kind, law=law, delay=tau, seed=3, duration=duration)
    data["scenario"]["output_dt_s"] = 0.1
    sc = parse_scenario(data, source=f"{kind}-{law}")
    return sc, solve_reference(sc, model="z")


@pytest.mark.parametrize("law, kind, tau", [(22, "ring", None), (31, "star", 0.5)],
                         ids=["22-ring", "31-star-tau0.5"])
def test_pinned_law_on_generated_graph_converges_to_zero(law: int, kind: str,
                                                         tau: float | None) -> None:
    """Theorems 2 and 4: z1, z4, z5 -> 0 (below 1 % of the start by 60 s, and decreasing
    over the last 20 s), and z2, z3 too (Lemma 4 with the pinned limits)."""
    _, res = _run(law, kind, tau)
    zq = np.abs(res.z[:, :, [0, 3, 4]]).max(axis=(1, 2))
    assert zq[-1] < 0.01 * zq[0]
    assert zq[-1] < zq[-201] < zq[-401]
    assert np.abs(res.z[-1][:, 1:3]).max() < 0.01


def test_law_17_on_generated_graph_reaches_eq_20() -> None:
    """Theorem 1 on the generated (balanced, directed) ring: consensus on w^T z(0) with
    w = 1/N (Eq. 20), and z2, z3 agree across robots."""
    sc, res = _run(17, "ring", None)
    c = sc.law.predicted_consensus(sc.z0)
    np.testing.assert_allclose(c, sc.z0[:, [0, 3, 4]].mean(axis=0), atol=1e-14)
    assert np.abs(res.z[-1][:, [0, 3, 4]] - c).max() < 1e-6
    assert np.ptp(res.z[-1][:, 1:3], axis=0).max() < 1e-6


def test_law_27_on_generated_graph_reaches_the_delayed_invariant() -> None:
    """Theorem 3 with the common delay of the generated file: the consensus is the invariant
    of ``Law.predicted_consensus``, not the plain average."""
    sc, res = _run(27, "ring-chords", 0.5, duration=30.0)
    c = sc.law.predicted_consensus(sc.z0)
    assert np.abs(res.z[-1][:, [0, 3, 4]] - c).max() < 1e-7


def test_every_robot_pair_is_distinct_in_edge_list() -> None:
    """The edge list names each link once (the loader refuses duplicates)."""
    data = generate_data(50, "random", law=22, degree=6, seed=9)
    pairs = [(i, j) for i, j, _ in data["graph"]["edges"]]
    assert len(set(pairs)) == len(pairs)
    assert all(i != j for i, j in pairs)
