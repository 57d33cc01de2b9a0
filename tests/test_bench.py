"""``nhfleet bench --json``: the document's schema on a tiny run (no timing is asserted)."""

from __future__ import annotations

import json
import subprocess

import pytest
from runtime_helpers import NHFLEET, REPO

pytestmark = pytest.mark.fleet

REALTIME_KEYS = {"n", "publish_lag_p99_ms", "missing", "lost", "cpu_ms_per_robot_period",
                 "agent_pss_mb", "delivery_error_p99_ms", "passed"}


def test_bench_json_has_every_section_and_field(tmp_path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [*NHFLEET, "bench", "--quick", "--sizes", "4", "--duration", "1", "--lockstep-n", "4",
         "--sections", "floor,realtime,lockstep,emulator,reference", "--json", str(out)],
        capture_output=True, text=True, timeout=600, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert {"machine", "floor", "realtime", "lockstep", "emulator", "reference"} <= set(doc)
    assert doc["machine"]["cpus"] >= 1
    floor = doc["floor"]
    for name in ("sleep_only", "fan_in_1", "fan_in_4"):
        assert floor[name]["cpu_ms_per_period"] > 0 and floor[name]["periods"] > 10
    # the bare loop really took the feeder's messages: about 4 per period
    assert floor["fan_in_4"]["received"] >= 2 * floor["fan_in_4"]["periods"]
    assert floor["sleep_only"]["received"] == 0
    row = doc["realtime"][0]
    assert REALTIME_KEYS <= set(row) and row["n"] == 4
    # a real run happened: every sample in, nothing lost, CPU and memory measured
    assert row["missing"] == 0 and row["lost"] == 0
    assert row["cpu_ms_per_robot_period"] > 0 and row["agent_pss_mb"] > 0
    # where the CPU went, per process role, polled from /proc beside the run (in clock
    # ticks, 10 ms: a second of 4 robots is too short to compare with their own figure)
    by_role = row["cpu_ms_per_robot_period_by_role"]
    assert {"agent", "emulator", "recorder", "router"} <= set(by_role), by_role
    assert all(v >= 0 for v in by_role.values())
    assert 0 < row["machine_busy_share"] <= 1
    # and an agent's own split: its main thread's phases, the rest of its CPU beside them
    _assert_agent_phases(row["agent_cpu_us_per_period_by_phase"])
    assert isinstance(row["passed"], bool)
    ls = doc["lockstep"]
    assert ls["zenoh_rtt"]["count"] > 0 and ls["zenoh_rtt"]["rtt_p50_ms"] > 0
    assert {r["case"] for r in ls["runs"]} >= {"paper-case1-eq22", "paper-case2-eq31-tau0.5"}
    assert all(r["speedup"] > 0 for r in ls["runs"])
    # the hub floor ran: 4 bare robot processes answered every grant
    hub = ls["hub_floor"]["4"]
    assert hub["robots"] == 4 and hub["grants"] >= 10 and hub["grant_wall_s"] > 0
    assert all(r["hub_floor_speedup"] > 0 for r in ls["runs"])
    # a quick lockstep run can come and go between two polls: its roles are those seen
    for r in ls["runs"]:
        by = r["cpu_ms_per_robot_period_by_role"]
        assert by is None or all(v >= 0 for v in by.values()), r
        _assert_agent_phases(r["agent_cpu_us_per_period_by_phase"])
    emu = doc["emulator"]
    assert emu["emulator_deliveries_per_s"] > 0 and emu["raw_msgs_per_s"] > 0
    ref = doc["reference"]
    assert ref and {"n", "law", "wall_s", "passed"} <= set(ref[0])


def _assert_agent_phases(phases: dict[str, float]) -> None:
    """An agent's CPU per period by phase: every phase measured (a robot takes, integrates
    and puts every period), the rest of its process's CPU not negative."""
    assert set(phases) == {"take", "integrate", "put", "other"}, phases
    assert all(phases[k] > 0 for k in ("take", "integrate", "put")), phases
    assert phases["other"] > -1.0, phases  # us: the two clocks' rounding at most
