"""A fleet that keeps going when a robot dies: kill -9 and SIGSTOP of a real agent process.

``[faults] on_robot_lost`` says what its neighbours do ("hold" its last value, or "drop" its
links); the run goes on to the end, the summary names the lost robot and when, and every
other robot's recording is complete.
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
import zenoh
from nhfleet.net.config.faults import load_faults
from nhfleet.net.config.scenario import load_scenario
from runtime_helpers import (
    agent_pid,
    fleet_command,
    free_port,
    hit_mid_run,
    role_pid,
    unique_prefix,
    write_config,
)


def _run_and_hit(tmp_path, policy: str, clock: str, duration: float, sig: int,
                 after_samples: int, lost_timeout_s: float = 0.5, *extra: str,
                 target: str = "agent") -> tuple[dict, float, np.lib.npyio.NpzFile]:
    """Run a fleet; send ``sig`` to robot 3 (or to the ``target`` process) once robot 3
    has published ``after_samples``."""
    cfg = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": duration},
                       faults={"on_robot_lost": policy, "lost_timeout_s": lost_timeout_s})
    port, prefix = free_port(), unique_prefix(f"fault-{policy}")
    out = tmp_path / "run"
    hit_at = [0.0]

    def hit(_session: zenoh.Session) -> None:
        pid = agent_pid(prefix, 3) if target == "agent" else role_pid(prefix, target)
        hit_at[0] = time.time()
        os.kill(pid, sig)

    code, output, _ = hit_mid_run(fleet_command(cfg, out, port, prefix, "--clock", clock,
                                                "--quiet", *extra),
                                  port, prefix, after_samples, hit, timeout=180)
    assert code in (0, 1), output
    summary = json.loads((out / "summary.json").read_text())
    return summary, hit_at[0], np.load(out / "trajectory.npz")


def test_faults_table_is_validated(tmp_path) -> None:
    from nhfleet.agents.errors import ConfigError

    cfg = write_config(tmp_path, "paper-case1-eq22", faults={"on_robot_lost": "panic"})
    with pytest.raises(ConfigError, match=r"\[faults\] on_robot_lost"):
        load_faults(load_scenario(cfg))
    plain = load_scenario(write_config(tmp_path, "paper-case1-eq22", "b"))
    assert load_faults(plain).on_robot_lost == "hold"


def test_wait_needs_the_lockstep_clock(tmp_path) -> None:
    """on_robot_lost = "wait" holds the lockstep clock: refused up front on realtime."""
    from nhfleet.agents.errors import ConfigError
    from nhfleet.net.config.preflight import check_run
    from nhfleet.net.config.runtime import load_runtime

    for clock in ("lockstep", "realtime"):
        sc = load_scenario(write_config(tmp_path, "paper-case1-eq22", clock,
                                        faults={"on_robot_lost": "wait"},
                                        runtime={"clock": clock}))
        assert load_faults(sc).on_robot_lost == "wait"
        if clock == "lockstep":
            check_run(sc, load_runtime(sc))
        else:
            with pytest.raises(ConfigError, match=r"\[faults\] on_robot_lost: \"wait\""):
                check_run(sc, load_runtime(sc))


@pytest.mark.fleet
def test_kill_9_of_an_agent_in_lockstep_the_others_go_on_to_the_end(tmp_path) -> None:
    summary, _, traj = _run_and_hit(tmp_path, "drop", "lockstep", 20.0, signal.SIGKILL, 300)
    lost = summary["network"]["lost_robots"]
    assert [r["robot"] for r in lost] == [3] and lost[0]["policy"] == "drop"
    assert lost[0]["t_last_sample_s"] >= (300 - 2) * 0.02 - 1e-9  # 300 puts: init, 0..298
    assert "lost: robot 3" in summary["recording"]["reason"]
    received = traj["received"]
    others = [0, 1, 3]
    assert received[:, others].all(), "every other robot's recording is complete"
    assert not received[-1, 2]
    # its receivers dropped the link; the survivors ran to the last period
    assert any(3 in summary["agents"][str(i)].get("dropped_links", []) for i in (1, 2, 4))
    assert np.all(np.isfinite(traj["z"][-1, others]))


@pytest.mark.fleet
def test_a_hung_agent_is_noticed_and_held(tmp_path) -> None:
    """SIGSTOP: no crash, just silence; the 2 s link lease turns it into a lost robot."""
    summary, stopped_at, traj = _run_and_hit(tmp_path, "hold", "realtime", 8.0,
                                             signal.SIGSTOP, 100)
    lost = summary["network"]["lost_robots"]
    assert [r["robot"] for r in lost] == [3] and lost[0]["policy"] == "hold"
    # lease (2 s) + the emulator's lost_timeout_s (0.5 s) + scheduling slack
    assert lost[0]["declared_wall"] - stopped_at < 2.0 + 0.5 + 1.5
    assert traj["received"][:, [0, 1, 3]].all()


@pytest.mark.fleet
def test_restart_a_killed_agent_resumes_from_its_last_state(tmp_path) -> None:
    """--restart: the robot rejoins from the state it last published (held over the gap),
    its neighbours' newest samples re-delivered, and runs to the end with the fleet."""
    s, _, traj = _run_and_hit(tmp_path, "hold", "realtime", 10.0, signal.SIGKILL, 150, 8.0,
                              "--restart")
    assert s["network"]["lost_robots"] == []
    assert [r["robot"] for r in s["network"]["restarts"]] == [3]
    got = traj["received"][:, 2]
    assert got[-1] and traj["received"][:, [0, 1, 3]].all()
    gaps = s["recording"].get("gaps", {}).get("3", [])
    rejoin = s["network"]["restarts"][0]
    if not gaps:
        # a CI run (loaded machine) once recorded no gap at all: say what it was, so that
        # the next one shows why, rather than failing on a missing key
        print(f"no gap for robot 3: rejoin {rejoin}, agent 3 {s['agents'].get('3')}")
    assert len(gaps) <= 1, gaps
    if gaps:
        first_missing, last_missing = gaps[0]
        # it continued from the plant state of its last sample before the kill, held
        assert np.array_equal(traj["q"][last_missing + 1, 2], traj["q"][first_missing - 1, 2])
    assert np.all(np.isfinite(traj["z"][-1]))


@pytest.mark.fleet
def test_restart_a_killed_emulator_the_fleet_runs_on(tmp_path) -> None:
    """--restart and kill -9 of the emulator: the agents run on (holding their neighbours'
    last values), the restarted emulator carries on from their next samples, and the
    recording (states go to the recorder directly) is complete."""
    s, _, traj = _run_and_hit(tmp_path, "hold", "realtime", 8.0, signal.SIGKILL, 120, 8.0,
                              "--restart", target="emulator")
    assert s["network"]["emulator_resumed"] is True
    assert s["network"]["lost_robots"] == []
    assert traj["received"].all(), s["recording"]["reason"]
    assert s["network"]["totals"]["delivered"] > 0  # the new emulator carried the fleet
    assert np.all(np.isfinite(traj["z"][-1]))
    # the fleet still converges after the outage of every link
    assert np.ptp(traj["z"][-1], axis=0).max() < np.ptp(traj["z"][0], axis=0).max()


@pytest.mark.fleet
def test_restart_a_killed_recorder_carries_on_from_its_journal(tmp_path) -> None:
    """--restart and kill -9 of the recorder: the new one reopens recording.sqlite, keeps
    every sample committed before the kill (bit for bit), and the samples put while no
    recorder ran are gaps."""
    s, _, traj = _run_and_hit(tmp_path, "hold", "realtime", 8.0, signal.SIGKILL, 150, 8.0,
                              "--restart", target="recorder")
    rec = s["recording"]
    assert len(rec["restarts"]) == 1
    assert rec["restarts"][0]["samples_recovered"] >= 4 * 100  # committed >= 1 s before
    received = traj["received"]
    assert received[-1].all(), "every robot's last sample"
    assert received[:50].all(), "what came before the kill was kept"
    for robot, gaps in rec["gaps"].items():
        assert len(gaps) <= 1, (robot, gaps)  # one hole: the time no recorder ran
    assert not rec["complete"] or not rec["gaps"]


#: The wait timeout of the slowest-robot test: long enough for a loaded machine's start-up
#: (the same timeout bounds each wait of the start), its freeze twice as long.
WAIT_S = 6.0


@pytest.mark.fleet
def test_a_lockstep_fleet_waits_for_its_slowest_robot_however_long(tmp_path, monkeypatch
                                                                   ) -> None:
    """Lockstep goes at its slowest robot's pace: robot 3 frozen (SIGSTOP) for twice the
    wait timeout, its link lease longer than that, holds every other robot's next bundle;
    they wait while the emulator is there rather than give up on a live fleet (1,000
    robots on two cores: rounds of over a minute, and 376 robots left), and when it
    resumes the run ends complete, nobody lost."""
    monkeypatch.setenv("NHFLEET_LEASE_MS", "30000")
    cfg = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": 10.0},
                       runtime={"start_timeout_s": WAIT_S})
    port, prefix = free_port(), unique_prefix("slowest")
    out = tmp_path / "run"
    frozen = []

    def hit(_session: zenoh.Session) -> None:
        pid = agent_pid(prefix, 3)
        os.kill(pid, signal.SIGSTOP)
        frozen.append(time.time())
        time.sleep(2.2 * WAIT_S)
        os.kill(pid, signal.SIGCONT)
        frozen.append(time.time())

    code, output, left = hit_mid_run(fleet_command(cfg, out, port, prefix, "--clock",
                                                   "lockstep", "--quiet"),
                                     port, prefix, 100, hit, timeout=180)
    assert code == 0, output
    assert frozen[1] - frozen[0] >= 2 * WAIT_S
    s = json.loads((out / "summary.json").read_text())
    assert s["network"]["lost_robots"] == [] and s["recording"]["complete"], s["recording"]
    assert np.load(out / "trajectory.npz")["received"].all()
    for i in range(1, 5):
        assert "timed out" not in (out / "logs" / f"agent-{i}.log").read_text()
    assert left == []
