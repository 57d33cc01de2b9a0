"""Robustness of the recorder, the launcher and the run files against what others send.

* the recorder's and the launcher's consumers of status and statistics maps treat a field
  of the wrong type as missing, and a message they cannot file is counted, never fatal;
* ``recording.complete`` is false when any sample is missing, not only the last one;
* ``summary.json`` is strict JSON and its final figures come from the last complete row;
* a realtime fleet that does not keep up with the clock is reported (``late_periods``);
* SIGTERM on ``nhfleet run`` stops the fleet in order and still writes the recording.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from nhfleet.net.config.runtime import load_runtime, with_duration
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.wire import Keys, Status, encode
from runtime_helpers import (
    CONFIGS,
    INTERRUPTED_S,
    REPO,
    fleet_command,
    free_port,
    kill_all,
    processes_with,
    put_while_running,
    run_fleet,
    unique_prefix,
    wait_for_port,
)

from nhfleet.launcher import _final_lines, _late_warning, _Progress
from nhfleet.recorder import Recording
from nhfleet.recorder.process import STATS_TIMEOUT_S, EndWatch
from nhfleet.runfiles import read_summary, read_trajectory, to_json, write_run

PREFIX = "nhtest/unit"


def _recording(duration: float = 0.2, **runtime) -> tuple[Recording, Keys]:
    sc = with_duration(load_scenario(CONFIGS / "paper-case1-eq22.toml"), duration)
    rc = load_runtime(sc).with_overrides(prefix=PREFIX, **runtime)
    return Recording(sc, rc), Keys(PREFIX)


def _state(i: int, k: int, h: float = 0.02, **over) -> bytes:
    fields = dict(robot=i, seq=k, t=k * h, z=[0.1 * i, 0.2, 0.3, 0.4, 0.5],
                  q=[0.0, 0.0, 0.1, 0.3, -0.2], zdot=[0.0] * 5, u=[0.0] * 3, nu=[0.0] * 3,
                  margins=[0.5, 0.5], saturated=False, chart=0, tw=1000.0 + k * h)
    fields.update(over)
    return encode("state", **fields)


def _fill(rec: Recording, keys: Keys, skip: set[tuple[int, int]] = frozenset(), **over
          ) -> None:
    for k in range(rec.K + 1):
        for i in range(1, rec.n + 1):
            if (i, k) not in skip:
                rec.handle(keys, keys.state(i), _state(i, k, last=k == rec.K, **over))


def _strict_json(path: Path) -> dict:
    def refuse(token: str):
        raise AssertionError(f"non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


# ---------------------------------------------------------------- status and statistics

@pytest.mark.parametrize("stats", [
    dict(final=False, totals=[1, 2, 3]),
    dict(final=False, totals={"delivered": "x", "dropped": None}),
    dict(final=False, totals={"delivered": float("nan"), "dropped": float("inf")}),
    dict(final=False, totals={"delivered": [1], "dropped": {"a": 1}}),
    dict(final=False, totals="none"),
])
def test_recorder_progress_survives_odd_netstats(stats):
    rec, keys = _recording()
    payload = msgpack.packb({"v": 2, "kind": "netstats", **stats})
    rec.handle(keys, keys.emulator_stats, payload)
    report = rec.progress_report()
    assert report["delivered"] >= 0 and report["dropped"] >= 0
    assert isinstance(report["delivered"], int) and isinstance(report["dropped"], int)
    msgpack.packb(report)  # and it can be put on the wire


def test_recorder_progress_goes_on_past_a_hole():
    """A robot killed and restarted leaves samples missing for good: the progress is the
    newest period every robot has reported, not the last one before the hole."""
    rec, keys = _recording()
    assert rec.progress() == pytest.approx(-0.02)  # nothing yet
    _fill(rec, keys, skip={(2, 3), (2, 4)})
    assert rec.progress() == pytest.approx(rec.K * 0.02)
    assert rec.progress_report()["t"] == pytest.approx(rec.K * 0.02)


def test_recorder_counts_a_message_it_cannot_file(monkeypatch):
    rec, keys = _recording()

    def broken(*args):
        raise KeyError("a bug the decoder did not catch")

    monkeypatch.setattr(rec, "handle", broken)
    rec.handle_safely(keys, keys.state(1), _state(1, 0))
    assert rec.malformed == 1 and "could not be filed" in rec.malformed_examples[0]


def test_recorder_files_a_record_as_the_payloads_it_relays():
    """Lockstep: the emulator relays what it heard on the state keys in one ``record``; the
    recorder files each payload as if heard on that robot's key (a bad one is malformed,
    the others filed)."""
    rec, keys = _recording(clock="lockstep")
    relayed = encode("record", robots=[1, 2, 2], p=[_state(1, 0), _state(2, 0), b"junk"])
    rec.handle(keys, keys.emulator_record, relayed)
    assert rec.received[0, 0] and rec.received[0, 1] and rec.messages == 2
    assert rec.malformed == 1 and "robot/2/state" in rec.malformed_examples[0]
    # a robot's payload on another robot's key is refused as it would be on that key
    rec.handle(keys, keys.emulator_record, encode("record", robots=[3], p=[_state(1, 1)]))
    assert not rec.received[1, 0] and rec.malformed == 2


@pytest.mark.parametrize("fields", [
    {"robots": [1, 2], "p": [b"x"]},          # one robot too many
    {"robots": [0], "p": [b"x"]},             # no robot 0
    {"robots": [5], "p": [b"x"]},             # 4 robots
    {"robots": [1], "p": ["not bytes"]},
    {"robots": "1", "p": [b"x"]},
])
def test_a_malformed_record_is_refused_whole(fields):
    rec, keys = _recording(clock="lockstep")
    rec.handle(keys, keys.emulator_record, msgpack.packb({"v": 2, "kind": "record", **fields},
                                                         use_bin_type=True))
    assert rec.malformed == 1 and rec.messages == 0


def test_recorder_records_saturated_only_for_a_real_true():
    rec, keys = _recording()
    rec.handle(keys, keys.state(1), _state(1, 0, saturated="no"))
    rec.handle(keys, keys.state(2), _state(2, 0, saturated=True))
    assert not rec.received[0, 0] and rec.malformed == 1  # "no" is not a bool: dropped
    assert rec.saturated[0, 1]


@pytest.mark.parametrize("report", [
    {"state": "recording", "t": "soon"},
    {"state": "recording", "t": [1.0], "spread": "wide", "samples": {"a": 1}},
    {"state": "recording", "t": float("nan"), "spread": float("inf"), "delivered": None},
    {"state": "recording", "t": True, "missing": "x", "dropped": float("nan")},
])
def test_launcher_progress_line_survives_odd_status(report):
    prog = _Progress(Keys(PREFIX))
    prog.report = {"v": 2, "kind": "status", **report}  # as if decode had let it through
    line = prog.line(30.0, 1.0)
    assert line.startswith("t =") and "/ 30.00 s" in line
    prog.report = {}
    prog.mail(_Sample(msgpack.packb({"v": 2, "kind": "status", **report})))
    prog.pump()  # decode refuses the odd ones it knows the type of: counted, not shown
    assert prog.malformed + (prog.report != {}) == 1
    assert prog.line(30.0, 1.0).startswith("t =")


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    """What a Zenoh subscriber hands to the launcher's queue."""

    def __init__(self, data: bytes, key: str = f"{PREFIX}/recorder/status") -> None:
        self.key_expr, self.payload = key, _Payload(data)


def test_launcher_final_lines_survive_odd_summaries():
    odd = {"recording": [1], "network": {"totals": [1, 2]},
           "final_spread": {"z1": None, "z2": "x", "z3": 1e-3}, "t_end_s": None}
    lines, complete = _final_lines(odd, Path("x"), 1.0)
    assert not complete and "z3 1.00e-03" in lines[-1]
    lines, complete = _final_lines({"recording": {"complete": "yes"}}, Path("x"), 1.0)
    assert not complete  # only a real true is complete
    assert _late_warning({"recording": {"late_periods": "3"}}, 1.0) is None


# ---------------------------------------------------------------- completeness

def test_a_gap_makes_the_recording_incomplete(tmp_path):
    rec, keys = _recording()
    _fill(rec, keys, skip={(2, 3), (2, 4), (4, 7)})
    assert rec.last_in
    s = rec.write(tmp_path, complete=True, reason="all samples and the final statistics")
    r = s["recording"]
    assert r["complete"] is False
    assert "3 of 44 samples missing" in r["reason"]
    assert r["missing_samples"] == 3 and r["gaps"] == {"2": [[3, 4]], "4": [[7, 7]]}
    assert _strict_json(tmp_path / "summary.json")["recording"]["complete"] is False


def test_a_full_recording_stays_complete(tmp_path):
    rec, keys = _recording()
    _fill(rec, keys)
    s = rec.write(tmp_path, complete=True, reason="all")
    assert s["recording"]["complete"] is True and s["recording"]["reason"] == "all"
    assert s["recording"]["late_periods"] is None  # lockstep: no realtime schedule


# ---------------------------------------------------------------- summary.json

def test_summary_is_strict_json_with_figures_from_the_last_complete_row(tmp_path):
    rec, keys = _recording(duration=0.2)
    # robot 3 stops after k = 6; robot 1 misses k = 2 (a gap, earlier than the end)
    _fill(rec, keys, skip={(3, k) for k in range(7, 11)} | {(1, 2)})
    s = rec.write(tmp_path, complete=False, reason="stopped: SIGTERM")
    on_disk = _strict_json(tmp_path / "summary.json")
    assert s["t_end_s"] == pytest.approx(0.12) == on_disk["t_end_s"]
    assert on_disk["recording"]["t_last_complete_s"] == pytest.approx(0.12)
    assert on_disk["recording"]["t_scheduled_end_s"] == pytest.approx(0.2)
    # at k = 6 every robot is there: z1 = 0.1 i, spread 0.3, and no NaN anywhere
    assert on_disk["final_spread"]["z1"] == pytest.approx(0.3)
    assert all(v is not None for v in on_disk["final_spread"].values())
    assert all(v is not None for r in on_disk["peak_abs_nu"].values() for v in r.values())


def test_non_finite_numbers_are_written_as_null(tmp_path):
    sc = load_scenario(CONFIGS / "paper-case1-eq22.toml")
    t = np.array([0.0, 0.5, 1.0])
    z = np.zeros((3, sc.n, 5))
    q = np.zeros((3, sc.n, 5))
    q[..., 3], q[..., 4] = 0.3, -0.2
    nu = np.zeros((3, sc.n, 3))
    nu[1, 0, 0] = np.inf  # a genuine blow-up of one input
    z[2] = np.nan  # and a row nobody recorded
    extra = {"network": {"odd": [float("nan"), -float("inf"), b"\x00bytes", np.float64(2.5)],
                         1: "int key", "arr": np.array([1.0, np.nan])}}
    write_run(tmp_path, sc, t, z, q, nu, extra_summary=extra)
    s = _strict_json(tmp_path / "summary.json")
    assert s["t_end_s"] == 0.5
    assert s["network"]["odd"][:2] == [None, None] and s["network"]["odd"][3] == 2.5
    assert s["network"]["1"] == "int key" and s["network"]["arr"] == [1.0, None]
    assert s["peak_abs_nu"]["1"]["nu1"] is None  # inf: not a number JSON can hold
    assert to_json({"x": float("nan")}) == {"x": None}


def test_a_recording_without_any_complete_row_is_still_written(tmp_path):
    rec, keys = _recording()
    rec.handle_safely(keys, keys.state(1), _state(1, 0))
    s = rec.write(tmp_path, complete=False, reason="stopped")
    assert "summary_error" in s
    on_disk = _strict_json(tmp_path / "summary.json")
    assert on_disk["recording"]["t_last_complete_s"] is None


# ---------------------------------------------------------------- realtime lag

def test_publish_lag_and_late_periods_are_measured(tmp_path):
    rec, keys = _recording(clock="realtime", time_scale=2.0)
    rec.handle_safely(keys, keys.clock(1), encode("go", robot=1, clock="realtime",
                                                  t0_wall=1000.0, time_scale=2.0, steps=10,
                                                  period=0.02))
    assert rec.t0_wall == 1000.0
    for k in range(rec.K + 1):
        for i in range(1, rec.n + 1):
            # schedule: sample k ends period k - 1, whose bundle is due at 1000 + (k - 1)
            # 0.02 / 2; robot 4 is 25 ms late from k = 5 on
            tw = 1000.0 + (k - 1) * 0.01 + (0.025 if i == 4 and k >= 5 else 0.001)
            rec.handle_safely(keys, keys.state(i), _state(i, k, tw=tw, last=k == rec.K))
    s = rec.write(tmp_path, complete=True, reason="all")
    r = s["recording"]
    assert r["max_publish_lag_s"] == pytest.approx(0.025)
    assert r["late_periods"] == 6  # k = 5..10 of robot 4, each > one period (10 ms wall)
    assert r["complete"] is True  # late is reported, not a failure
    warning = _late_warning(s, 2.0)
    assert warning and "6 of 44 samples" in warning


# ---------------------------------------------------------------- real fleets

@pytest.mark.fleet
def test_junk_kinds_and_odd_statistics_do_not_stop_a_run(tmp_path):
    """The reviewer's repro: a list ``kind`` on a state key used to kill emulator and recorder."""
    port, prefix = free_port(), unique_prefix("junk2")
    out = tmp_path / "run"
    cmd = fleet_command(CONFIGS / "paper-case1-eq22.toml", out, port, prefix,
                        "--duration", "2", "--progress-interval", "0.1")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    junk = [
        (f"{prefix}/robot/1/state", msgpack.packb({"v": 2, "kind": [1]})),
        (f"{prefix}/robot/1/state", msgpack.packb({"v": 2, "kind": {"a": 1}})),
        (f"{prefix}/robot/01/state", msgpack.packb({"v": True, "kind": "state"})),
        (f"{prefix}/emulator/stats", msgpack.packb({"v": 2, "kind": "netstats",
                                                    "final": False, "totals": [1]})),
        (f"{prefix}/recorder/status", msgpack.packb({"v": 2, "kind": "status",
                                                     "state": "recording", "t": "soon"})),
    ]
    try:
        wait_for_port(port)
        put_while_running(proc, port, junk)
        output = proc.stdout.read()
        assert proc.returncode == 0, output
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix)
    s = _strict_json(out / "summary.json")
    rec = s["recording"]
    assert rec["complete"] and rec["missing_samples"] == 0
    assert rec["malformed"] > 0 and s["network"]["malformed"] > 0
    assert s["network"]["final"]


@pytest.mark.fleet
def test_sigterm_stops_the_fleet_in_order_and_writes_the_recording(tmp_path):
    port, prefix = free_port(), unique_prefix("sigterm")
    out = tmp_path / "run"
    cmd = fleet_command(CONFIGS / "paper-case1-eq22.toml", out, port, prefix,
                        "--duration", str(INTERRUPTED_S), "--progress-interval", "0.2")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        lines = []
        deadline = time.time() + 60
        for line in proc.stdout:  # wait until the fleet is under way
            lines.append(line)
            if line.startswith("t = ") and float(line.split()[2]) > 0.5:
                break
            assert time.time() < deadline, "".join(lines)
        # launcher, router (--exit-after-fleet PREFIX), emulator, recorder, the agents'
        # fork server, 4 agents
        assert len(processes_with(prefix)) == 9
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=60)
        assert proc.returncode == 143, "".join(lines) + rest
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.5)
    leftover = processes_with(prefix) + processes_with(f"127.0.0.1:{port}")
    kill_all(prefix)
    kill_all(f"127.0.0.1:{port}")
    assert leftover == [], f"orphans: {leftover}"
    assert "interrupted (SIGTERM)" in rest
    s = _strict_json(out / "summary.json")
    rec = s["recording"]
    assert not rec["complete"] and rec["samples_received"] > 4 * 25
    assert set(rec["gaps"]) == {"1", "2", "3", "4"}
    # in order: the emulator was stopped before the recorder, which got its final statistics
    assert s["network"] is not None and s["network"]["final"]
    assert s["t_end_s"] < INTERRUPTED_S and all(v is not None for v in s["final_spread"].values())
    assert read_trajectory(out)["received"][0].all()


@pytest.mark.fleet
def test_an_overloaded_realtime_fleet_is_reported(tmp_path):
    # 2 ms of wall time per period for four robots, the emulator and the router on this
    # machine: the robots cannot publish on time
    out = tmp_path / "run"
    proc = run_fleet(CONFIGS / "paper-case1-eq22.toml", out, "--clock", "realtime",
                     "--time-scale", "20", "--duration", "4", tag="late", timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr  # late is not a failure
    rec = read_summary(out)["recording"]
    assert rec["late_periods"] > 0 and rec["max_publish_lag_s"] > 0.02 / 20
    assert f"{rec['late_periods']} of" in proc.stderr and "--time-scale 20" in proc.stderr


def test_an_emulator_restart_keeps_the_earlier_processs_counts_in_the_summary():
    """A restarted emulator counts from zero: the recorder keeps the last statistics of the
    one that died and the summary adds them (totals, robots' rejoins, lost robots)."""
    rec, keys = _recording()

    def stats(wall: float, resumed: bool, sent: int, restarts: list, lost: list) -> bytes:
        return msgpack.packb({"v": 2, "kind": "netstats", "final": False, "wall_s": wall,
                              "t": wall, "emulator_resumed": resumed,
                              "totals": {"sent": sent, "delivered": sent},
                              "restarts": restarts, "lost_robots": lost})

    first = [{"robot": 2, "seq": 10, "t_s": 0.2, "wall": 1.0}]
    rec.handle(keys, keys.emulator_stats, stats(5.0, False, 100, first, []))
    rec.handle(keys, keys.emulator_stats, stats(9.0, False, 180, first, []))
    lost = [{"robot": 4, "t_last_sample_s": 0.1}]
    # the emulator killed at 9 s and restarted: its own clock and counts from zero
    again = [{"robot": 3, "seq": 20, "t_s": 0.4, "wall": 2.0}]
    rec.handle(keys, keys.emulator_stats, stats(1.0, True, 30, again, lost))
    net = rec.all_netstats()
    assert net["totals"] == {"sent": 210, "delivered": 210}
    assert [r["robot"] for r in net["restarts"]] == [2, 3]
    assert [r["robot"] for r in net["lost_robots"]] == [4]
    assert net["emulator_processes"] == [{"wall_s": 9.0, "t": 9.0, "restarts": 1,
                                          "totals": {"sent": 180, "delivered": 180}}]
    assert [r["robot"] for r in rec.lost_robots()] == [4]
    # one emulator throughout: its statistics as they came
    plain, _ = _recording()
    plain.handle(keys, keys.emulator_stats, stats(5.0, False, 100, first, []))
    assert plain.all_netstats() == plain.netstats


def _final_stats(lost: list[dict]) -> bytes:
    return msgpack.packb({"v": 2, "kind": "netstats", "final": True, "wall_s": 3.0,
                          "t": 0.2, "totals": {"sent": 1}, "lost_robots": lost})


def _closing(**extra) -> bytes:
    return Status(state="done", t=0.2, extra=extra).to_wire()


def _robot_3_lost() -> tuple[Recording, Keys]:
    """A run whose robot 3 stopped after sample 4 and was declared lost; every survivor's
    last sample and the final statistics in, no closing status yet."""
    rec, keys = _recording()
    _fill(rec, keys, skip={(3, k) for k in range(5, rec.K + 1)})
    rec.handle(keys, keys.emulator_stats, _final_stats([{"robot": 3, "t_last_sample_s": 0.08}]))
    return rec, keys


def test_with_a_robot_lost_the_recording_waits_for_the_survivors_closing_statuses():
    """Lockstep, ``drop``: a survivor sends its closing status (with the links it dropped)
    on the emulator's stop, which comes with the final statistics. The recording is over
    once those statuses are in, not at the final statistics (a kill -9 in CI: the summary
    held a survivor's status from before its drop), and at most EndWatch.wait s later
    when a survivor never sends one."""
    rec, keys = _robot_3_lost()
    end = EndWatch()
    assert end.verdict(rec, True, 100.0) is None  # no survivor's closing status yet
    rec.handle(keys, keys.status(1), _closing(dropped_links=[3]))
    rec.handle(keys, keys.status(2), _closing())
    assert end.verdict(rec, True, 100.5) is None  # robot 4's still to come
    rec.handle(keys, keys.status(4), _closing())
    complete, why = end.verdict(rec, True, 100.6)
    assert not complete and "lost: robot 3 after t = 0.08 s" in why
    assert rec.agent_status["1"]["dropped_links"] == [3]
    # a survivor (robot 4) that never sends its closing status: the recording ends all the same
    rec, keys = _robot_3_lost()
    for i in (1, 2):
        rec.handle(keys, keys.status(i), _closing())
    late = EndWatch()
    assert late.verdict(rec, True, 200.0) is None
    assert late.verdict(rec, True, 200.0 + EndWatch.wait(rec) + 0.1) is not None


def test_every_sample_in_the_recording_waits_for_the_closing_statuses_boundedly():
    rec, keys = _recording()
    _fill(rec, keys)
    end = EndWatch()
    assert end.verdict(rec, False, 10.0) is None  # no final statistics yet
    rec.handle(keys, keys.emulator_stats, _final_stats([]))
    assert end.verdict(rec, True, 10.1) is None
    for i in range(1, 5):
        rec.handle(keys, keys.status(i), _closing())
    assert end.verdict(rec, True, 10.2) == (
        True, "every robot's last sample and the final network statistics")
    # no final statistics at all: over STATS_TIMEOUT_S after the last sample
    other, _ = _recording()
    _fill(other, keys)
    watch = EndWatch()
    assert watch.verdict(other, False, 0.0) is None
    assert watch.verdict(other, False, STATS_TIMEOUT_S + 0.1)[0] is True


def test_note_link_states_an_outage_seen_and_one_between_two_looks() -> None:
    """An outage looked at (no router, then one) and one no look saw (the router lost
    between two looks, another there at the next): each is stated, from the last look
    before it to the look that found the link back."""
    rec, _ = _recording()
    assert not rec.note_link(True, 10.0)
    assert not rec.note_link(False, 10.1)
    assert rec.note_link(True, 10.5)
    assert rec.outages == [{"from_wall": 10.1, "to_wall": 10.5}]
    assert not rec.note_link(True, 11.0)
    assert rec.note_link(True, 11.2, lost=True)
    assert rec.outages[-1] == {"from_wall": 11.0, "to_wall": 11.2}
    assert not rec.note_link(True, 11.3) and len(rec.outages) == 2
