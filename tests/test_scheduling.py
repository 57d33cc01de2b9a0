"""``nhfleet.net.scheduling``: a yielding recorder can take a share again when it falls behind."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from runtime_helpers import REPO

_PROBE = """
import os, threading, time
from nhfleet.net.scheduling import can_leave_idle, catch_up_cpu, yield_cpu_recoverably
how = yield_cpu_recoverably()
threading.Thread(target=time.sleep, args=(1.0,), daemon=True).start()  # a second thread
time.sleep(0.05)
tids = [int(t) for t in os.listdir("/proc/self/task")]
print(how, can_leave_idle())
print(*sorted({os.sched_getscheduler(t) for t in tids}))
catch_up_cpu(True)
print(*sorted({os.sched_getscheduler(t) for t in tids}),
      *sorted({os.getpriority(os.PRIO_PROCESS, t) for t in tids}))
catch_up_cpu(False)
print(*sorted({os.sched_getscheduler(t) for t in tids}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling classes")
def test_the_recorder_leaves_idle_while_behind_and_yields_again() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=REPO, capture_output=True,
                         text=True, timeout=30, check=True).stdout.split("\n")
    how, able = out[0].split()
    if able == "False":
        # no privilege to come back from SCHED_IDLE: it never went there
        assert how == "nice 19" and out[1] == str(os.SCHED_OTHER)
        return
    assert how == "SCHED_IDLE" and out[1] == str(os.SCHED_IDLE)
    # behind: every thread (the Zenoh ones fill the mailbox) on a normal share, nice 0
    assert out[2].split() == [str(os.SCHED_OTHER), "0"]
    assert out[3] == str(os.SCHED_IDLE)
