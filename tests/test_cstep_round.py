"""A lockstep round in one compiled call (``SampledAgent.step_round``) against period by
period (``advance_links`` then ``step``, as :func:`nhfleet.net.lockstep.simulate_lockstep`
runs it): the same floats, counters and links, bit for bit.

A lockstep agent integrates every period its grant opens; under a lookahead ``D`` that is a
round of up to ``floor(D / h) + 1`` periods (issue 16). The round is one call into
agents/_cstep.c, which makes each in-neighbour's samples usable at each period start as
:meth:`nhfleet.agents.held.NeighbourLink.advance` does and counts what
:meth:`SampledAgent.step` counts; a period that fails (or an in-neighbour with no sample)
is left to ``step``. No fleet, no network: the in-process driver below delivers each
round's samples after it, through the same link models as the emulator.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest
from nhfleet.agents import cstep
from nhfleet.agents.chained import Transform
from nhfleet.agents.sampled import Sample, SampledAgent
from nhfleet.net.config.runtime import load_runtime, min_link_delay
from nhfleet.net.config.scenario import load_scenario, parse_scenario
from nhfleet.net.lockstep import lockstep_start, simulate_lockstep
from runtime_helpers import CONFIGS

from nhfleet.generate import generate

pytestmark = pytest.mark.skipif(not cstep.available(),
                                reason="nhfleet.agents._cstep is not built (pip install -e .)")

TF = Transform(l_r=0.5, rho=1.0, gamma1=1.0, gamma2=1.0)


def _in_rounds(sc, rc, one_call: bool, rows: bool = False
               ) -> tuple[np.ndarray, np.ndarray, list[SampledAgent], list[int]]:
    """z, q (K+1, N, 5) of the fleet stepped a round at a time, each round's samples
    delivered after it as the emulator delivers them (``one_call``: each round in one
    ``step_round``, else period by period; ``rows``: a round's deliveries to each robot in
    one block, ``deliver_rows``, as a lockstep agent takes its grant); the agents, and the
    periods each round integrated in one call."""
    n, h = sc.n, rc.period_s
    K = rc.steps(sc.duration)
    L = max(1, int(min_link_delay(sc, rc.network) / h + 1e-9) + 1)
    agents, _links, out = lockstep_start(sc, rc, step="c")
    z, q = np.empty((K + 1, n, 5)), np.empty((K + 1, n, 5))
    blocks: dict[int, list[list[float]]] = {}  # rows mode: the next round's, per receiver

    def deliver(k: int, a: SampledAgent, zk: tuple, zdot: tuple) -> None:
        for link in out[a.robot]:
            fate = link.decide(k * h)
            if fate.dropped is None:
                to = agents[link.i - 1]
                if rows and k > 0:
                    blocks.setdefault(link.i, []).append(
                        [list(to.links).index(a.robot), k * h + fate.delay, k * h, k,
                         *zk, *zdot])
                else:
                    to.deliver(a.robot, Sample(k * h + fate.delay, k * h, zk, zdot, k))

    for a in agents:
        z[0, a.robot - 1], q[0, a.robot - 1] = a.z(), a.q()
        deliver(0, a, tuple(float(x) for x in a.z()), tuple(float(x) for x in a.zdot))
    k0, called = 0, []
    while k0 < K:
        m = min(L, K - k0)
        samples: dict[int, list] = {}
        for a in agents:
            if a.robot in blocks:
                a.deliver_rows(np.array(blocks.pop(a.robot), dtype=float))
            got = a.step_round(m) if one_call else []
            called.append(len(got))
            rows = [(flat[0:5], flat[5:10], flat[10:15]) for _k, flat, _s, _c in got]
            while a.k < k0 + m:  # what the round left: period by period
                a.advance_links(a.t)
                a.step()
                rows.append((a.z().tolist(), a.q().tolist(), a.zdot.tolist()))
            samples[a.robot] = rows
        for p in range(m):
            for a in agents:
                zk, qk, zdot = samples[a.robot][p]
                z[k0 + p + 1, a.robot - 1], q[k0 + p + 1, a.robot - 1] = zk, qk
                deliver(k0 + p + 1, a, tuple(zk), tuple(zdot))
        k0 += m
    return z, q, agents, called


def _ring8_lossy():
    text = generate(robots=8, graph="ring-chords", degree=4, law=31, delay=0.1, duration=2.0,
                    seed=3, name="ring8-lossy")
    text += ("\n[network]\nloss_probability = 0.1\njitter_s = 0.01\n"
             "gilbert_elliott = { p_good_to_bad = 0.05, p_bad_to_good = 0.3 }\n")
    return parse_scenario(tomllib.loads(text), "ring8-lossy")


def _fleet_case(case: str):
    if case == "ring8-lossy":
        sc = _ring8_lossy()
    else:
        sc = load_scenario(CONFIGS / "paper-case2-eq31-tau0.5.toml")
    sc = dataclasses.replace(sc, duration=3.0)
    rc = dataclasses.replace(load_runtime(sc), hold="zoh" if case == "case2-zoh" else "foh",
                             period_s=0.02)
    return sc, rc


def _assert_same_agents(agents: list[SampledAgent], ref: list[SampledAgent]) -> None:
    for a, b in zip(agents, ref, strict=True):
        sa, sb = a.snapshot(), b.snapshot()
        assert sa["counters"] == sb["counters"] and sa["stale"] == sb["stale"]
        for key in ("x", "chart", "chart_k", "u", "zdot"):
            assert np.array_equal(sa[key], sb[key]), key
        for j in sa["links"]:
            (wa, pa, ca, ra), (wb, pb, cb, rb) = sa["links"][j], sb["links"][j]
            assert (wa, sorted(pa), ca, ra) == (wb, sorted(pb), cb, rb)


@pytest.mark.parametrize("case", ["case2-tau0.5", "ring8-lossy", "case2-zoh"])
@pytest.mark.parametrize("one_call", [True, False])
def test_a_grant_taken_as_one_block_is_the_same_as_sample_by_sample(case: str,
                                                                    one_call: bool) -> None:
    """A round's deliveries handed over as one block of rows (``deliver_rows``: what a
    lockstep agent reads from its grant, ``nhfleet.net.wire.bundle_rows``) and taken by the
    compiled round itself, or row by row when the periods go one at a time: the same
    trajectory, counters and link samples (numbered alike) as each delivered on its own,
    bit for bit; with the lossy ring's late and reordered deliveries (the block sorted in
    with what was pending) and what a round leaves pending."""
    sc, rc = _fleet_case(case)
    z, q, agents, called = _in_rounds(sc, rc, one_call=one_call, rows=True)
    z_ref, q_ref, ref, _ = _in_rounds(sc, rc, one_call=True)
    assert np.array_equal(z, z_ref) and np.array_equal(q, q_ref)
    _assert_same_agents(agents, ref)
    if one_call:
        assert max(called) > 1
    if case == "ring8-lossy":  # what made the block path sort and keep rows pending
        assert sum(a.deferred_periods for a in agents) > 0


@pytest.mark.parametrize("case", ["case2-tau0.5", "ring8-lossy", "case2-zoh"])
def test_a_fleet_in_rounds_is_the_fleet_period_by_period(case: str) -> None:
    """Case 2 (tau = 0.5 s: rounds of 26 periods), a lossy, jittered ring (lookahead
    0.09 s: rounds of 5, samples dropped, delivered out of order and stale), and the zoh:
    every z and q, the counters and every link's samples equal, bit for bit, those of the
    same rounds integrated period by period; and the trajectory that of
    :func:`simulate_lockstep` (which delivers each sample right after its period)."""
    sc, rc = _fleet_case(case)
    z, q, agents, called = _in_rounds(sc, rc, one_call=True)
    z_ref, q_ref, ref, _ = _in_rounds(sc, rc, one_call=False)
    assert np.array_equal(z, z_ref) and np.array_equal(q, q_ref)
    run = simulate_lockstep(sc, rc, step="c")
    assert np.array_equal(z, run.z) and np.array_equal(q, run.q)
    assert max(called) > 1  # rounds were integrated in one call
    _assert_same_agents(agents, ref)
    if case == "ring8-lossy":
        assert sum(a.stale_periods for a in agents) > 0  # the lossy links went stale


#: Periods of the lone robot below: it nears the blow-up point of Case 1's robot 2 (its
#: periods take 14 evaluations, then up to ~130).
LONE_PERIODS = 60


def _lone(max_nfev: int) -> SampledAgent:
    """Case 1's robot 2, pinned and alone, with an evaluation budget."""
    q0 = load_scenario(CONFIGS / "paper-case1-eq22.toml").q0[1]
    return SampledAgent(2, np.zeros(1), 1.0, 1.0, 1.0, TF, q0, period=0.02, max_nfev=max_nfev,
                        step="c")


def _failing_mid_round() -> int:
    """A budget under which the first periods integrate and a later one does not."""
    for budget in range(20, 400, 4):
        a = _lone(budget)
        a.start()
        oks = [a.step() for _ in range(LONE_PERIODS)]
        if all(oks[:5]) and not all(oks):
            return budget
    raise AssertionError("no budget fails mid-round")


def test_a_period_that_fails_mid_round_is_left_to_step() -> None:
    """The round stops before the period that runs out of its evaluation budget; step()
    then integrates it (saturated, its error reported) and the rest go on as period by
    period: the same states, counters and errors."""
    budget = _failing_mid_round()
    a, b = _lone(budget), _lone(budget)
    a.start()
    b.start()
    for _ in range(LONE_PERIODS):
        b.step()
    got = []
    while a.k < LONE_PERIODS:
        got.append(len(a.step_round(LONE_PERIODS - a.k)))
        if a.k < LONE_PERIODS:
            a.step()
    assert got[0] > 0 and len(got) > 1
    assert np.array_equal(a.state.x, b.state.x) and np.array_equal(a.q(), b.q())
    sa, sb = a.snapshot(), b.snapshot()
    assert sa["counters"] == sb["counters"] and sa["counters"]["budget_periods"] > 0
    assert a.last_error == b.last_error


def test_a_neighbour_with_no_sample_stops_the_round_and_step_says_so() -> None:
    a = SampledAgent(1, np.array([0.0, 1.0]), 1.0, 0.0, 0.0, TF,
                     np.array([0.0, 0.0, 0.3, 0.6, 2.2]), period=0.02, step="c")
    assert a.step_round(5) == [] and a.k == 0
    with pytest.raises(RuntimeError, match=r"neighbours \[2\] have no delivered sample"):
        a.step()


def test_a_round_without_the_compiled_step_is_none() -> None:
    a = SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, TF, np.array([0.0, 0.0, 0.3, 0.6, 2.2]),
                     period=0.02, step="python")
    a.start()
    assert a.step_round(5) == [] and a.k == 0
    assert math.isfinite(a.t)


def test_deliveries_of_a_link_it_does_not_have_are_refused() -> None:
    a = SampledAgent(1, np.array([0.0, 1.0]), 1.0, 0.0, 0.0, TF,
                     np.array([0.0, 0.0, 0.3, 0.6, 2.2]), period=0.02, step="c")
    row = [0.0, 0.0, 0.0, -1.0, *([0.0] * 10)]
    for link in (-1.0, 1.0):  # one link: index 0 only
        row[0] = link
        with pytest.raises(ValueError, match=r"link indices outside 0\.\.0"):
            a.deliver_rows(np.array([row]))
    row[0] = 0.0
    a.deliver_rows(np.array([row]))
    a.advance_links(0.0)  # taken into the link row by row, then usable
    assert a.missing_neighbours() == [] and a.links[2].received == 1
