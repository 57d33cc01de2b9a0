"""The pure lockstep core (nhfleet.net.lockstep): link model, grant ledger, gate and simulator.

The networked fleet uses exactly these objects (the emulator the link model and the
ledger, each agent its gate), so a lockstep run is reproducible; here each is checked on its
own, and the in-process simulator against a networked run, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nhfleet.net.config.runtime import GilbertElliott, NetworkConfig, Outage, load_runtime
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.lockstep import Gate, GrantLedger, LinkModel, links_of, simulate_lockstep
from runtime_helpers import CONFIGS, run_fleet, write_config


def _fates(link: LinkModel, n: int, h: float = 0.02) -> list[tuple[str | None, float]]:
    return [(f.dropped, f.delay) for f in (link.decide(k * h) for k in range(n))]


def test_each_link_has_its_own_reproducible_stream() -> None:
    net = NetworkConfig(loss_probability=0.3, jitter_s=0.01)
    a, b = LinkModel(2, 1, 0.5, net, seed=7), LinkModel(2, 1, 0.5, net, seed=7)
    assert _fates(a, 200) == _fates(b, 200)
    assert _fates(LinkModel(1, 2, 0.5, net, 7), 200) != _fates(LinkModel(2, 1, 0.5, net, 7), 200)
    assert _fates(LinkModel(2, 1, 0.5, net, 8), 200) != _fates(LinkModel(2, 1, 0.5, net, 7), 200)


def test_loss_rate_and_jitter_bounds() -> None:
    net = NetworkConfig(loss_probability=0.2, jitter_s=0.004)
    fates = _fates(LinkModel(1, 2, 0.003, net, seed=1), 20000)
    lost = sum(d == "loss" for d, _ in fates) / len(fates)
    assert lost == pytest.approx(0.2, abs=0.015)
    delays = np.array([x for _, x in fates])
    assert delays.min() == 0.0 and delays.max() <= 0.007 + 1e-15  # clipped at zero, tau + j


def test_streams_stay_aligned_across_configurations() -> None:
    """Four draws per sample whatever is configured: adding loss leaves the jitter alone."""
    a = _fates(LinkModel(1, 2, 0.5, NetworkConfig(jitter_s=0.01), 3), 500)
    b = _fates(LinkModel(1, 2, 0.5, NetworkConfig(jitter_s=0.01, loss_probability=0.5), 3), 500)
    assert [x for _, x in a] == [x for _, x in b]


def test_outage_drops_inside_its_window_only() -> None:
    net = NetworkConfig(outages=(Outage(sender=2, receiver=1, start_s=1.0, end_s=2.0),))
    on, other = LinkModel(1, 2, 0.0, net, 0), LinkModel(2, 1, 0.0, net, 0)
    for k in range(150):
        t = k * 0.02
        assert (on.decide(t).dropped == "outage") == (1.0 <= t < 2.0)
        assert other.decide(t).dropped is None


def test_gilbert_elliott_loss_matches_its_stationary_rate() -> None:
    ge = GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25, loss_good=0.0, loss_bad=0.8)
    fates = _fates(LinkModel(1, 2, 0.0, NetworkConfig(gilbert_elliott=ge), 5), 40000)
    rate = sum(d == "burst" for d, _ in fates) / len(fates)
    stationary_bad = 0.05 / (0.05 + 0.25)
    assert rate == pytest.approx(0.8 * stationary_bad, abs=0.02)
    lost = np.array([d is not None for d, _ in fates])
    after_loss = lost[1:][lost[:-1]].mean()  # P(loss | the previous sample was lost)
    assert after_loss == pytest.approx(0.8 * (1 - 0.25), abs=0.05)  # bursts: >> rate


def test_ledger_is_a_barrier_without_delay() -> None:
    led = GrantLedger([(1, 2), (2, 1)], robots=2, lookahead=0.0, end=1.0)
    assert led.advance() is None  # no robot has reported
    led.sample(1, 0.0)
    assert led.advance() is None
    led.sample(2, 0.0)
    assert led.advance() == 0.0
    led.sample(2, 0.02)
    assert led.advance() is None  # robot 1 is still at 0
    led.sample(1, 0.02)
    assert led.advance() == 0.02


def test_ledger_looks_ahead_by_the_smallest_delay_and_stops_at_the_end() -> None:
    led = GrantLedger([(1, 2)], robots=2, lookahead=0.5, end=0.6)
    led.sample(1, 0.0)
    led.sample(2, 0.02)
    assert led.advance() == 0.5  # a round: every period starting up to 0.5
    led.sample(1, 0.4)
    led.sample(2, 0.4)
    assert led.advance() == 0.6  # clamped to the run's end
    led.forget(1)
    led.sample(2, 0.6)
    assert led.advance() is None  # nothing past the end


def test_gate_never_goes_back() -> None:
    g = Gate()
    assert not g.open(0.0)
    g.grant(0.04)
    assert g.open(0.02) and g.open(0.04) and not g.open(0.06)
    g.grant(0.02)  # an old grant changes nothing
    assert g.t == 0.04


def _opens_one_by_one(g: Gate, k: int, period: float, end: int) -> int:
    n = 0
    while k + n < end and g.open((k + n) * period):
        n += 1
    return n


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2000), st.integers(0, 3000), st.sampled_from([0.02, 0.01, 0.05, 0.1,
                                                                    1 / 3, 0.007]),
       st.integers(1, 3000), st.sampled_from([0.0, 1e-9, -1e-9, 5e-10, -5e-10, 1e-6]))
def test_the_periods_a_grant_opens_are_those_open_says_one_by_one(
        k: int, m: int, period: float, end: int, nudge: float) -> None:
    """Gate.opens counts from the grant's time what asking each period counts."""
    g = Gate()
    assert g.opens(k, period, end) == 0  # no grant yet
    g.grant(m * period + nudge)
    assert g.opens(k, period, end) == _opens_one_by_one(g, k, period, end)


def test_links_are_indexed_receiver_first() -> None:
    sc = load_scenario(CONFIGS / "paper-case1-eq22.toml")
    links = links_of(sc, NetworkConfig())
    A = sc.law.adjacency
    assert set(links) == {(i + 1, j + 1) for i, j in zip(*np.nonzero(A > 0), strict=True)}
    for (i, j), link in links.items():
        assert (link.i, link.j) == (i, j) and link.tau == sc.law.tau[i - 1, j - 1]


@pytest.mark.fleet
def test_simulator_equals_a_networked_lockstep_run_bit_for_bit(tmp_path) -> None:
    """The same rules in one process: every z, q the fleet recorded, to the last bit,
    through loss, jitter and an outage."""
    cfg = write_config(tmp_path, "paper-case2-eq31-tau0.5", scenario={"duration_s": 2.0},
                       network={"loss_probability": 0.1, "jitter_s": 0.01,
                               "outages": [{"sender": 1, "receiver": 2, "start_s": 0.5,
                                             "end_s": 0.9}]})
    sc = load_scenario(cfg)
    sim = simulate_lockstep(sc, load_runtime(sc))
    proc = run_fleet(cfg, tmp_path / "net", "--quiet", tag="sim")
    assert proc.returncode == 0, proc.stderr
    rec = np.load(tmp_path / "net" / "trajectory.npz")
    assert rec["z"].shape == sim.z.shape
    assert np.array_equal(rec["z"], sim.z) and np.array_equal(rec["q"], sim.q)
    assert sum(sim.dropped.values()) > 0 and math.isfinite(sim.z.sum())
