"""Scenario files: every shipped config loads and says what the paper says (Section 5,
Eqs. 36-37, ERRATA section 6); malformed fields give a ConfigError naming the field;
an initial state given as q is the same scenario as the same state given as z (Eq. 3)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from config_helpers import CONFIGS, load_toml
from config_helpers import with_changes as _with
from independent import A1, A2, PAPER_Z0, Params, eq3_z
from nhfleet.agents.chained import Transform, z_to_q
from nhfleet.net.config.scenario import KNOWN_TABLES, ConfigError, load_scenario, parse_scenario

ALL_CONFIGS = sorted(CONFIGS.glob("*.toml"))
PAPER = {  # name: (equation, adjacency, pinning gain, common delay)
    "paper-case1-eq17": (17, A1, 0.0, 0.0),
    "paper-case1-eq22": (22, A1, 0.5, 0.0),
    "paper-case2-eq31-tau0.5": (31, A2, 1.5, 0.5),
    "paper-case2-eq31-tau2.5": (31, A2, 1.5, 2.5),
    "case2-eq27-tau0.5": (27, A2, 0.0, 0.5),
}




def test_the_required_configs_are_shipped() -> None:
    names = {p.stem for p in ALL_CONFIGS}
    assert set(PAPER) <= names
    assert any("formation" in n for n in names)


@pytest.mark.parametrize("path", ALL_CONFIGS, ids=[p.stem for p in ALL_CONFIGS])
def test_every_shipped_config_loads(path: Path) -> None:
    """Each file validates; its z0 and q0 are related by Eq. (3) ((34) with offsets),
    checked with the independent formula; the initial state is regular; the grid is uniform."""
    sc = load_scenario(path)
    tf = sc.transform
    prm = Params(tf.l_r, tf.rho, tf.gamma1, tf.gamma2)
    assert sc.z0.shape == sc.q0.shape == (sc.n, 5)
    np.testing.assert_allclose(eq3_z(sc.q0, 0.0, prm, sc.offsets), sc.z0, rtol=1e-12,
                               atol=1e-12)
    b1, b2 = sc.q0[:, 3], sc.q0[:, 4]
    assert np.all(np.abs(np.sin(b2 - b1)) > sc.min_singular_margin)
    assert np.all(np.abs(np.sin(b1) * np.sin(b2)) > sc.min_singular_margin)
    grid = sc.time_grid()
    assert grid[0] == 0.0 and grid[-1] == pytest.approx(sc.duration, abs=1e-12)
    np.testing.assert_allclose(np.diff(grid), sc.output_dt, rtol=1e-9)
    assert sc.law.violations() == []
    assert sc.source == str(path)


@pytest.mark.parametrize("name", list(PAPER))
def test_paper_configs_are_the_papers_cases(name: str) -> None:
    """Section 5: the printed initial z, A1 (36) / A2 (37), rho = 1, gamma = 1 (ERRATA
    section 6), 30 s, Case 1 pinning p1 = q2 = k3 = 0.5, Case 2 p1 = q2 = k3 = 1.5, delays."""
    equation, A, gain, tau = PAPER[name]
    sc = load_scenario(CONFIGS / f"{name}.toml")
    assert sc.law.equation == equation
    np.testing.assert_array_equal(sc.law.adjacency, A)
    np.testing.assert_array_equal(sc.z0, PAPER_Z0)
    assert sc.transform == Transform(l_r=sc.transform.l_r, rho=1.0, gamma1=1.0, gamma2=1.0)
    assert sc.duration == 30.0
    pinned = np.array([gain, 0, 0, 0])
    np.testing.assert_array_equal(sc.law.p, pinned)
    np.testing.assert_array_equal(sc.law.q, np.roll(pinned, 1))
    np.testing.assert_array_equal(sc.law.k, np.roll(pinned, 2))
    np.testing.assert_array_equal(sc.law.tau, np.where(A > 0, tau, 0.0))




def _on_second_singular_set() -> list[list[float]]:
    z = PAPER_Z0.copy()
    z[1, 3] = -z[1, 2]  # z4 + z3 - gamma1 omega(0) z2 = 0
    return z.tolist()


FORMATION_Q = load_toml("formation-square-eq22")["initial"]["q"]
Q_EQUAL_BETAS = copy.deepcopy(FORMATION_Q)
Q_EQUAL_BETAS[2][4] = Q_EQUAL_BETAS[2][3] + np.pi
Q_ZERO_BETA = copy.deepcopy(FORMATION_Q)
Q_ZERO_BETA[1][3] = 0.0

BAD = [
    ("paper-case1-eq17", {"graph__adjacency_per_s": [[0, 1, 0, 0]] * 3},
     r"\[graph\] adjacency_per_s.*square"),
    ("paper-case1-eq17", {"graph__adjacency_per_s": [[0, 1], [1, 0, 0]]},
     r"\[graph\] adjacency_per_s"),
    ("paper-case1-eq17", {"graph__adjacency_per_s": [[0, "a"], [1, 0]]},
     r"\[graph\] adjacency_per_s"),
    ("paper-case1-eq17", {"graph__adjacency_per_s": None}, r"\[graph\] adjacency_per_s.*required"),
    ("paper-case1-eq17", {"graph__adjacency_per_s": (A1 + np.eye(4)).tolist()},
     r"adjacency.*self-loop"),
    ("paper-case1-eq17", {"graph__adjacency_per_s": (A1 - 2 * np.eye(4)[::-1]).tolist()},
     r"adjacency.*negative"),
    ("case2-eq27-tau0.5", {"delay__tau_s": -0.5}, r"\[delay\] tau_s.*>= 0"),
    ("case2-eq27-tau0.5", {"delay__tau_s": None, "delay__tau_ij_s": (-A2).tolist()},
     r"\[delay\] tau_ij_s.*>= 0"),
    ("case2-eq27-tau0.5", {"delay__tau_s": None, "delay__tau_i_s": [0.5, 0.5, 0.5]},
     r"\[delay\] tau_i_s.*4"),
    ("case2-eq27-tau0.5", {"delay__tau_i_s": [0.5] * 4}, r"\[delay\].*only one"),
    ("case2-eq27-tau0.5", {"delay__history": "linear"}, r"\[delay\] history.*constant"),
    ("paper-case1-eq17", {"law__gain": 1.0}, r"\[law\] gain.*unknown field"),
    ("paper-case1-eq17", {"scenario__duration": 30.0}, r"\[scenario\] duration.*unknown field"),
    ("paper-case1-eq17", {"solver__method": "rk4"}, r"\[solver\].*unknown table"),
    ("paper-case1-eq17", {"initial__q": FORMATION_Q}, r"\[initial\].*exactly one of z"),
    ("paper-case1-eq17", {"initial__z": None}, r"\[initial\].*exactly one of z"),
    ("paper-case1-eq17", {"initial__z": PAPER_Z0[:, :4].tolist()}, r"\[initial\] z.*4 x 5"),
    ("paper-case1-eq17", {"initial__z": PAPER_Z0[:3].tolist()}, r"\[initial\] z.*4 x 5"),
    ("paper-case1-eq17", {"initial__z": _on_second_singular_set()},
     r"\[initial\].*singular set sin\(beta1\)\*sin\(beta2\) = 0"),
    ("formation-square-eq22", {"initial__q": Q_EQUAL_BETAS},
     r"\[initial\].*robot 3\b.*sin\(beta2 - beta1\)"),
    ("formation-square-eq22", {"initial__q": Q_ZERO_BETA},
     r"\[initial\].*robot 2\b.*sin\(beta1\) sin\(beta2\)"),
    ("paper-case1-eq17", {"law__equation": 18}, r"\[law\] equation.*18"),
    ("paper-case1-eq17", {"law__equation": "17"}, r"\[law\] equation"),
    ("paper-case1-eq17", {"law__equation": None}, r"\[law\] equation.*required"),
    ("paper-case1-eq17", {"law__enforce_assumptions": "no"}, r"\[law\] enforce_assumptions"),
    ("paper-case1-eq22", {"law__p_per_s": [-0.5, 0, 0, 0]}, r"\[law\] p_per_s.*>= 0"),
    ("paper-case1-eq22", {"law__q_per_s": [0.5, 0]}, r"\[law\] q_per_s"),
    ("paper-case1-eq17", {"scenario__duration_s": None}, r"\[scenario\] duration_s.*required"),
    ("paper-case1-eq17", {"scenario__duration_s": "thirty"}, r"\[scenario\] duration_s.*number"),
    ("paper-case1-eq17", {"scenario__duration_s": -1.0}, r"\[scenario\] duration_s.*positive"),
    ("paper-case1-eq17", {"scenario__output_dt_s": 0.0}, r"\[scenario\] output_dt_s.*positive"),
    ("paper-case1-eq17", {"robot__l_r_m": 0.0}, r"\[robot\] l_r_m.*positive"),
    ("paper-case1-eq17", {"transform__rho_rad_s": -1.0}, r"\[transform\] rho_rad_s.*positive"),
    ("paper-case1-eq17", {"transform__gamma2_s": True}, r"\[transform\] gamma2_s.*number"),
    ("paper-case1-eq17", {"robot__nu_limit_rad_s": [1.0, 2.0]}, r"\[robot\] nu_limit_rad_s"),
    ("paper-case1-eq17", {"robot__nu_limit_rad_s": [1.0, 2.0, 0.0]},
     r"\[robot\] nu_limit_rad_s.*> 0"),
    ("formation-square-eq22", {"formation__offsets_m": [[0.0, 0.0]] * 3},
     r"\[formation\] offsets_m.*4 x 2"),
]


@pytest.mark.parametrize("config, changes, pattern", BAD,
                         ids=[f"{i:02d}-{next(iter(c[1]))}" for i, c in enumerate(BAD)])
def test_bad_field_gives_config_error_naming_it(
    config: str, changes: dict[str, Any], pattern: str
) -> None:
    data = _with(load_toml(config), **changes)
    with pytest.raises(ConfigError, match=pattern) as info:
        parse_scenario(data, source="bad.toml")
    assert str(info.value).startswith("bad.toml: ")


def test_bad_gain_message_names_the_file_once() -> None:
    data = _with(load_toml("paper-case1-eq22"), law__p_per_s=[-0.5, 0, 0, 0])
    with pytest.raises(ConfigError) as info:
        parse_scenario(data, source="bad.toml")
    assert str(info.value).count("bad.toml") == 1


def test_table_must_be_a_table() -> None:
    data = load_toml("paper-case1-eq17")
    data["graph"] = 5
    with pytest.raises(ConfigError, match=r"\[graph\].*table"):
        parse_scenario(data, source="bad.toml")


def test_load_scenario_reports_file_problems(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[scenario\nduration_s = 3\n")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML"):
        load_scenario(broken)


def test_known_tables_cover_the_documented_layout() -> None:
    for table in ("scenario", "robot", "transform", "law", "graph", "delay", "initial",
                  "formation"):
        assert table in KNOWN_TABLES


@pytest.mark.parametrize("name", ["paper-case1-eq17", "paper-case2-eq31-tau2.5"])
def test_initial_state_as_q_is_the_same_scenario_as_z(name: str) -> None:
    """Give the paper's initial z as the q that Eq. (3) maps to it (checked with the
    independent formula): the scenario has the same z0 and q0."""
    data = load_toml(name)
    from_z = parse_scenario(data, source=name)
    prm = Params(from_z.transform.l_r, 1.0, 1.0, 1.0)
    q0 = z_to_q(PAPER_Z0, 0.0, from_z.transform)
    np.testing.assert_allclose(eq3_z(q0, 0.0, prm), PAPER_Z0, atol=1e-12)
    from_q = parse_scenario(_with(data, initial__z=None, initial__q=q0.tolist()), source=name)
    np.testing.assert_allclose(from_q.z0, PAPER_Z0, atol=1e-12)
    np.testing.assert_allclose(from_q.q0, from_z.q0, atol=1e-12)
    np.testing.assert_allclose(from_q.raw["initial"]["z"], from_z.raw["initial"]["z"], atol=1e-12)


def test_formation_initial_q_and_z_agree_with_offsets() -> None:
    """Section 4: with offsets the initial z is the barred map (34); giving that z back
    reproduces the positions (betas in (0, pi))."""
    data = load_toml("formation-square-eq22")
    from_q = parse_scenario(data, source="formation")
    assert from_q.offsets is not None
    prm = Params(from_q.transform.l_r, from_q.transform.rho, from_q.transform.gamma1,
                 from_q.transform.gamma2)
    np.testing.assert_allclose(from_q.z0, eq3_z(from_q.q0, 0.0, prm, from_q.offsets),
                               atol=1e-12)
    from_z = parse_scenario(_with(data, initial__q=None, initial__z=from_q.z0.tolist()),
                            source="formation")
    np.testing.assert_allclose(from_z.q0[:, :3], from_q.q0[:, :3], atol=1e-12)
    np.testing.assert_allclose(np.sin(from_z.q0[:, 3:] - from_q.q0[:, 3:]), 0, atol=1e-12)
    np.testing.assert_allclose(from_z.z0, from_q.z0, atol=1e-12)


def test_delay_forms_and_link_mask() -> None:
    """tau_s (common), tau_i_s (per receiver, the paper's tau_i) and tau_ij_s (per link)
    give the same matrix, zero where there is no link; no [delay] is no delay."""
    base = load_toml("case2-eq27-tau0.5")
    tau_i = [0.5, 1.0, 1.5, 2.0]
    a = parse_scenario(_with(base, delay__tau_s=None, delay__tau_i_s=tau_i), source="a")
    expected = np.where(A2 > 0, np.array(tau_i)[:, None], 0.0)
    np.testing.assert_array_equal(a.law.tau, expected)
    b = parse_scenario(_with(base, delay__tau_s=None, delay__tau_ij_s=np.full((4, 4), 3.0)
                             .tolist()), source="b")
    np.testing.assert_array_equal(b.law.tau, np.where(A2 > 0, 3.0, 0.0))
    data = copy.deepcopy(base)
    del data["delay"]
    assert not parse_scenario(data, source="c").law.has_delay
    assert a.raw["delay"]["tau_ij_s"] == expected.tolist()


def test_scalar_gain_applies_to_every_robot() -> None:
    sc = parse_scenario(_with(load_toml("paper-case1-eq22"), law__p_per_s=0.25), source="s")
    np.testing.assert_array_equal(sc.law.p, np.full(4, 0.25))


def test_resolved_config_records_defaults() -> None:
    """The resolved config written to summary.json has every default filled in."""
    data = load_toml("paper-case1-eq17")
    del data["robot"], data["transform"]
    data["scenario"].pop("output_dt_s")
    sc = parse_scenario(data, source="defaults")
    assert sc.raw["robot"]["l_r_m"] == sc.transform.l_r == 0.5
    assert sc.raw["transform"] == {"rho_rad_s": 1.0, "gamma1_s": 1.0, "gamma2_s": 1.0}
    assert sc.raw["scenario"]["output_dt_s"] == sc.output_dt == 0.01
    assert sc.raw["law"]["theorem"] == "Theorem 1"
    assert sc.raw["initial"]["z"] == PAPER_Z0.tolist()
