"""A fleet's statuses stay near STATUS_FLEET_RATE_HZ a second, whatever its size, spread
over the interval rather than all at once."""

import math
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from nhfleet.agents.reporting import (
    MEMORY_FLEET_RATE_HZ,
    MEMORY_INTERVAL_S,
    STATUS_FLEET_RATE_HZ,
    STATUS_INTERVAL_S,
    Reporting,
    memory_interval_s,
    status_interval_s,
)


@pytest.mark.parametrize("n", [1, 4, 16, 100])
def test_small_fleets_report_once_a_second(n: int) -> None:
    assert status_interval_s(n) == STATUS_INTERVAL_S == 1.0


@pytest.mark.parametrize("n", [101, 250, 1000, 5000])
def test_large_fleets_keep_the_fleet_rate(n: int) -> None:
    assert status_interval_s(n) > STATUS_INTERVAL_S
    assert n / status_interval_s(n) == pytest.approx(STATUS_FLEET_RATE_HZ)


def test_a_thousand_robots_report_every_ten_seconds() -> None:
    assert status_interval_s(1000) == pytest.approx(10.0)


def _agent(robot: int, n: int, running: bool = True) -> SimpleNamespace:
    return SimpleNamespace(robot=robot, sc=SimpleNamespace(n=n), running=running,
                           next_status=0.0, _memory_at=-math.inf,
                           _memory_cache=(-1.0, -1.0))


@pytest.mark.parametrize("n", [4, 32, 1000])
def test_the_first_periodic_statuses_spread_over_the_interval(n: int) -> None:
    """Robot i's first periodic status (and so its memory reading) comes (i - 1) / N of
    the interval after go: no moment where the whole fleet reads its memory at once."""
    due = []
    for i in range(1, n + 1):
        a = _agent(i, n)
        # each from the moment of its own go: the loop's own time (1,000 agents on a
        # loaded machine: ~10 ms) is not the stagger's
        before = time.time()
        Reporting._stagger_statuses(a)
        due.append(a.next_status - before)
    interval = status_interval_s(n)
    gaps = np.diff(due)
    assert due[0] == pytest.approx(0.0, abs=0.05)
    assert np.all(gaps > 0) and max(due) < interval
    assert np.allclose(gaps, interval / n, atol=0.02 * interval)


@pytest.mark.skipif(not Path("/proc/self/smaps_rollup").exists(), reason="Linux only")
def test_memory_is_read_by_the_periodic_statuses_not_at_go() -> None:
    a = _agent(1, 4, running=False)  # the status at go: running is set after it
    assert Reporting._memory(a, final=False) == (-1.0, -1.0)
    a.running = True
    pss, rss = Reporting._memory(a, final=False)
    assert pss > 0 and rss > 0
    a._memory_cache = (-2.0, -2.0)  # within the interval: the reading is kept
    assert Reporting._memory(a, final=False) == (-2.0, -2.0)
    assert Reporting._memory(a, final=True)[0] > 0  # the last status reads it again


@pytest.mark.skipif(not Path("/proc/self/smaps_rollup").exists(), reason="Linux only")
def test_the_first_reading_comes_a_memory_interval_after_go() -> None:
    """Not at the first periodic status, a second or less after go: a short run reads its
    memory once, at its last status."""
    a = _agent(1, 4)
    Reporting._stagger_statuses(a)
    assert Reporting._memory(a, final=False) == (-1.0, -1.0)
    a._memory_at -= memory_interval_s(4)  # as if the interval had passed since go
    assert Reporting._memory(a, final=False)[0] > 0


def test_a_realtime_emulator_freezes_its_start_up_and_keeps_the_thresholds() -> None:
    code = ("import gc; from nhfleet.net.scheduling import settle_gc, GC_YOUNG_THRESHOLD\n"
            "t = gc.get_threshold(); settle_gc(young_threshold=None)\n"
            "assert gc.get_threshold() == t and gc.get_freeze_count() > 0, t\n"
            "settle_gc(); assert gc.get_threshold()[0] == GC_YOUNG_THRESHOLD\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.parametrize("n", [1, 32, 100, 1000])
def test_a_fleet_reads_its_memory_at_most_ten_times_a_second(n: int) -> None:
    assert memory_interval_s(n) >= MEMORY_INTERVAL_S
    assert n / memory_interval_s(n) <= MEMORY_FLEET_RATE_HZ + 1e-9
    assert memory_interval_s(1000) == pytest.approx(100.0)
