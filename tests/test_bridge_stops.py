"""Stops that brake, on every cause (issue 17, defect 1).

Rover's HOLD only zeroes the throttle and centres the steering: the vehicle coasts (SITL:
from 1 m/s below 0.1 m/s after 4.25 s), while zero setpoints streamed in GUIDED brake (1.43
s). The emulated Rover of tests/vehicles.py does both; here the real bridge process drives
it at 1 m/s and each cause stops it: the vehicle must be below 0.1 m/s within 1.6 s of the
stop's first zero setpoint, and HOLD must come only once it stands still (< 0.05 m/s). The
bridge's own record of the stop (cause, time to standstill, HOLD asked and confirmed) is in
its status, the last one at the end.
"""

from __future__ import annotations

import signal
import time

import pytest
from bridge_helpers import (
    FakeFleet,
    command_for,
    finish,
    first_below,
    speed_at,
    start_bridge,
    wait_for,
)
from nhfleet.net.wire import State
from runtime_helpers import free_port
from vehicles import GUIDED, HOLD, ROVER, Vehicle

pytestmark = pytest.mark.fleet

#: The issue's bound: from 1 m/s below 0.1 m/s within this long of the stop, s.
STOP_BOUND_S = 1.6


@pytest.fixture
def fleet(request):
    f = FakeFleet(request.node.name[:20])
    yield f
    f.close()


def _at_full_speed(v: Vehicle, proc) -> None:
    """Driving straight at 1 m/s, the step response settled (SITL: 1.00 from ~4 s)."""
    wait_for(lambda: v.armed and v.mode == GUIDED and len(v.accepted()) > 5, 20, "driving",
             proc)
    first = v.accepted()[0].tw
    wait_for(lambda: time.time() > first + 5.0 and 0.95 < v.track[-1].speed < 1.05, 15,
             "1 m/s", proc)


# a loaded machine may starve this test's own state publisher past the stale limit just
# before the cause: the vehicle is then already braking for that (a real stale stop)
@pytest.mark.flaky(reruns=2, reruns_delay=2)
@pytest.mark.parametrize("cause", ["end", "stale", "estop", "geofence", "sigint"])
def test_a_stop_from_full_speed_brakes_then_holds(fleet: FakeFleet, tmp_path, cause) -> None:
    extra = ["--arm", "--max-speed", "1.5"]
    if cause == "geofence":  # reached after ~10 m: at full speed by then
        extra += ["--geofence-circle", "0", "0", "12"]
    with Vehicle(free_port(), ROVER, ekf_delay_s=0.3) as v:
        fleet.command(*command_for(1.0, 0.01))
        proc = start_bridge(fleet, v, tmp_path, *extra)
        try:
            _at_full_speed(v, proc)
            t_cause = time.time()
            if cause == "end":
                fleet.publishing.clear()
                time.sleep(0.05)
                fleet.session.put(fleet.keys.state(1), State(
                    robot=1, seq=fleet.seq + 1, t=time.time() - fleet.t0_wall, z=(0.0,) * 5,
                    q=fleet.q, zdot=(0.0,) * 5, u=(0.0,) * 3, nu=fleet.nu, last=True,
                    tw=time.time()).to_wire())
            elif cause == "stale":
                fleet.publishing.clear()
            elif cause == "estop":
                fleet.estop(True)
            elif cause == "sigint":
                proc.send_signal(signal.SIGINT)
            wait_for(lambda: v.first_mode_after(HOLD, t_cause) is not None, 30, "HOLD", proc)
            if cause in ("end", "sigint"):
                proc.wait(10)
            else:
                wait_for(lambda: (fleet.statuses[-1].get("stop") or {}).get("phase") == "held",
                         5, "the stop held, in the status", proc)
        finally:
            out = finish(proc)
    # the stop of this cause: the bridge's record of it (a loaded machine may starve the
    # test's publisher past the stale limit once before: a stop of its own, then re-engaged)
    stop = fleet.statuses[-1]["stop"]
    assert stop["cause"] == {"sigint": "signal"}.get(cause, cause), (stop, out)
    assert stop["at"] >= t_cause - 0.05, (stop, t_cause)  # not a stop begun before it
    zeros = [s for s in v.setpoints if s.tw >= max(t_cause, stop["at"] - 0.01)
             and s.vx == 0.0]
    assert zeros, out
    t_stop = zeros[0].tw
    assert speed_at(v, t_stop) > 0.9, (speed_at(v, t_stop), out)  # a stop from full speed
    below = first_below(v, 0.1, t_stop)
    assert below is not None and below - t_stop < STOP_BOUND_S, (below and below - t_stop)
    hold_at = v.first_mode_after(HOLD, t_stop)
    assert hold_at is not None and hold_at > below, out
    print(f"stop ({cause}) from {speed_at(v, t_stop):.2f} m/s: < 0.1 m/s after "
          f"{below - t_stop:.2f} s, < 0.05 after {first_below(v, 0.05, t_stop) - t_stop:.2f} s, "
          f"HOLD at {hold_at - t_stop:.2f} s")
    assert speed_at(v, hold_at) < 0.06, speed_at(v, hold_at)  # HOLD only once standing
    # zeros at the stream rate while it braked, in GUIDED
    braking = [s for s in zeros if s.tw < hold_at]
    assert len(braking) >= 10 and all(s.accepted for s in braking), len(braking)
    # the bridge's record of it, in its status (the last one at the end)
    assert stop["phase"] == "held" and not stop["bound_reached"], stop
    assert 1.0 < stop["standstill_after_s"] < 2.5, stop
    assert stop["hold_asked_after_s"] <= stop["hold_confirmed_after_s"] < 3.0, stop
    assert stop["speed_at_start_m_s"] > 0.9, stop
    if cause in ("end", "sigint"):
        assert proc.returncode == 0 and fleet.statuses[-1]["state"] == "done", out


def test_hold_at_the_bound_says_how_fast_the_vehicle_still_was() -> None:
    """A stop begun slowly on the real SITL (0.35 m/s in reverse) coasted below Rover's own
    stop speed and was at 0.051 m/s at the 3 s bound: the record says so (pure)."""
    from nhfleet.bridge.stopping import BRAKE_BOUND_S, StopRecord, brake_step

    stop, t = StopRecord(cause="end", reason="end of the run", at=100.0), 100.0
    while stop.phase == "braking":
        t += 0.05
        speed = max(0.051, 0.1 - 0.02 * (t - 100.0))  # coasting, never quite standing
        act = brake_step(stop, t, speed, t - 0.01, False, True, False)
    assert act.ask_hold and stop.bound_reached and stop.standstill_after_s is None, stop
    assert stop.hold_asked_after_s >= BRAKE_BOUND_S and stop.speed_at_hold_m_s == 0.051, stop
    quick = StopRecord(cause="stale", reason="stale", at=0.0)
    brake_step(quick, 1.8, 0.04, 1.79, False, True, False)
    assert quick.standstill_after_s == 1.8 and quick.speed_at_hold_m_s == 0.04, quick
    assert not quick.bound_reached and "speed_at_hold_m_s" in quick.to_json()
