"""The networked fleet in lockstep: real processes on loopback, asserted on what they record.

* ``--hold foh`` at a 0.02 s period matches an accurate continuous solution
  (``solve_reference(scenario, "z")``, adaptive DOP853 / method of steps at rtol 1e-11) of
  every paper case to 5e-3 in every z component over 0..30 s;
* ``--hold zoh`` shows the O(h) error of ERRATA section 5 (4.9e-2 at h = 0.02 on Case 1),
  halving with the period;
* two lockstep runs of one config, through a lossy, jittery network with an outage, give
  bit-identical trajectories and identical network statistics;
* no message crosses a link the graph lacks; sent = delivered + dropped on every link.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from nhfleet.net.config.scenario import load_scenario
from runtime_helpers import CONFIGS, run_fleet, write_config

from nhfleet.reference import solve_reference
from nhfleet.runfiles import read_summary, read_trajectory

pytestmark = pytest.mark.fleet

PAPER_CASES = ["paper-case1-eq17", "paper-case1-eq22", "paper-case2-eq31-tau0.5",
               "paper-case2-eq31-tau2.5"]


@functools.cache
def _reference(name: str):
    return solve_reference(load_scenario(CONFIGS / f"{name}.toml"), "z")


def _error_vs_reference(name: str, run_dir) -> np.ndarray:
    """Max |z_run - z_ref| per component over the run's grid."""
    sc = load_scenario(CONFIGS / f"{name}.toml")
    ref = _reference(name)
    tr = read_trajectory(run_dir)
    idx = np.rint(tr["t"] / sc.output_dt).astype(int)
    assert np.allclose(ref.t[idx], tr["t"], atol=1e-12, rtol=0)
    return np.abs(tr["z"] - ref.z[idx]).max(axis=(0, 1))


def _check_complete(run_dir, n: int, steps: int) -> dict:
    s = read_summary(run_dir)
    rec = s["recording"]
    assert rec["complete"], rec
    assert rec["samples_received"] == rec["samples_expected"] == n * (steps + 1)
    assert rec["gaps"] == {} and rec["missing_samples"] == 0 and rec["malformed"] == 0
    return s


@pytest.mark.parametrize("name", PAPER_CASES)
def test_foh_matches_the_continuous_solution_of_every_paper_case(tmp_path, name):
    proc = run_fleet(CONFIGS / f"{name}.toml", tmp_path / "run", "--hold", "foh",
                     "--period", "0.02", tag=name)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = _check_complete(tmp_path / "run", 4, 1500)
    tr = read_trajectory(tmp_path / "run")
    assert tr["t"][0] == 0.0 and tr["t"][-1] == pytest.approx(30.0)
    assert tr["z"].shape == (tr["t"].size, 4, 5) and tr["q"].shape == tr["z"].shape
    assert tr["nu"].shape == (tr["t"].size, 4, 3)
    err = _error_vs_reference(name, tmp_path / "run")
    assert np.all(err < 5e-3), f"{name}: max error per z component {err}"
    # the network carried every sample and nothing else
    net = s["network"]
    assert net["final"] and net["totals"]["dropped"] == 0
    sc = load_scenario(CONFIGS / f"{name}.toml")
    A = sc.law.adjacency
    # the smallest delay is the lookahead: agents may run that far ahead of the slowest
    assert net["lookahead_s"] == pytest.approx(float(sc.law.tau[A > 0].min()))
    assert {(ln["sender"], ln["receiver"]) for ln in net["links"]} == {
        (j + 1, i + 1) for i, j in zip(*np.nonzero(A > 0), strict=True)}
    for ln in net["links"]:
        assert ln["sent"] == ln["delivered"] == 1501


def test_zoh_shows_the_first_order_error(tmp_path):
    errs = {}
    for h in (0.02, 0.04):
        out = tmp_path / f"zoh-{h}"
        proc = run_fleet(CONFIGS / "paper-case1-eq22.toml", out, "--hold", "zoh",
                         "--period", str(h), tag="zoh")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        _check_complete(out, 4, round(30 / h))
        errs[h] = float(_error_vs_reference("paper-case1-eq22", out).max())
    # ERRATA section 5: 4.9e-2 at h = 0.02, O(h)
    assert 2e-2 < errs[0.02] < 8e-2, errs
    assert 1.6 < errs[0.04] / errs[0.02] < 2.5, errs


def test_lockstep_is_reproducible_through_a_lossy_network(tmp_path):
    net = {"loss_probability": 0.1, "jitter_s": 0.04,
           "gilbert_elliott": {"p_good_to_bad": 0.05, "p_bad_to_good": 0.3},
           "outages": [{"sender": 1, "receiver": 2, "start_s": 1.0, "end_s": 1.5}]}
    cfg = write_config(tmp_path, "paper-case2-eq31-tau0.5", name="lossy", network=net)
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        proc = run_fleet(cfg, out, "--duration", "4", tag="repro")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        _check_complete(out, 4, 200)
        runs.append((read_trajectory(out), read_summary(out)))
    (a, sa), (b, sb) = runs
    for key in ("t", "z", "q", "nu", "u"):
        assert np.array_equal(a[key], b[key]), key  # bit for bit
    links_a = [{k: v for k, v in ln.items() if k not in ("lateness_s",)}
               for ln in sa["network"]["links"]]
    links_b = [{k: v for k, v in ln.items() if k not in ("lateness_s",)}
               for ln in sb["network"]["links"]]
    assert links_a == links_b
    tot = sa["network"]["totals"]
    assert tot["dropped_loss"] > 0 and tot["dropped_burst"] > 0
    for ln in sa["network"]["links"]:
        assert ln["sent"] == ln["delivered"] + ln["dropped"] == 201
        if (ln["sender"], ln["receiver"]) == (1, 2):
            # samples at t in [1.0, 1.5): k = 50..74
            assert ln["dropped_outage"] == 25
        else:
            assert ln["dropped_outage"] == 0
        d = ln["delay_minus_configured_s"]
        assert -0.04 <= d["min"] and d["max"] <= 0.04 and d["max"] - d["min"] > 0.02
    # the lossy run differs from the lossless one, but stays bounded and close to it
    ref = _reference("paper-case2-eq31-tau0.5")
    idx = np.rint(a["t"] / 0.01).astype(int)
    diff = np.abs(a["z"] - ref.z[idx]).max()
    assert 1e-4 < diff < 0.5


def test_per_link_delays_and_lookahead(tmp_path):
    tau = [[0.0, 0.3, 0.5, 0.7],
           [0.3, 0.0, 0.4, 0.0],
           [0.5, 0.4, 0.0, 0.0],
           [0.7, 0.0, 0.0, 0.0]]
    src = (CONFIGS / "paper-case2-eq31-tau0.5.toml").read_text()
    text = src.replace("tau_s = 0.5", f"tau_ij_s = {tau}")
    cfg = tmp_path / "per-link.toml"
    cfg.write_text(text)
    sc = load_scenario(cfg)
    assert sc.law.tau[0, 3] == 0.7 and sc.law.tau[1, 0] == 0.3
    proc = run_fleet(cfg, tmp_path / "run", "--duration", "6", tag="perlink")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = _check_complete(tmp_path / "run", 4, 300)
    assert s["network"]["lookahead_s"] == pytest.approx(0.3)
    by_link = {(ln["sender"], ln["receiver"]): ln["tau_s"] for ln in s["network"]["links"]}
    assert by_link[(4, 1)] == 0.7 and by_link[(1, 2)] == 0.3 and by_link[(3, 2)] == 0.4
    ref = solve_reference(sc, "z")
    tr = read_trajectory(tmp_path / "run")
    idx = np.rint(tr["t"] / sc.output_dt).astype(int)
    err = np.abs(tr["z"] - ref.z[idx]).max()
    assert err < 5e-3, err
