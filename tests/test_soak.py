"""``nhfleet soak``: its scenario, its plan of kills, how it judges gaps, memory and errors,
and a short real soak (a robot, the router, the emulator and the recorder each killed once).
"""

from __future__ import annotations

import json
import random
import subprocess
from pathlib import Path

import numpy as np
import pytest
from config_helpers import load_toml
from nhfleet.agents.errors import ConfigError
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import load_scenario, parse_scenario
from runtime_helpers import NHFLEET, REPO, kill_all, missed_while_down, processes_with

from nhfleet.procfs import Series
from nhfleet.soak import recorder_bytes_per_sample, soak_config, verdict
from nhfleet.soak.kills import Kill, Recovery, pick_robot, plan_kills, service_times


def test_the_soak_scenario_adds_loss_jitter_and_flaps_on_real_links() -> None:
    data = soak_config(load_toml("paper-case1-eq22"), minutes=0.5, loss=0.2, jitter_s=0.002,
                       flaps=6, seed=3)
    sc = parse_scenario(data)
    rc = load_runtime(sc)  # every outage names a link of the graph, or this refuses it
    assert sc.duration == 30.0 and rc.clock == "realtime"
    assert rc.network.loss_probability == 0.2 and len(rc.network.outages) == 6
    assert all(o.end_s > o.start_s for o in rc.network.outages)


# --- the plan of kills -----------------------------------------------------------------------

def test_services_are_killed_at_a_quarter_a_half_and_three_quarters_by_default() -> None:
    none = dict.fromkeys(("router", "emulator", "recorder"))
    assert service_times(600.0, none) == {"router": 150.0, "emulator": 300.0,
                                          "recorder": 450.0}
    assert service_times(600.0, {**none, "emulator": 0.0, "router": 40.0}) == {
        "router": 40.0, "recorder": 450.0}  # 0: never
    plan = plan_kills(600.0, 30.0, service_times(600.0, none))
    robots = [k.planned_s for k in plan if k.what == "robot"]
    assert robots == [40.0 + 30.0 * i for i in range(19)]  # up to 10 s before the end
    assert [k.what for k in plan if k.what != "robot"] == ["router", "emulator", "recorder"]
    assert plan_kills(600.0, 0.0, {}) == []


@pytest.mark.parametrize(("minutes", "given", "says"), [
    (0.5, {}, "--kill-router: a 30 s soak is too short"),
    (2.0, {"router": 5.0}, "--kill-router 5: must be at least 10 s"),
    (2.0, {"recorder": 115.0}, "--kill-recorder 115: must be at most 110 s"),
    (2.0, {"router": 50.0, "emulator": 52.0}, "at least 5 s apart"),
])
def test_service_kill_times_are_checked_up_front(minutes: float, given: dict[str, float],
                                                 says: str) -> None:
    with pytest.raises(ConfigError, match=says):
        service_times(minutes * 60.0, {**dict.fromkeys(("router", "emulator", "recorder")),
                                       **given})


def test_robots_are_killed_evenly_so_no_restart_budget_runs_out() -> None:
    rng, done = random.Random(1), []
    for _ in range(19):
        k = Kill("robot", 0.0)
        k.robot, k.at_s = pick_robot(rng, list(range(1, 17)), done), 0.0
        done.append(k)
    counts = np.bincount([k.robot for k in done])
    assert counts.max() == 2 and (counts[1:] >= 1).all()


def test_a_kill_is_back_when_its_log_says_so(tmp_path: Path) -> None:
    (tmp_path / "router.log").write_text("router listening on tcp/127.0.0.1:1\n")
    (tmp_path / "emulator.log").write_text("emulator: robot 3 restarted: resumes from t = 2\n")
    rec, router, robot = Recovery(tmp_path), Kill("router", 20.0), Kill("robot", 10.0, robot=3)
    robot.at_s = router.at_s = 1.0
    assert rec.back(robot, []) and not rec.back(robot, [robot])  # its second kill: not yet
    assert not rec.back(router, [])  # its first start's line only
    (tmp_path / "router.log").write_text("router listening on x\nrouter listening on x\n")
    assert rec.back(router, [])
    assert Recovery.restart_line(robot, "nhfleet run: agent-3 exited with code -9; "
                                 "restarting it (1 of 3)")
    assert not Recovery.restart_line(robot, "nhfleet run: agent-13 exited with code -9; "
                                     "restarting it (1 of 3)")


# --- the verdict ------------------------------------------------------------------------------

def _summary(gaps: dict[str, list[list[int]]], outages: list[dict[str, float]] | None = None
             ) -> dict:
    rec = {"period_s": 0.02, "t0_wall": 1000.0, "gaps": gaps}
    if outages:
        rec["router_outages"] = outages
    return {"recording": rec, "runtime": {"time_scale": 1.0}}


def test_gaps_are_explained_by_their_robots_kill_or_the_routers_outage_only() -> None:
    robot = Kill("robot", 10.0, robot=2, at_s=10.0, wall=1010.0, back_wall=1011.0)
    router = Kill("router", 20.0, at_s=20.0, wall=1020.0, back_wall=1020.5)
    recorder = Kill("recorder", 30.0, at_s=30.0, wall=1030.0, back_wall=1031.0)
    # robot 2: 10.00-10.98 s (its kill); robot 1: 20.0-21.0 s (in the outage), 30.0-30.1 s
    # (the recorder's window: lost, unexplained), 40 s (no kill near: unexplained)
    summary = _summary({"2": [[500, 549]], "1": [[1000, 1050], [1500, 1505], [2000, 2000]]},
                       [{"from_wall": 1020.0, "to_wall": 1021.0}])
    g = verdict.gaps(summary, [robot, router, recorder], t0=1000.0, n=2)
    assert g["missing_samples"] == 50 + 51 + 6 + 1
    assert g["unexplained"] == 7 and g["unexplained_by_robot"] == {"1": 7}
    assert robot.gap["missing_samples"] == 50 and robot.gap["unexplained"] == 0
    assert router.gap["missing_samples"] == 51 and router.gap["by"] == "the router's outage"
    assert recorder.gap["missing_samples"] == 6 and recorder.gap["unexplained"] == 6
    # robot 1's samples are not explained by robot 2's kill
    g = verdict.gaps(_summary({"1": [[500, 549]]}), [robot], t0=1000.0, n=2)
    assert g["unexplained"] == 50


def test_memory_is_flat_within_its_tolerance_and_the_recorder_may_grow_by_its_samples() -> None:
    def series(role: str, mb_per_s: float) -> Series:
        s = Series(1, role)
        for t in range(10, 130, 2):
            s.add(float(t), {"cpu_s": t / 10.0, "rss_mb": 50.0 + mb_per_s * t, "pss_mb": 20.0})
        return s

    flat, leak = series("agent 1", 0.001), series("emulator", 0.1)
    rows = {r["role"]: r for r in verdict.memory([flat, leak], 138.0, 800.0)}
    assert rows["agent 1"]["flat"] and not rows["emulator"]["flat"]
    assert rows["emulator"]["growth_mb"] == pytest.approx(0.1 * 58, rel=1e-6)
    # 800 samples/s for 58 s of 138 B each: 6.4 MB the recorder may hold on top
    (rec,) = verdict.memory([series("recorder", 0.1)], 138.0, 800.0)
    assert rec["flat"] and rec["expected_mb"] == pytest.approx(138.0 * 800 * 58 / 1e6)
    assert not verdict.memory([series("recorder", 0.5)], 138.0, 800.0)[0]["flat"]
    short = Series(2, "agent 2")
    short.add(0.0, {"cpu_s": 0.0, "rss_mb": 1.0, "pss_mb": 1.0})
    assert verdict.memory([short], 138.0, 800.0) == []  # too short to judge


def test_the_recorder_holds_a_bounded_number_of_bytes_per_sample() -> None:
    sc = load_scenario(REPO / "configs" / "paper-case1-eq22.toml")
    # z, q (5 floats), u, nu (3), the publish time (1), received and saturated (1 byte each)
    assert recorder_bytes_per_sample(sc, load_runtime(sc)) == 17 * 8 + 2


def test_errors_are_found_in_the_output_and_every_log(tmp_path: Path) -> None:
    (tmp_path / "agent-1.log").write_text("fine\nTraceback (most recent call last):\n")
    (tmp_path / "recorder.log").write_text("recorder: cannot write x: error 28\n")
    found = verdict.errors(["nhfleet run: the router exited", "x failed"], tmp_path)
    assert found == ["output: x failed", "agent-1.log: Traceback (most recent call last):",
                     "recorder.log: recorder: cannot write x: error 28"]


# --- a real soak ------------------------------------------------------------------------------

@pytest.mark.fleet
def test_a_short_soak_survives_a_robot_the_router_the_emulator_and_the_recorder(
        tmp_path: Path) -> None:
    cfg = tmp_path / "ring8.toml"
    made = subprocess.run([*NHFLEET, "scenario", "--robots", "8", "--graph", "ring-chords",
                           "--out", str(cfg)], capture_output=True, text=True, cwd=REPO)
    assert made.returncode == 0, made.stderr
    out = tmp_path / "soak"
    # 45 s: the router at 12 s, the emulator at 20 s, a robot at 25 s, the recorder at 30 s
    # (each waits until the one before was taken)
    proc = subprocess.run([*NHFLEET, "soak", str(cfg), "--minutes", "0.75", "--kill-every",
                           "15", "--kill-router", "12", "--kill-emulator", "20",
                           "--kill-recorder", "30", "--out", str(out)],
                          capture_output=True, text=True, timeout=400, cwd=REPO)
    report = json.loads((out / "soak.json").read_text())
    left = processes_with(report["prefix"])
    kill_all(report["prefix"])
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert report["verdict"] == {"ok": True, "failures": []}
    kills = report["kills"]
    assert sorted(k["what"] for k in kills) == ["emulator", "recorder", "robot", "router"]
    for k in kills:  # each one made, restarted by the launcher and back in the fleet
        assert k["at_s"] <= k["restart_s"] <= k["back_s"], k
    assert "nhfleet soak: killed router" in proc.stdout
    assert "the router exited with code -9; restarting it" in proc.stdout
    # what the recording says: the router's outage holds its gap, the robot's restart its
    # own; the emulator's and the recorder's deaths lost nothing
    summary = json.loads((out / "run" / "summary.json").read_text())
    rec = summary["recording"]
    by = {k["what"]: k["gap"] for k in kills}
    (outage,) = rec["router_outages"]
    # what the robots put while the recorder had no router came from their state caches
    assert by["router"]["missing_samples"] >= outage["missing_samples"]
    assert outage["samples_from_caches"] > 0, outage
    assert by["emulator"]["missing_samples"] == 0 and by["recorder"]["missing_samples"] == 0
    (restart,) = rec["restarts"]
    assert missed_while_down(np.load(out / "run" / "trajectory.npz"), restart) > 0
    assert summary["network"]["emulator_resumed"] is True
    assert report["gaps"]["unexplained"] == 0
    assert report["gaps"]["missing_samples"] == rec["missing_samples"] == sum(
        g["missing_samples"] for g in by.values())
    received = np.load(out / "run" / "trajectory.npz")["received"]
    assert received[-1].all()  # every robot's last sample
    assert report["lost_robots"] == [] and report["left_behind"] == [] and left == []
    assert report["totals"]["dropped_loss"] > 0  # the configured loss happened
    kinds = {k["kind"]: k for k in report["kinds"]}
    assert {"agent", "emulator", "recorder", "router"} <= set(kinds)
    assert kinds["router"]["processes"] == 2 and kinds["agent"]["processes"] == 9
    assert report["memory"] and all(m["flat"] for m in report["memory"])
    # every figure is there to judge again: one series per process, in time order
    assert len(report["series"]) == len(report["processes"])
    for s in report["series"].values():
        t = [p[0] for p in s["points"]]
        assert t == sorted(t) and all(p[2] > 0 for p in s["points"])
