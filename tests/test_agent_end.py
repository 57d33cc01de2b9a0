"""An agent's end: its closing work waits for the run's end (realtime: the last period's
wall time; lockstep: the emulator's stop, once every final sample is in).

The robots that hear the last bundle first finish first; their closing work (a status with
a walk of the memory map, handled by the recorder and the launcher too) made the last
robots' final samples late, one after the other (48 robots at 50 Hz: 17 late, all of them
the final sample). ``Agent._quiet_until_the_end`` holds it, handling messages meanwhile.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

from nhfleet.agents.process import Agent
from nhfleet.net.lifecycle import StopFlag


def _agent(clock: str, end_in: float, **kw):
    pumped: list[float] = []
    period, K = 0.02, 50
    ns = SimpleNamespace(
        rc=SimpleNamespace(clock=clock, period_s=period, time_scale=1.0),
        go=SimpleNamespace(t0_wall=time.time() + end_in - K * period), K=K,
        stop=StopFlag(install_signals=False, watch_parent=False), stopped_by=None,
        _pump=lambda dt: (pumped.append(dt), time.sleep(min(dt, 0.01))), **kw)
    return ns, pumped


def test_a_realtime_agent_waits_for_the_end_of_the_last_period_handling_mail():
    ns, pumped = _agent("realtime", end_in=0.15)
    t0 = time.perf_counter()
    Agent._quiet_until_the_end(ns)
    assert time.perf_counter() - t0 >= 0.14
    assert pumped and all(0 < dt <= 0.151 for dt in pumped)


def test_a_lockstep_agent_waits_for_the_emulators_stop_handling_mail():
    """Lockstep: the emulator's stop (it comes once every final sample is in) ends the
    wait; a 100-robot fleet's last round took 0.28 s against 0.08-0.12 s for the rounds
    before it while the first robots to finish sent their closing statuses."""
    ns, pumped = _agent("lockstep", end_in=5.0)

    def pump(dt: float) -> None:
        pumped.append(dt)
        time.sleep(0.01)
        if len(pumped) == 5:
            ns.stopped_by = "end of run"

    ns._pump = pump
    t0 = time.perf_counter()
    Agent._quiet_until_the_end(ns)
    assert len(pumped) == 5 and time.perf_counter() - t0 < 0.5
    assert all(dt > 1.0 for dt in pumped)  # no deadline of the realtime end: the stop's


def test_a_stop_or_a_past_end_does_not_wait():
    for clock, end_in, stopped_by in (("lockstep", 5.0, "end of run"), ("realtime", -1.0, None),
                                      ("realtime", 5.0, "end of run")):
        ns, pumped = _agent(clock, end_in=end_in)
        ns.stopped_by = stopped_by
        t0 = time.perf_counter()
        Agent._quiet_until_the_end(ns)
        assert time.perf_counter() - t0 < 0.5 and not pumped
    ns, pumped = _agent("realtime", end_in=5.0)
    ns.stop.set("SIGTERM")
    Agent._quiet_until_the_end(ns)
    assert not pumped
