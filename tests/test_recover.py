"""Crash-safe recording: ``recording.sqlite``, ``nhfleet recover DIR``, process titles.

* a lockstep run writes ``recording.sqlite``; recovering a copy of its directory without
  ``trajectory.npz`` and ``summary.json`` gives the same arrays bit for bit and the same
  figures;
* ``kill -9`` of the recorder in the middle of a run: the launcher notices, stops the fleet
  and says how to recover; ``nhfleet recover`` keeps every sample committed (all those
  older than 1.5 s before the kill) and invents none;
* a missing, corrupt, truncated or foreign database is one line naming the file, exit 2;
* ``ps`` / ``/proc/<pid>/cmdline`` show each fleet process's role, robot and prefix.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from nhfleet.net.config.runtime import load_runtime, with_duration
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.wire import Keys, Pose, encode
from runtime_helpers import (
    CONFIGS,
    NHFLEET,
    REPO,
    fleet_command,
    free_port,
    kill_all,
    plain_client_config,
    processes_with,
    run_fleet,
    unique_prefix,
    wait_for_port,
    write_config,
)

from nhfleet.recorder import DB_NAME, FLUSH_INTERVAL_S, Recording
from nhfleet.runfiles import read_summary, read_trajectory, to_json

CASE1 = CONFIGS / "paper-case1-eq22.toml"
#: Simulated seconds of the runs that are killed 3 s into their samples: long enough that a
#: fast hour cannot finish one first (Case 1 in lockstep has run at up to 36x real time
#: here, and 120 s once ended before the kill in CI: its summary was there to find).
LONG_S = 600.0
#: Figures of summary.json that a recovery must reproduce exactly.
FIGURES = ("scenario", "source", "config", "t_end_s", "samples", "final_spread",
           "final_abs_max", "consensus", "singular_margin", "peak_abs_nu", "producer",
           "runtime", "network", "agents", "emulator_status")


def _recover(run_dir: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*NHFLEET, "recover", str(run_dir), *extra], capture_output=True,
                          text=True, timeout=120, cwd=REPO)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# ------------------------------------------------------------------ a whole run, recovered

@pytest.mark.fleet
def test_a_recovered_run_is_the_run_bit_for_bit(tmp_path):
    out = tmp_path / "run"
    proc = run_fleet(CASE1, out, "--duration", "3", tag="recover")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / DB_NAME).is_file()
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "trajectory.npz").unlink()
    (copy / "summary.json").unlink()

    rec = _recover(copy)
    assert rec.returncode == 0, rec.stdout + rec.stderr
    assert "wrote" in rec.stdout and "604 of 604 samples" in rec.stdout

    a, b = read_trajectory(out), read_trajectory(copy)
    assert set(a) == set(b)
    for key in a:
        assert _same_bits(a[key], b[key]), key
    sa, sb = read_summary(out), read_summary(copy)
    assert set(sb) == set(sa)
    for key in FIGURES:
        assert sb[key] == sa[key], key
    ra, rb = sa["recording"], sb["recording"]
    assert rb.pop("recovered") is True and rb.pop("recovered_from") == str(copy / DB_NAME)
    assert "recovered from recording.sqlite" in rb.pop("reason")
    ra.pop("reason")
    assert rb == ra  # counters, gaps, timing: all as the recorder wrote them
    assert rb["complete"]  # the recorder had finished: its verdict stands


# ------------------------------------------------------------------ kill -9 of the recorder

class _Observer:
    """An independent subscriber: every state sample of the fleet and when it arrived."""

    def __init__(self, port: int, prefix: str) -> None:
        self.seen: dict[tuple[int, int], tuple[float, list[float]]] = {}
        self.lock = threading.Lock()
        self.session = zenoh.open(plain_client_config(port))
        self.sub = self.session.declare_subscriber(f"{prefix}/robot/*/state", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if not isinstance(msg, dict):
            return
        # a lockstep round comes as one ``states`` (schema v2)
        rows = msg.get("s", []) if msg.get("kind") == "states" else (
            [msg] if msg.get("kind") == "state" else [])
        with self.lock:
            for row in rows:
                self.seen[(row["robot"], row["seq"])] = (time.time(), row["z"])

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _long_run(tmp_path: Path, tag: str) -> tuple[subprocess.Popen[str], Path, int, str]:
    """A :data:`LONG_S` lockstep run of Case 1 (15 s of wall time at least), started."""
    cfg = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": LONG_S})
    port, prefix = free_port(), unique_prefix(tag)
    out = tmp_path / "run"
    cmd = fleet_command(cfg, out, port, prefix, "--progress-interval", "0.2")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    return proc, out, port, prefix


def _wait_under_way(proc: subprocess.Popen[str], wall_s: float) -> list[str]:
    """Read progress lines until samples have flowed for ``wall_s`` wall seconds."""
    lines: list[str] = []
    deadline, since = time.time() + 90, None
    for line in proc.stdout:
        lines.append(line)
        if since is None and line.startswith("t = ") and float(line.split()[2]) > 0:
            since = time.time()
        if since is not None and time.time() - since >= wall_s:
            return lines
        assert time.time() < deadline, "".join(lines)
    raise AssertionError("the run ended early:\n" + "".join(lines))


@pytest.mark.fleet
def test_a_killed_recorder_loses_only_its_last_second(tmp_path):
    proc, out, port, prefix = _long_run(tmp_path, "kill9")
    obs = None
    try:
        wait_for_port(port)
        obs = _Observer(port, prefix)
        lines = _wait_under_way(proc, 3.0)  # several commits behind us
        recorders = processes_with(f"nhfleet recorder {prefix} ")
        assert len(recorders) == 1, recorders
        t_kill = time.time()
        os.kill(recorders[0], signal.SIGKILL)
        rest, _ = proc.communicate(timeout=60)  # the launcher must not hang
        t_end = time.time()
    finally:
        if proc.poll() is None:
            proc.kill()
        if obs is not None:
            obs.close()
    output = "".join(lines) + rest
    time.sleep(0.5)
    leftover = processes_with(prefix) + processes_with(f"127.0.0.1:{port}")
    kill_all(prefix, f"127.0.0.1:{port}")
    assert leftover == [], f"orphans: {leftover}"
    assert proc.returncode == 1, output
    assert t_end - t_kill < 30, output
    assert "the recorder exited with code -9" in output, output
    assert f"nhfleet recover {out}" in output, output
    assert not (out / "summary.json").exists()

    rec = _recover(out)
    assert rec.returncode == 0, rec.stdout + rec.stderr
    s = read_summary(out)
    r = s["recording"]
    assert r["recovered"] is True and not r["complete"]
    assert "recovered from recording.sqlite" in r["reason"]
    assert "the recorder ended without writing its files" in r["reason"]
    assert set(r["gaps"]) == {"1", "2", "3", "4"}  # the samples never committed
    assert all(ranges[-1][1] == round(LONG_S / 0.02) for ranges in r["gaps"].values())
    tr = read_trajectory(out)
    m = r["recorded_every_periods"]
    got = tr["received"]
    assert r["samples_received"] == int(got.sum()) > 4 * 150

    with obs.lock:
        seen = dict(obs.seen)
    old = [(i, k) for (i, k), (arrived, _) in seen.items()
           if arrived < t_kill - 1.5 and k % m == 0]
    assert len(old) > 4 * 25
    for i, k in old:  # every sample older than 1.5 s before the kill: in, and exact
        assert got[k // m, i - 1], (i, k)
        assert np.array_equal(tr["z"][k // m, i - 1], seen[(i, k)][1]), (i, k)
    for row, col in zip(*np.nonzero(got), strict=True):  # and nothing invented
        i, k = int(col) + 1, int(row) * m
        assert (i, k) in seen, (i, k)
        assert seen[(i, k)][0] < t_kill + 0.5, (i, k)
        assert np.array_equal(tr["z"][row, col], seen[(i, k)][1]), (i, k)
    # the figures are computed on what was recovered
    assert s["t_end_s"] == r["t_last_complete_s"] < LONG_S
    assert all(v is not None for v in s["final_spread"].values())


@pytest.mark.fleet
def test_a_killed_launcher_takes_the_fleet_with_it_and_the_run_is_recovered(tmp_path):
    proc, out, port, prefix = _long_run(tmp_path, "kill9l")
    try:
        _wait_under_way(proc, 3.0)
        proc.kill()  # SIGKILL: no shutdown, no files; every child dies with it
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(1.0)
    leftover = processes_with(prefix) + processes_with(f"127.0.0.1:{port}")
    kill_all(prefix, f"127.0.0.1:{port}")
    assert leftover == [], f"orphans: {leftover}"
    assert not (out / "summary.json").exists()
    rec = _recover(out)
    assert rec.returncode == 0, rec.stdout + rec.stderr
    r = read_summary(out)["recording"]
    assert r["recovered"] and not r["complete"]
    assert 4 * 25 < r["samples_received"] < r["samples_expected"]
    got = read_trajectory(out)["received"]
    assert got[: r["samples_received"] // 4 - 25].all()  # no hole but at the end


# ------------------------------------------------------------------ a database in hand

def _recording(tmp: Path, skip: set[tuple[int, int]] = frozenset()) -> Recording:
    """A small recording journaled to ``tmp/recording.sqlite``, left open (a crash)."""
    sc = with_duration(load_scenario(CASE1), 0.2)
    rc = load_runtime(sc).with_overrides(prefix="nhtest/unit")
    rec, keys = Recording(sc, rc), Keys("nhtest/unit")
    rec.open_journal(tmp / DB_NAME)
    for k in range(rec.K + 1):
        for i in range(1, rec.n + 1):
            if (i, k) not in skip:
                rec.handle(keys, keys.state(i), encode(
                    "state", robot=i, seq=k, t=k * 0.02, z=[0.1 * i + k, 0.2, 0.3, 0.4, 0.5],
                    q=[0.0, -0.0, 0.1, 0.3, -0.2], zdot=[0.0] * 5, u=[0.0, 1.0, 2.0],
                    nu=[0.5] * 3, saturated=k == 2, tw=1000.0 + k))
    for i in (3, 1):
        rec.handle(keys, keys.status(i), msgpack.packb({"v": 2, "kind": "status",
                                                        "state": "done", "seq": i}))
    rec.handle(keys, keys.emulator_stats, msgpack.packb({"v": 2, "kind": "netstats",
                                                         "final": False, "t": 0.1}))
    rec.handle(keys, keys.state(2), b"\xc1junk")
    rec.handle(keys, keys.state(2), encode("state", robot=2, seq=0, t=0.0, z=[0.0] * 5,
                                           q=[0.0] * 5, zdot=[0.0] * 5, u=[0.0] * 3,
                                           nu=[0.0] * 3))  # a duplicate
    return rec


def _sample(i: int, k: int) -> dict:
    return {"robot": i, "seq": k, "t": k * 0.02, "z": [0.1 * i + k / 3, 0.2, 0.3, 0.4, 0.5],
            "q": [0.0, -0.0, 0.1 * k, 0.3, -0.2], "zdot": [0.0] * 5, "u": [0.0, 1.0, k / 7],
            "nu": [0.5] * 3, "saturated": k == 2, **({"tw": 1000.0 + k} if k % 3 else {})}


def test_a_round_is_filed_and_recovered_as_its_samples_one_by_one(tmp_path):
    """A lockstep ``states`` is filed with one array assignment per field and journaled as
    one row: the arrays, and what the journal recovers, are those of the same samples put
    one ``state`` at a time, bit for bit; a round overlapping what is filed already is
    filed sample by sample (its duplicates counted)."""
    sc = with_duration(load_scenario(CASE1), 0.2)
    rc = load_runtime(sc).with_overrides(prefix="nhtest/unit")
    keys, recs = Keys("nhtest/unit"), []
    for name, batch in (("one", 1), ("round", 4)):
        rec = Recording(sc, rc)
        (tmp_path / name).mkdir()
        rec.open_journal(tmp_path / name / DB_NAME)
        for i in range(1, rec.n + 1):
            for k0 in range(0, rec.K + 1, batch):
                seqs = range(k0, min(k0 + batch, rec.K + 1))
                payload = encode("state", **_sample(i, k0)) if batch == 1 else \
                    encode("states", robot=i, s=[_sample(i, k) for k in seqs])
                rec.handle(keys, keys.state(i), payload)
        rec.handle(keys, keys.state(2), encode("states", robot=2, s=[
            _sample(2, k) for k in (rec.K - 1, rec.K)]))  # filed already: two duplicates
        rec.journal.flush()
        recs.append(rec)
    one, rnd = recs
    assert rnd.messages == one.messages == 4 * (one.K + 1) and rnd.duplicates == 2
    for key in ("z", "q", "u", "nu", "tw", "received", "saturated"):
        assert _same_bits(getattr(rnd, key), getattr(one, key)), key
    count = [sqlite3.connect(tmp_path / name / DB_NAME).execute(
        f"SELECT count(*) FROM {table}").fetchone()[0]
        for name, table in (("one", "samples"), ("round", "samples"), ("round", "rounds"))]
    assert count == [one.messages, 0, 4 * -(-(one.K + 1) // 4)]  # one row per round
    for name in ("one", "round"):  # each recovers to what was filed
        back = Recording.from_sqlite(tmp_path / name / DB_NAME)
        for key in ("z", "q", "u", "nu", "tw", "received", "saturated"):
            assert _same_bits(getattr(back, key), getattr(one, key)), (name, key)
    # a layout 1 recording (before the rounds table) still recovers; an unknown one does not
    for schema, table in ((1, "DROP TABLE rounds"), (3, "SELECT 1")):
        db = sqlite3.connect(tmp_path / "one" / DB_NAME)
        with db:
            db.execute(table)
            db.execute("UPDATE meta SET value = ? WHERE key = 'schema'", (str(schema),))
        db.close()
        if schema == 1:
            back = Recording.from_sqlite(tmp_path / "one" / DB_NAME)
            assert _same_bits(back.z, one.z) and _same_bits(back.received, one.received)
        else:
            with pytest.raises(ValueError, match="layout 3, expected one of"):
                Recording.from_sqlite(tmp_path / "one" / DB_NAME)


def test_a_crashed_journal_recovers_every_committed_sample(tmp_path):
    rec = _recording(tmp_path, skip={(2, 4), (4, 9)})
    rec.journal.flush()  # the last commit; then the process "dies"
    db = sqlite3.connect(tmp_path / DB_NAME)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("SELECT count(*) FROM samples").fetchone()[0] == rec.messages == 42
    db.close()

    back = Recording.from_sqlite(tmp_path / DB_NAME)
    for key in ("z", "q", "u", "nu", "tw", "received", "saturated"):
        assert _same_bits(getattr(back, key), getattr(rec, key)), key
    assert back.ended is None and back.recovered_from == tmp_path / DB_NAME
    assert list(back.agent_status) == ["3", "1"]  # in the order they came
    assert back.netstats == rec.netstats and back.malformed == 1
    assert back.duplicates == 1 and back.malformed_examples == rec.malformed_examples

    proc = _recover(tmp_path)
    assert proc.returncode == 0, proc.stderr
    s = read_summary(tmp_path)
    r = s["recording"]
    assert r["recovered"] and not r["complete"] and "ended without writing" in r["reason"]
    assert r["gaps"] == {"2": [[4, 4]], "4": [[9, 9]]}
    assert r["saturated_samples"] == 4 and r["duplicates"] == 1 and r["malformed"] == 1
    mem = to_json(rec.write(tmp_path / "mem", False, "x"))
    for key in FIGURES:
        assert s[key] == mem[key], key


def test_the_bridges_statuses_and_measured_paths_are_recovered(tmp_path):
    """A bridged run whose recorder died: ``nhfleet recover`` gives back the bridges'
    section of summary.json and their ``bridge_pose_<i>`` arrays, as the recorder would."""
    rec = _recording(tmp_path)
    keys = Keys("nhtest/unit")
    rec.t0_wall = 1000.0
    status = {"v": 2, "kind": "status", "state": "running", "robot": 2, "t": 0.1,
              "phase": "driving", "stream": {"sent": 7, "clamped_s": 0.05}}
    rec.handle(keys, keys.bridge_status(2), msgpack.packb(status))
    for k in range(5):  # two commits: poses appended across them
        rec.handle(keys, keys.bridge_pose(2), Pose(
            robot=2, tw=1000.0 + 0.04 * k, pose=(0.01 * k, -0.02 * k, 0.1 + 0.01 * k),
            ned=(0.0, 0.0, 0.0)).to_wire())
        if k == 2:
            rec.journal.flush()
    rec.journal.flush()  # the last commit; then the process "dies"
    back = Recording.from_sqlite(tmp_path / DB_NAME)
    assert back.bridges.status == rec.bridges.status
    assert back.bridges.poses == rec.bridges.poses and len(back.bridges.poses[2]) == 5
    assert _recover(tmp_path).returncode == 0
    got, want = read_summary(tmp_path), to_json(rec.write(tmp_path / "mem", False, "x"))
    assert got["bridges"] == want["bridges"] and got["bridges"]["2"]["phase"] == "driving"
    a, b = read_trajectory(tmp_path), read_trajectory(tmp_path / "mem")
    assert _same_bits(a["bridge_pose_2"], b["bridge_pose_2"])
    # thinned out in a long run: the table is rewritten, not appended to
    del rec.bridges.poses[2][::2]
    rec.journal.flush()
    assert Recording.from_sqlite(tmp_path / DB_NAME).bridges.poses == rec.bridges.poses


def test_samples_after_the_last_commit_are_not_in_the_database(tmp_path):
    rec = _recording(tmp_path)
    rec.journal.flush()
    keys = Keys("nhtest/unit")
    rec.handle(keys, keys.status(2), msgpack.packb({"v": 2, "kind": "status",
                                                    "state": "running"}))
    rec.journal.tick()  # less than an interval later: nothing committed
    assert FLUSH_INTERVAL_S >= 0.1
    back = Recording.from_sqlite(tmp_path / DB_NAME)
    assert "2" not in back.agent_status and back.received.all()


def test_a_journal_that_cannot_be_written_does_not_stop_the_recording(tmp_path, capsys):
    rec = _recording(tmp_path, skip={(1, 10)})
    rec.journal.db.close()  # as good as a full disk: the next commit fails
    rec.journal.flush()
    assert rec.journal is None and "crash-safe recording stopped" in capsys.readouterr().err
    keys = Keys("nhtest/unit")
    rec.handle(keys, keys.state(1), encode(
        "state", robot=1, seq=10, t=0.2, z=[0.0] * 5, q=[0.0, 0.0, 0.1, 0.3, -0.2],
        zdot=[0.0] * 5, u=[0.0] * 3, nu=[0.0] * 3))
    s = rec.write(tmp_path / "out", True, "done")
    assert s["recording"]["complete"] and s["recording"]["samples_received"] == 44
    assert "journal_error" in s["recording"]


@pytest.mark.parametrize("damage", ["missing", "garbage", "truncated", "foreign", "empty"])
def test_an_unusable_database_is_one_line_naming_it(tmp_path, damage):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    db = run_dir / DB_NAME
    if damage == "garbage":
        db.write_bytes(b"this is not a database at all\n" * 100)
    elif damage == "truncated":
        rec = _recording(run_dir)
        rec.journal.close()
        data = db.read_bytes()
        db.write_bytes(data[: len(data) // 3])
    elif damage == "foreign":
        other = sqlite3.connect(db)
        other.execute("CREATE TABLE t (x)")
        other.commit()
        other.close()
    elif damage == "empty":
        db.write_bytes(b"")
    proc = _recover(run_dir)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(db) in lines[0], proc.stderr
    assert not (run_dir / "summary.json").exists()


# ------------------------------------------------------------------ process titles

@pytest.mark.fleet
def test_ps_shows_each_process_role_robot_and_prefix(tmp_path):
    port, prefix = free_port(), unique_prefix("title")
    endpoint = f"tcp/127.0.0.1:{port}"
    # a run that lasts while /proc is read (30 s of Case 1 take under a second at its fastest)
    cmd = fleet_command(CASE1, tmp_path / "run", port, prefix, "--duration", str(LONG_S),
                        "--progress-interval", "0.2")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        lines = []
        deadline = time.time() + 60
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("t = ") and float(line.split()[2]) > 0.2:
                break
            assert time.time() < deadline, "".join(lines)
        titles = {}
        for pid in set(processes_with(prefix) + processes_with(endpoint)):
            title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode()
            summary, _, args = title.partition(" (")
            titles[summary] = (args, Path(f"/proc/{pid}/comm").read_text().strip())
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, endpoint)
    expected = {f"nhfleet run paper-case1-eq22 {prefix} {endpoint}",
                f"nhfleet emulator {prefix} {endpoint}",
                f"nhfleet recorder {prefix} {endpoint}",
                # the preloaded parent the agents are forked from (agents/forkserver.py)
                f"nhfleet forkserver {prefix} {endpoint}",
                *(f"nhfleet agent {i} {prefix} {endpoint}" for i in range(1, 5)),
                f"nhfleet router {endpoint}"}
    assert set(titles) == expected, titles
    # then the process's own arguments, so that a search by them still finds it
    for i in range(1, 5):
        args, comm = titles[f"nhfleet agent {i} {prefix} {endpoint}"]
        assert args.endswith(f"--robot {i})") and str(CASE1) in args
        assert comm == f"nhfleet agent {i}"  # top's short name: the first 15 characters
    # the launcher's router also ends by itself once this fleet is gone
    assert titles[f"nhfleet router {endpoint}"][0] == (f"--listen {endpoint} "
                                                       f"--exit-after-fleet {prefix})")
    assert titles[f"nhfleet run paper-case1-eq22 {prefix} {endpoint}"][0].startswith("run ")
