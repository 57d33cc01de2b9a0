"""One robot's sampled-data controller (nhfleet.agents.sampled), without the network.

The agent process feeds :class:`SampledAgent` what the emulator delivered; here the
deliveries are made in-process with the same rule (``td = t + tau_ij``), which checks the
holds themselves: the first-order hold is O(h^2), the zero-order hold O(h) (ERRATA 5).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nhfleet.agents.chained import Transform
from nhfleet.agents.reporting import _all_finite
from nhfleet.agents.sampled import NeighbourLink, Sample, SampledAgent
from nhfleet.net.config.scenario import load_scenario
from runtime_helpers import CONFIGS, lockstep_in_process

from nhfleet.reference import solve_reference


def test_foh_extrapolates_from_the_delivery_time():
    link = NeighbourLink(2, 0.5)
    link.add(Sample(td=1.5, t=1.0, z=(1.0,) * 5, zdot=(2.0,) * 5, seq=50))
    link.add(Sample(td=1.0, t=0.5, z=(0.0,) * 5, zdot=(1.0,) * 5, seq=25))
    link.advance(1.2)  # only the sample delivered at 1.0 is usable
    assert link.current.seq == 25
    assert np.allclose(link.value(1.3, "foh"), 0.3)
    assert np.allclose(link.value(1.3, "zoh"), 0.0)
    link.advance(1.5)
    assert link.current.seq == 50 and np.allclose(link.value(1.6, "foh"), 1.2)


def test_a_real_sample_replaces_the_history_at_the_same_time():
    link = NeighbourLink(1, 1.0)
    link.add(Sample(td=0.0, t=0.0, z=(1.0,) * 5, zdot=(9.0,) * 5, seq=0))
    link.add(Sample(td=0.0, t=0.0, z=(1.0,) * 5, zdot=(0.0,) * 5, seq=-1))
    link.advance(0.0)
    assert link.current.seq == 0
    with pytest.raises(RuntimeError, match="no sample of robot 3"):
        NeighbourLink(3, 1.0).value(0.0, "foh")


def test_a_delivery_added_by_its_fields_is_the_sample_added_whole():
    """``add_fields`` (a lockstep agent's ~100 deliveries a round, no Sample made of each)
    queues what ``add`` of the same Sample queues: the same rows, the same current."""
    samples = [Sample(td=1.0, t=0.5, z=(0.5,) * 5, zdot=(1.0,) * 5, seq=25),
               Sample(td=0.8, t=0.4, z=(0.4,) * 5, zdot=(2.0,) * 5, seq=20),
               Sample(td=1.0, t=0.6, z=(0.6,) * 5, zdot=(3.0,) * 5, seq=30)]
    whole, fields = NeighbourLink(2, 0.5), NeighbourLink(2, 0.5)
    for s in samples:
        whole.add(s)
        fields.add_fields(s.td, s.t, s.seq, s.z, s.zdot)
    assert whole.pending == fields.pending
    def whole_of(s: Sample) -> tuple:  # every field (a Sample compares td and t only)
        return (s.td, s.t, s.z, s.zdot, s.seq)

    assert [whole_of(NeighbourLink.sample_of(r)) for r in sorted(fields.pending)] == \
        [whole_of(s) for s in sorted(samples, key=lambda s: (s.td, s.t))]
    for link in (whole, fields):
        link.advance(1.0)
    assert whole_of(whole.current) == whole_of(fields.current) == whole_of(samples[2])
    assert not fields.pending


def _simulate(name: str, hold: str, h: float, duration: float) -> float:
    """Max z error against the reference of an in-process sampled fleet."""
    Z = lockstep_in_process(name, hold, duration, h, require_regular=True)
    sc = load_scenario(CONFIGS / f"{name}.toml")
    K = Z.shape[0] - 1
    ref = _reference(name)
    idx = np.rint(np.arange(K + 1) * h / sc.output_dt).astype(int)
    return float(np.abs(Z - ref.z[idx]).max())


@functools.cache
def _reference(name: str):
    return solve_reference(load_scenario(CONFIGS / f"{name}.toml"), "z")


def test_first_order_hold_is_second_order():
    e1 = _simulate("paper-case1-eq22", "foh", 0.02, 1.6)
    e2 = _simulate("paper-case1-eq22", "foh", 0.01, 1.6)
    assert e1 < 2e-3 and 3.0 < e1 / e2 < 5.5, (e1, e2)


def test_zero_order_hold_is_first_order():
    e1 = _simulate("paper-case1-eq22", "zoh", 0.04, 1.6)
    e2 = _simulate("paper-case1-eq22", "zoh", 0.02, 1.6)
    assert 1.6 < e1 / e2 < 2.6, (e1, e2)


def test_saturated_fallback_respects_the_wheel_limits():
    tf = Transform()
    q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])
    agent = SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, tf, q0, period=0.1,
                         nu_limit=np.array([1.0, 2.0, 3.0]))

    def wild(t, st):  # an input whose wheel rates are far beyond the limits
        return np.array([[50.0, 1e4, -1e4]])

    new = agent._saturated_step(0.0, 0.1, wild).q()[0]
    assert np.all(np.isfinite(new))
    assert abs(new[3] - q0[3]) <= 2.0 * 0.1 + 1e-9 and abs(new[4] - q0[4]) <= 3.0 * 0.1 + 1e-9
    assert abs(new[3] - q0[3]) > 0.1  # it did move, at the limit


def test_a_rounds_sample_map_is_the_sample_messages_fields(monkeypatch):
    """A lockstep round's element (``Reporting._sample_map``, built at once from the
    compiled period's floats) is the sample message's map, key for key in the same order,
    after a compiled period and on the vector-by-vector path alike."""
    import dataclasses
    import time

    from nhfleet.agents.reporting import Reporting
    from nhfleet.net.config.runtime import load_runtime
    from nhfleet.net.lockstep import simulate_lockstep

    sc = load_scenario(CONFIGS / "paper-case2-eq31-tau0.5.toml")
    sc = dataclasses.replace(sc, duration=0.4)
    kept = {}
    simulate_lockstep(sc, load_runtime(sc), step="c",
                      on_period=lambda k, agents: kept.setdefault(k, agents) if k == 10 else None)

    class Host(Reporting):
        def __init__(self, core):
            self.core, self.robot, self._saturated_last = core, core.robot, False
            self._last_finite, self.unpublishable = None, 0

    monkeypatch.setattr(time, "time", lambda: 1.5e9)
    for core in kept[10]:
        core.stale = [3] if core.robot == 1 else []
        cached = core._cached
        for final in (False, True):
            host = Host(core)
            core._cached = cached
            assert core.sample_values() is not None  # the compiled period's own floats
            fast = host._sample_map(final)
            assert list(fast.items()) == list(host._sample(final).fields_map().items())
            core._cached = None  # its values no longer describe the state: the slow path
            assert host._sample_map(final) == fast


@settings(max_examples=400, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=30)
       | st.lists(st.sampled_from([1.7e308, -1.7e308, 1.0, math.inf, -math.inf, math.nan]),
                  max_size=8))
def test_a_samples_finiteness_test_is_the_test_of_each_value(values: list[float]) -> None:
    """The sum's shortcut (agents.reporting._all_finite) decides as testing every value
    would, finite terms whose sum overflows included: a neighbour never gets inf or nan."""
    assert _all_finite(values) == all(map(math.isfinite, values))
    assert _all_finite(tuple(values)) == all(map(math.isfinite, values))


def test_angles_come_from_the_c_library_the_same_bits_on_every_cpu():
    """``agents/libm.py``: numpy's SIMD ``arctan2`` and ``arctan`` round differently on
    different CPUs (an AMD EPYC with AVX-512: ``np.arctan2(1, -0.7)`` one ulp above the C
    library's); the inverse transformation (3) and the ``(A, B)`` chart take the C
    library's, elementwise. Robot 3 of paper Case 1, z0 = (-0.5, 0, 0, 4, -2.3): beta1 is
    ``atan2(1, (1 + B) / (2 A))`` with A = -4, B = 4.6, as ``math.atan2`` gives it."""
    from nhfleet.agents import libm

    rng = np.random.default_rng(1)
    y, x = rng.uniform(-5, 5, 2000), rng.uniform(-5, 5, 2000)
    got = libm.atan2(y, x)
    assert got.dtype == float and got.shape == (2000,)
    assert got.tolist() == [math.atan2(a, b) for a, b in zip(y, x, strict=True)]
    assert libm.atan(x).tolist() == [math.atan(b) for b in x]
    assert libm.atan2(1.0, np.array([[-0.7]])).shape == (1, 1)
    sc = load_scenario(CONFIGS / "paper-case1-eq22.toml")
    assert sc.q0[2, 3] == math.atan2(1.0, (1 + 4.6) / (2 * -4.0))
