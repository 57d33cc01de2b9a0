"""``RoleCpu``: where a fleet's CPU went, per process role, from ``/proc`` (the bench)."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import pytest

from nhfleet.bench_fleet import RoleCpu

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
