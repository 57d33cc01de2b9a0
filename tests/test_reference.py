"""The centralized reference solver against independent solutions of the paper's cases.

Independent solutions (``tests/independent.py``, nothing from ``nhfleet.reference``), built
from the paper's printed data (initial z of Section 5, A1 (36), A2 (37), the Case 1/2
gains), not from the config files:

* no delay, laws (17) and (22): ``z1, z4, z5`` in closed form from (19)/(23)
  (eigen-decomposition of ``L + P``), ``z2, z3`` from lines 2-3 of (4) by LSODA;
* delay, laws (27) and (31): classical RK4 on (4) + the law, fixed step dividing tau,
  history on the step grid with cubic Hermite half-step values; its fourth order is
  verified on three steps.

``--model z`` must match to 1e-6 and ``--model plant`` to 1e-4 in every z component over
0..30 s; law (17) must reach Eq. (20)'s averages c1 = 0.05, c4 = 1.525, c5 = 0.425.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from independent import (
    A1,
    A2,
    PAPER_Z0,
    Params,
    eq3_u,
    eq3_z,
    law_u,
    solve_dde_rk4,
    solve_nodelay,
)
from nhfleet.net.config.scenario import load_scenario

from nhfleet.cli import main
from nhfleet.reference import ReferenceResult, solve_reference

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PRM = Params(l_r=0.5, rho=1.0, gamma1=1.0, gamma2=1.0)
GRID = np.linspace(0.0, 30.0, 3001)


def _pin(g: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section 5: p_1 = q_2 = k_3 = g, all other gains zero."""
    e = np.eye(4) * g
    return e[0], e[1], e[2]


#: The paper's cases from the printed data: adjacency, (p, q, k), common delay tau (s).
CASES: dict[str, tuple[np.ndarray, tuple[np.ndarray, ...], float]] = {
    "paper-case1-eq17": (A1, _pin(0.0), 0.0),
    "paper-case1-eq22": (A1, _pin(0.5), 0.0),
    "paper-case2-eq31-tau0.5": (A2, _pin(1.5), 0.5),
    "paper-case2-eq31-tau2.5": (A2, _pin(1.5), 2.5),
    "case2-eq27-tau0.5": (A2, _pin(0.0), 0.5),
}
DELAYED = [name for name, case in CASES.items() if case[2] > 0]
#: RK4 steps: all divide 0.5 s, 2.5 s and the 0.01 s output spacing.
STEPS = (1e-2, 5e-3, 2.5e-3)


@functools.cache
def _dde_solutions() -> dict[float, np.ndarray]:
    """RK4 solutions of the delayed cases, batched, per step: (T, B, N, 5)."""
    A = np.stack([CASES[n][0] for n in DELAYED])
    p, q, k = (np.stack([CASES[n][1][c] for n in DELAYED]) for c in range(3))
    tau = np.array([CASES[n][2] for n in DELAYED])
    z0 = np.stack([PAPER_Z0] * len(DELAYED))
    out = {}
    for h in STEPS:
        t, Z = solve_dde_rk4(A, p, q, k, tau, z0, 30.0, h, 0.01, PRM)
        np.testing.assert_allclose(t, GRID, atol=1e-12)
        out[h] = Z
    return out


@functools.cache
def independent(name: str) -> np.ndarray:
    """The independent solution of case ``name`` on the 0.01 s grid, (T, N, 5)."""
    A, (p, q, k), tau = CASES[name]
    if tau == 0:
        return solve_nodelay(A, p, q, k, PAPER_Z0, GRID, PRM)
    return _dde_solutions()[STEPS[-1]][:, DELAYED.index(name)]


@functools.cache
def reference(name: str, model: str) -> ReferenceResult:
    return solve_reference(load_scenario(CONFIGS / f"{name}.toml"), model=model)  # type: ignore[arg-type]


def test_independent_dde_solver_is_fourth_order() -> None:
    """Halving the RK4 step divides the change by ~16 (the Hermite history and the grid
    aligned with tau keep the order), so the finest solution is accurate to ~1e-11."""
    sols = _dde_solutions()
    d1 = np.max(np.abs(sols[STEPS[0]] - sols[STEPS[1]]), axis=(0, 2, 3))
    d2 = np.max(np.abs(sols[STEPS[1]] - sols[STEPS[2]]), axis=(0, 2, 3))
    assert np.all(d2 < 1e-9), d2
    assert np.all((d1 / d2 > 12) & (d1 / d2 < 20)), d1 / d2


@pytest.mark.parametrize("name", ["paper-case1-eq17", "paper-case1-eq22"])
def test_independent_nodelay_solver_is_converged(name: str) -> None:
    """The LSODA part agrees with itself at a 100x looser tolerance to 1e-9, and the closed
    form part satisfies (18)/(23) at the initial time."""
    A, (p, q, k), _ = CASES[name]
    loose = solve_nodelay(A, p, q, k, PAPER_Z0, GRID, PRM, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(loose - independent(name))) < 1e-9
    np.testing.assert_allclose(independent(name)[0], PAPER_Z0, atol=1e-14)


@pytest.mark.parametrize("name", list(CASES))
def test_z_model_matches_independent_solution(name: str) -> None:
    """``--model z`` equals the independent solution to 1e-6 in every z component, 0..30 s."""
    res = reference(name, "z")
    np.testing.assert_allclose(res.t, GRID, atol=1e-12)
    err = np.max(np.abs(res.z - independent(name)), axis=(0, 1))
    assert np.all(err < 1e-6), f"max |z_ref - z_indep| per component: {err}"


@pytest.mark.parametrize("name", list(CASES))
def test_plant_model_matches_independent_solution(name: str) -> None:
    """``--model plant`` (every robot's Eq. 2 driven through the inverse feedback) equals the
    independent z solution to 1e-4 in every component, 0..30 s."""
    res = reference(name, "plant")
    np.testing.assert_allclose(res.t, GRID, atol=1e-12)
    err = np.max(np.abs(res.z - independent(name)), axis=(0, 1))
    assert np.all(err < 1e-4), f"max |z_plant - z_indep| per component: {err}"


@pytest.mark.parametrize("model", ["z", "plant"])
@pytest.mark.parametrize("name", list(CASES))
def test_reference_q_nu_consistent_with_z(name: str, model: str) -> None:
    """The recorded q maps to the recorded z by Eq. (3) (independent formula), and the
    recorded nu maps to the recorded u by the corrected feedback of (3)."""
    res = reference(name, model)
    t = res.t[:, None]
    np.testing.assert_allclose(eq3_z(res.q, t, PRM), res.z, rtol=1e-9, atol=1e-8)
    with np.errstate(all="ignore"):
        u = eq3_u(res.q, res.nu, t, PRM)
    scale = 1.0 + np.abs(res.nu).max(axis=-1, keepdims=True)
    assert np.all(np.abs(u - res.u) / scale < 1e-9)


@pytest.mark.parametrize("name", ["paper-case1-eq17", "paper-case1-eq22"])
def test_recorded_u_is_the_law(name: str) -> None:
    """Without delay the recorded u is the law (17)/(22) evaluated on the recorded z."""
    A, (p, q, k), _ = CASES[name]
    res = reference(name, "z")
    u = np.stack([law_u(t, Z, Z, A, p, q, k, PRM) for t, Z in zip(res.t, res.z, strict=True)])
    np.testing.assert_allclose(res.u, u, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("model", ["z", "plant"])
def test_law_17_reaches_eq_20_averages(model: str) -> None:
    """Theorem 1, Eq. (20) with w = 1/N: every robot's z1, z4, z5 at 30 s is within 1e-5 of
    c1 = 0.05, c4 = 1.525, c5 = 0.425 (ERRATA section 7); so is the independent solution."""
    c = np.array([0.05, 1.525, 0.425])
    for z in (reference("paper-case1-eq17", model).z, independent("paper-case1-eq17")):
        assert np.max(np.abs(z[-1][:, [0, 3, 4]] - c)) < 1e-5
        # and z2, z3 agree across robots (Lemma 4)
        assert np.max(np.ptp(z[-1][:, 1:3], axis=0)) < 1e-4


def test_law_27_reaches_the_delayed_invariant() -> None:
    """Theorem 3 with the constant history: the independent run ends within 1e-5 of
    ``Law.predicted_consensus`` (the invariant of its docstring), not of the plain average."""
    sc = load_scenario(CONFIGS / "case2-eq27-tau0.5.toml")
    predicted = sc.law.predicted_consensus(sc.z0)
    assert predicted is not None
    zf = independent("case2-eq27-tau0.5")[-1][:, [0, 3, 4]]
    assert np.max(np.abs(zf - predicted)) < 1e-5
    assert np.max(np.abs(PAPER_Z0[:, [0, 3, 4]].mean(axis=0) - predicted)) > 1e-2


@pytest.mark.parametrize("name", ["paper-case1-eq22", "paper-case2-eq31-tau0.5",
                                  "paper-case2-eq31-tau2.5"])
def test_pinned_laws_drive_z_towards_zero(name: str) -> None:
    """Theorems 2 and 4: with pinning every z_i -> 0; by 30 s all components are below a
    tenth of the initial size, and the largest |z| over the last 5 s is decreasing."""
    z = independent(name)
    assert np.max(np.abs(z[-1])) < 0.1 * np.max(np.abs(PAPER_Z0))
    late = np.max(np.abs(z[-501:]), axis=(1, 2))
    assert late[-1] < late[0]


def test_case1_passes_close_to_singular_set() -> None:
    """ERRATA section 4: on Case 1, law (17), robot 1 passes within |sin(b2 - b1)| ~ 4e-4 of
    the singular set near t = 0.75 s; the plant model goes through it."""
    res = reference("paper-case1-eq17", "plant")
    margin = np.abs(np.sin(res.q[..., 4] - res.q[..., 3]))
    ti, ri = np.unravel_index(np.argmin(margin), margin.shape)
    assert 1e-4 < margin[ti, ri] < 1e-3
    assert ri == 0 and abs(res.t[ti] - 0.75) < 0.05


# --------------------------------------------------------------------------- the CLI


def _finite_abs_max(a: np.ndarray) -> float:
    return float(np.max(np.abs(a[np.isfinite(a)])))


@pytest.mark.parametrize("name, model", [("paper-case1-eq17", "z"),
                                         ("paper-case2-eq31-tau0.5", "plant")])
def test_cli_reference_writes_documented_run(name: str, model: str, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """``nhfleet reference CONFIG --out DIR --model z|plant`` writes trajectory.npz (t, z, q,
    nu, u, margin, robots on a uniform grid) and summary.json with the fields documented in
    ``nhfleet/runfiles.py``, consistent with the arrays."""
    out = tmp_path / "run"
    assert main(["reference", str(CONFIGS / f"{name}.toml"), "--out", str(out),
                 "--model", model]) == 0
    assert "trajectory.npz" in capsys.readouterr().out
    with np.load(out / "trajectory.npz") as data:
        arr = {k: data[k] for k in data.files}
    T, N = 3001, 4
    assert arr["t"].shape == (T,) and arr["z"].shape == (T, N, 5)
    assert arr["q"].shape == (T, N, 5) and arr["nu"].shape == (T, N, 3)
    assert arr["u"].shape == (T, N, 3) and arr["margin"].shape == (T, N, 2)
    np.testing.assert_array_equal(arr["robots"], [1, 2, 3, 4])
    np.testing.assert_allclose(arr["t"], GRID, atol=1e-12)
    np.testing.assert_allclose(np.diff(arr["t"]), 0.01, rtol=1e-9)
    res = reference(name, model)
    for key in ("z", "q", "nu", "u"):
        np.testing.assert_allclose(arr[key], getattr(res, key), rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(arr["z"] - independent(name))) < (1e-6 if model == "z" else 1e-4)
    b1, b2 = arr["q"][..., 3], arr["q"][..., 4]
    np.testing.assert_allclose(arr["margin"][..., 0], np.abs(np.sin(b2 - b1)), atol=1e-15)
    np.testing.assert_allclose(arr["margin"][..., 1], np.abs(np.sin(b1) * np.sin(b2)),
                               atol=1e-15)

    s: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert s["schema_version"] == 1
    assert s["scenario"] == name and s["source"].endswith(f"{name}.toml")
    assert s["config"]["law"]["theorem"] == {"z": "Theorem 1", "plant": "Theorem 4"}[model]
    assert s["config"]["initial"]["z"] == PAPER_Z0.tolist()
    assert s["t_end_s"] == 30.0 and s["samples"] == T
    zf = arr["z"][-1]
    for c in range(5):
        assert s["final_spread"][f"z{c + 1}"] == pytest.approx(np.ptp(zf[:, c]), abs=1e-15)
        assert s["final_abs_max"][f"z{c + 1}"] == pytest.approx(np.max(np.abs(zf[:, c])),
                                                                abs=1e-15)
    cons = s["consensus"]
    reached = zf[:, [0, 3, 4]].mean(axis=0)
    assert [cons["reached_mean"][k] for k in ("c1", "c4", "c5")] == pytest.approx(reached)
    predicted = [0.05, 1.525, 0.425] if model == "z" else [0.0, 0.0, 0.0]
    assert [cons["predicted"][k] for k in ("c1", "c4", "c5")] == pytest.approx(predicted,
                                                                                abs=1e-14)
    assert [cons["abs_error"][k] for k in ("c1", "c4", "c5")] == pytest.approx(
        np.abs(reached - predicted), abs=1e-12)
    for k, key in enumerate(("sin_beta2_minus_beta1", "sin_beta1_sin_beta2")):
        m = arr["margin"][..., k]
        ti, ri = np.unravel_index(np.argmin(m), m.shape)
        assert s["singular_margin"][key] == {"min": pytest.approx(m[ti, ri], abs=1e-15),
                                             "t_s": pytest.approx(arr["t"][ti]),
                                             "robot": int(ri) + 1}
    for i in range(N):
        peak = s["peak_abs_nu"][str(i + 1)]
        for c in range(3):
            assert peak[f"nu{c + 1}"] == pytest.approx(_finite_abs_max(arr["nu"][:, i, c]))
        assert peak["norm"] == pytest.approx(
            _finite_abs_max(np.linalg.norm(arr["nu"][:, i], axis=-1)))
    assert s["producer"]["kind"] == "reference" and s["producer"]["model"] == model


def test_cli_reference_reports_config_error(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A broken scenario exits with status 2 and a message naming the field."""
    bad = tmp_path / "bad.toml"
    bad.write_text((CONFIGS / "paper-case1-eq17.toml").read_text().replace(
        "equation = 17", "equation = 18"))
    assert main(["reference", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "[law] equation" in capsys.readouterr().err
    assert not (tmp_path / "out" / "trajectory.npz").exists()
