"""Where a fleet's CPU went: per process role from ``/proc`` (``RoleCpu``), and within an
agent by phase from its statuses (``agent_phases``), as the bench reports them."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import pytest

from nhfleet.bench_fleet import RoleCpu, agent_phases

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")

BURN = "import time\nt = time.time()\nwhile time.time() - t < 0.8:\n    pass\n"


def test_a_process_of_the_fleet_is_counted_under_its_role_and_others_are_not() -> None:
    marker = f"nhtest/{uuid.uuid4().hex[:8]}"
    watch = RoleCpu(marker, interval=0.1)
    watch.start()
    t0 = time.time()
    ours = subprocess.Popen([sys.executable, "-c", BURN, marker])
    theirs = subprocess.Popen([sys.executable, "-c", BURN, "someone-else"])
    ours.wait(), theirs.wait()
    t1 = time.time()
    watch.stop()
    win = watch.window(t0, t1)
    assert win is not None
    # one busy loop of ~0.8 s, counted as "other" (no nhfleet title); the other not at all
    assert set(win["cpu_s"]) == {"other"}, win
    assert 0.3 < win["cpu_s"]["other"] < 1.2, win
    assert 0 < win["machine_busy_share"] <= 1


def test_the_window_interpolates_between_polls() -> None:
    watch = RoleCpu("x")
    watch.samples = [(0.0, {"agent": 0.0}, 0.0, 0.0), (1.0, {"agent": 1.0}, 1.0, 2.0),
                     (2.0, {"agent": 3.0, "emulator": 1.0}, 3.0, 4.0)]
    win = watch.window(0.5, 1.5)
    assert win is not None
    assert win["cpu_s"] == pytest.approx({"agent": 1.5, "emulator": 0.5})
    assert win["machine_busy_share"] == pytest.approx(1.5 / 2.0)
    assert watch.window(-1.0, 1.0) is None and watch.window(1.0, 3.0) is None


def test_an_agents_phases_are_per_period_and_the_rest_is_its_other_cpu() -> None:
    def agent(take: float, cpu: float, periods: int = 1000) -> dict:
        return {"cpu_phases_s": {"take": take, "integrate": 0.2, "put": 0.05},
                "cpu_s": cpu, "periods": periods}

    # us per period; the median over the robots; a robot without the figures left out
    got = agent_phases({"1": agent(0.1, 0.5), "2": agent(0.3, 0.7), "3": agent(0.2, 0.6),
                        "4": {"cpu_s": 1.0, "periods": 10}})
    assert got == pytest.approx({"take": 200.0, "integrate": 200.0, "put": 50.0,
                                 "other": 150.0})
    assert agent_phases({"1": {"cpu_s": 1.0, "periods": 10}}) is None
    assert agent_phases({}) is None
