"""The emulator's bounded sample of a link's delays (:class:`Reservoir`): exact count, mean,
min and max; every value kept up to its cap, a uniform sample of the stream past it."""

from __future__ import annotations

import numpy as np
from nhfleet.net.emulator_stats import Reservoir


class Small(Reservoir):
    CAP = 50


def test_up_to_its_cap_every_value_is_kept_in_order() -> None:
    r = Small(0)
    for x in range(50):
        r.append(float(x))
    assert list(r.values) == [float(x) for x in range(50)] and len(r) == 50


def test_past_its_cap_the_kept_values_are_a_uniform_sample_and_the_moments_exact() -> None:
    hist, means = np.zeros(10), []
    for seed in range(400):
        r = Small(seed)
        for x in range(5000):
            r.append(float(x))
        v = np.asarray(r.values)
        assert v.size == 50 and len(set(v.tolist())) == 50  # distinct: each value once
        assert r.count == 5000 and r.low == 0.0 and r.high == 4999.0
        assert r.total == sum(range(5000))
        hist += np.histogram(v, bins=10, range=(0, 5000))[0]
        means.append(v.mean())
    # each tenth of the stream holds a tenth of the sample (20,000 values: +-0.7 % is ~3.5
    # standard deviations), and the sample's mean is the stream's
    assert np.all(np.abs(hist / hist.sum() - 0.1) < 0.007), hist
    assert abs(np.mean(means) - 2499.5) < 4 * np.std(means) / np.sqrt(len(means))


def test_the_same_seed_keeps_the_same_values() -> None:
    a, b = Small(7), Small(7)
    for x in range(3000):
        a.append(x * 0.5)
        b.append(x * 0.5)
    assert list(a.values) == list(b.values)


def test_extend_is_append_one_by_one() -> None:
    """Chunks of any size, across the cap: the same kept values, moments and draws (the
    next replacement included) as appending each value."""
    rng = np.random.default_rng(5)
    for seed in range(30):
        a, b = Small(seed), Small(seed)
        values = rng.normal(size=3000).tolist()
        at = 0
        while at < len(values):
            m = int(rng.integers(0, 120))
            chunk = values[at:at + m]
            a.extend(chunk)
            for x in chunk:
                b.append(x)
            at += m
            assert (a.count, a.total, a.low, a.high, a._replace_at) == \
                (b.count, b.total, b.low, b.high, b._replace_at)
            assert list(a.values) == list(b.values)


def test_extend_same_keeps_the_count_moments_and_values_of_extend() -> None:
    """Copies of one value across the cap, in chunks: what ``extend`` keeps; and what
    comes after another value goes as it would (the replacements drawn from there)."""
    for x in (0.0, 1.5, -2.0):
        a, b = Small(3), Small(3)
        for m in (7, 30, 13, 0, 200, 1):
            a.extend_same(x, m)
            b.extend([x] * m)
            assert (a.count, a.total, a.low, a.high) == (b.count, b.total, b.low, b.high)
            assert list(a.values) == list(b.values)
        a.extend([x, 9.0])  # another value: extend_same of x goes the general way now
        a.extend_same(x, 5)
        assert a.count == b.count + 7 and a.high == 9.0 and len(a.values) == 50


def test_past_its_cap_extend_same_then_other_values_keep_a_uniform_sample() -> None:
    """2,000 zeros by extend_same (no draw past the cap), then 2,000 distinct values one by
    one: the kept sample holds each half of the stream in half (as all-append does)."""
    nonzero, spread = [], np.zeros(4)
    for seed in range(400):
        r = Small(seed)
        r.extend_same(0.0, 1000)
        r.extend_same(0.0, 1000)
        for x in range(1, 2001):
            r.append(float(x))
        v = np.asarray(r.values)
        assert v.size == 50 and r.count == 4000 and r.total == sum(range(1, 2001))
        nonzero.append(np.count_nonzero(v) / 50)
        spread += np.histogram(v[v > 0], bins=4, range=(0, 2000))[0]
    # 20,000 kept values: half from each half of the stream (+-1.5 % is ~4 standard
    # deviations), the later half spread evenly over its values
    assert abs(np.mean(nonzero) - 0.5) < 0.015, np.mean(nonzero)
    assert np.all(np.abs(spread / spread.sum() - 0.25) < 0.015), spread
