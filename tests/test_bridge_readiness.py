"""What the real ArduRover SITL showed on its way to ready, against the emulated Rover of
tests/vehicles.py (written to the same facts).

A fresh SITL's accelerometers are uncalibrated: its pre-arm check fails for good, it says
"PreArm: 3D Accel calibration needed" every 30 s, and it never arms. The bridge waited, as
it must (it never disables a check), but said only "waiting for the pre-arm checks to pass",
and when the run ended its final status said ``done``: ``summary.json`` had a bridge "done"
with 0 setpoints, not failed, for a vehicle that never drove.
"""

from __future__ import annotations

import pytest
from bridge_helpers import FakeFleet, command_for, finish, start_bridge, wait_for
from nhfleet.net.wire import Stop
from runtime_helpers import free_port
from vehicles import ROVER, Vehicle

CHECK = "3D Accel calibration needed"


@pytest.fixture
def fleet(request):
    f = FakeFleet(request.node.name[:20])
    yield f
    f.close()


@pytest.mark.fleet
def test_a_vehicle_that_never_passes_pre_arm_is_named_and_fails_the_bridge(fleet, tmp_path
                                                                          ) -> None:
    with Vehicle(free_port(), ROVER, ekf_delay_s=0.5, prearm_failure=CHECK,
                 prearm_every_s=1.0) as v:
        fleet.command(*command_for(0.5, 0.2))
        proc = start_bridge(fleet, v, tmp_path, "--arm")
        try:
            # the waiting status names the failing check in the vehicle's words
            wait_for(lambda: any(CHECK in (s.get("detail") or "") for s in fleet.statuses),
                     20, "a waiting status naming the failing check", proc)
            waiting = next(s for s in fleet.statuses if CHECK in (s.get("detail") or ""))
            assert waiting["state"] == "waiting", waiting
            assert any(CHECK in w for w in waiting["waiting_for"]), waiting
            fleet.session.put(fleet.keys.control_stop, Stop(reason="end of run").to_wire())
            proc.wait(20)
        finally:
            out = finish(proc)
    assert not v.armed and not v.accepted() and not [c for c in v.commands if c.command == 400], out
    final = fleet.statuses[-1]
    assert final["state"] == "error", (final, out)
    assert "never ready" in final["detail"] and CHECK in final["detail"], final["detail"]
    assert any("never ready" in e for e in final["errors"]), final
    assert proc.returncode == 1, out
    assert f'the vehicle says "PreArm: {CHECK}"' in out and "Traceback" not in out, out
