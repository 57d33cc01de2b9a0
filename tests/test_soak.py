"""``nhfleet soak``: a short real soak (one robot killed and restarted), and its scenario."""

from __future__ import annotations

import json
import subprocess

import pytest
from config_helpers import load_toml
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import parse_scenario
from runtime_helpers import NHFLEET, REPO

from nhfleet.soak import soak_config


def test_the_soak_scenario_adds_loss_jitter_and_flaps_on_real_links() -> None:
    data = soak_config(load_toml("paper-case1-eq22"), minutes=0.5, loss=0.2, jitter_s=0.002,
                       flaps=6, seed=3)
    sc = parse_scenario(data)
    rc = load_runtime(sc)  # every outage names a link of the graph, or this refuses it
    assert sc.duration == 30.0 and rc.clock == "realtime"
    assert rc.network.loss_probability == 0.2 and len(rc.network.outages) == 6
    assert all(o.end_s > o.start_s for o in rc.network.outages)


@pytest.mark.fleet
def test_a_short_soak_kills_restarts_and_reports(tmp_path) -> None:
    out = tmp_path / "soak"
    proc = subprocess.run([*NHFLEET, "soak", "configs/paper-case1-eq22.toml", "--minutes",
                           "0.4", "--kill-every", "6", "--out", str(out)],
                          capture_output=True, text=True, timeout=240, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads((out / "soak.json").read_text())
    assert report["kills"] and len(report["restarts"]) == len(report["kills"])
    assert report["lost_robots"] == []
    roles = {p["role"] for p in report["processes"]}
    assert {"emulator", "recorder", "router"} <= roles and any(r.startswith("agent") for r in
                                                               roles)
    assert report["totals"]["dropped_loss"] > 0  # the configured loss happened
