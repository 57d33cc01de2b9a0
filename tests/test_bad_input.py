"""Bad input across the CLI (issue 18): one line on stderr, exit 2, nothing started.

Every case here runs ``nhfleet`` in-process (:func:`nhfleet.cli.main`): no fleet starts, as
none may for a bad value. ``check`` must refuse what ``run`` would refuse, through the same
reader, so each configuration case is tried on both (and on ``reference`` / ``compose``
where they read the same field).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from config_helpers import CONFIGS, load_toml, write_config

from nhfleet.cli import main

CASE1 = str(CONFIGS / "paper-case1-eq22.toml")


def cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """Run ``nhfleet argv`` in-process: its exit status and its stderr."""
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def refused(capsys: pytest.CaptureFixture[str], *argv: str, says: str = "") -> str:
    """``nhfleet argv`` must exit 2 with one line on stderr (containing ``says``)."""
    code, err = cli(capsys, *argv)
    lines = err.strip().splitlines()
    assert code == 2, (argv, code, err)
    assert len(lines) == 1, (argv, err)
    assert "Traceback" not in err
    assert says.lower() in err.lower(), (says, err)
    return lines[0]


# --- configuration: check refuses what run refuses -----------------------------------------

BAD_TABLES = [
    ({"scenario": {"duration_s": 0.005}}, "whole number of control periods"),
    ({"scenario": {"duration_s": 30.01}}, "whole number of control periods"),
    ({"runtime": {"period_s": 0.07}}, "whole number of control periods"),
    ({"faults": {"lost_timeout_s": 0}}, "[faults] lost_timeout_s"),
    ({"faults": {"lost_timeout_s": -1}}, "[faults] lost_timeout_s"),
    ({"faults": {"on_robot_lost": "bogus"}}, "[faults] on_robot_lost"),
    ({"scenario": {"duration_s": 1e308}}, "duration_s"),
    ({"scenario": {"duration_s": 1e12}}, "GiB"),
    ({"scenario": {"output_dt_s": 1e-9}}, "output_dt_s"),
    ({"runtime": {"period_s": 1e-9}}, "period_s"),
    ({"runtime": {"zenoh_config": "/nonexistent/zenoh.json5"}}, "no such file"),
    ({"runtime": {"listen": ["tcp/127.0.0.1:99999"]}}, "[runtime] listen"),
    ({"runtime": {"connect": ["garbage"]}}, "[runtime] connect"),
    ({"graph": {"robots": 7}}, "[graph] robots"),
]


@pytest.mark.parametrize(("tables", "says"), BAD_TABLES)
def test_check_and_run_refuse_the_same_config(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              tables: dict, says: str) -> None:
    cfg = write_config(tmp_path, "paper-case1-eq22", **tables)
    line = refused(capsys, "check", cfg, says=says)
    assert str(cfg) in line  # the file is named
    assert refused(capsys, "run", cfg, "--out", tmp_path / "run", "--quiet", says=says) == \
        line.replace("nhfleet check:", "nhfleet run:")
    assert not (tmp_path / "run").exists()  # nothing started, nothing written
    assert refused(capsys, "soak", cfg, "--minutes", "1", "--out", tmp_path / "soak",
                   says=says) == line.replace("nhfleet check:", "nhfleet soak:")
    assert not (tmp_path / "soak").exists()


@pytest.mark.parametrize("key", ["duration_s", "output_dt_s"])
def test_sizes_refused_by_reference_and_compose(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str],
                                                key: str) -> None:
    cfg = write_config(tmp_path, "paper-case1-eq22",
                       scenario={key: 1e308 if key == "duration_s" else 1e-9})
    refused(capsys, "reference", cfg, "--out", tmp_path / "ref", says=key)
    refused(capsys, "compose", cfg, "--out", tmp_path / "fleet.json", says=key)
    assert not (tmp_path / "fleet.json").exists()


@pytest.mark.parametrize("text", ["{ mode: 'client', bogus: [", "{ nonsense_key: 1 }"])
def test_malformed_zenoh_config_is_a_config_error(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str],
                                                  text: str) -> None:
    bad = tmp_path / "zenoh.json5"
    bad.write_text(text)
    cfg = write_config(tmp_path, "paper-case1-eq22", runtime={"zenoh_config": str(bad)})
    refused(capsys, "check", cfg, says="zenoh_config")
    # the same file given on the command line of a fleet process: one line, exit 2
    refused(capsys, "emulator", CASE1, "--zenoh-config", bad, says="zenoh_config")


def test_zenoh_config_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write_config(tmp_path, "paper-case1-eq22", runtime={"zenoh_config": str(tmp_path)})
    refused(capsys, "check", cfg, says="is a directory")
    refused(capsys, "run", CASE1, "--out", tmp_path / "run", "--zenoh-config", tmp_path,
            says="is a directory")


def test_bridge_signing_key_must_exist(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    data = load_toml("paper-case1-eq22")
    data["bridge"] = [{"robot": 1, "mavlink": "tcp:127.0.0.1:5760",
                       "signing_key": str(tmp_path / "missing.key")}]
    import tomli_w

    cfg = tmp_path / "bridged.toml"
    cfg.write_text(tomli_w.dumps(data))
    refused(capsys, "check", cfg, says="[[bridge]] #1 signing_key")


def test_scenario_duration_not_whole_periods_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.toml"
    refused(capsys, "scenario", "--robots", "4", "--graph", "ring", "--duration", "0.01",
            "--out", out, says="--duration")
    assert not out.exists()
    code, _ = cli(capsys, "scenario", "--robots", "4", "--graph", "ring", "--duration", "0.04",
                  "--out", out)
    assert code == 0
    assert cli(capsys, "check", out)[0] == 0  # what it writes, check accepts


# --- CONFIG that is not a scenario file --------------------------------------------------

COMMANDS_WITH_CONFIG = [
    ("check", "{cfg}"),
    ("run", "{cfg}", "--out", "{tmp}/run", "--quiet"),
    ("reference", "{cfg}", "--out", "{tmp}/ref"),
    ("compose", "{cfg}", "--out", "{tmp}/fleet.json"),
    ("secure", "init", "{cfg}", "--out", "{tmp}/sec"),
    ("soak", "{cfg}", "--minutes", "1", "--out", "{tmp}/soak"),
    ("bridge", "{cfg}", "--robot", "1"),
    ("agent", "{cfg}", "--robot", "1"),
]


@pytest.mark.parametrize("kind", ["directory", "binary"])
@pytest.mark.parametrize("argv", COMMANDS_WITH_CONFIG, ids=lambda a: a[0])
def test_config_not_a_text_file(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                kind: str, argv: tuple[str, ...]) -> None:
    if kind == "directory":
        cfg = tmp_path / "configs.toml"
        cfg.mkdir()
        says = "is a directory"
    else:
        cfg = tmp_path / "binary.toml"
        cfg.write_bytes(b"\xff\xfe\x00[scenario]\n")
        says = "not a text file"
    refused(capsys, *(a.format(cfg=cfg, tmp=tmp_path) for a in argv), says=says)
    assert not any((tmp_path / d).exists() for d in ("run", "ref", "sec", "soak", "fleet.json"))


# --- run files that are not a run --------------------------------------------------------

def _bad_run(tmp_path: Path, kind: str) -> Path:
    d = tmp_path / kind
    d.mkdir()
    npz = d / "trajectory.npz"
    if kind == "empty":
        npz.write_bytes(b"")
    elif kind == "truncated":
        np.savez(npz, t=np.arange(50.0), z=np.zeros((50, 4, 5)), q=np.zeros((50, 4, 5)))
        npz.write_bytes(npz.read_bytes()[:700])
    elif kind == "foreign":
        np.savez(npz, a=np.arange(3))
    elif kind == "wrong-shape":
        np.savez(npz, t=np.arange(3.0), z=np.zeros((3, 2)))
    else:
        np.savez(npz, t=np.arange(3.0))  # no state at all
    return d


# a run of times alone is no error for `report` (it says there is nothing to draw)
BAD_RUNS = [(c, k) for c in ("report", "animate", "export", "compare")
            for k in ("empty", "truncated", "foreign", "wrong-shape", "no-state")
            if (c, k) != ("report", "no-state")]


@pytest.mark.parametrize(("command", "kind"), BAD_RUNS)
def test_tools_on_a_bad_trajectory(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   kind: str, command: str) -> None:
    d = _bad_run(tmp_path, kind)
    extra = {"report": [], "animate": ["--out", tmp_path / "a.gif"],
             "export": ["--mcap", tmp_path / "x.mcap"], "compare": ["--out", tmp_path / "c"]}
    refused(capsys, command, d, *extra[command], says="trajectory.npz")


# --- flags --------------------------------------------------------------------------------

def _run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "good"
    d.mkdir()
    np.savez(d / "trajectory.npz", t=np.arange(3.0), z=np.zeros((3, 2, 5)),
             q=np.zeros((3, 2, 5)))
    return d


FLAG_CASES = [
    ("animate {run} --fps 0", "--fps"),
    ("animate {run} --speed nan", "--speed"),
    ("animate {run} --dpi 0", "--dpi"),
    ("animate {run} --out {tmp}/x.avi", ".avi"),
    ("export {run} --every 0", "--every"),
    ("export {run} --mcap {tmp}", "is a directory"),
    ("run {cfg} --out {tmp}/r --listen garbage", "--listen"),
    ("run {cfg} --out {tmp}/r --listen tcp/127.0.0.1:99999", "1..65535"),
    ("run {cfg} --out {tmp}/r --foxglove 99999", "--foxglove"),
    ("run {cfg} --out {tmp}/r --connect tcp/127.0.0.1", "host:port"),
    ("run {cfg} --out {tmp}/r --period -0.02", "--period"),
    ("run {cfg} --out {tmp}/r --time-scale inf", "--time-scale"),
    ("bench --sizes abc", "--sizes"),
    ("bench --json {tmp}", "is a directory"),
    ("run {cfg} --out {file}", "is a file"),
    ("reference {cfg} --out {file}", "is a file"),
    ("compare {run} --out {file}", "is a file"),
    ("scenario --robots 4 --graph ring --out {tmp}", "is a directory"),
    ("compose {cfg} --out {tmp}", "is a directory"),
    ("soak {cfg} --minutes 1 --loss 2", "--loss"),
    ("soak {cfg} --minutes 1 --flaps -3", "--flaps"),
    ("soak {cfg} --minutes 0", "--minutes"),
    ("router --listen tcp/127.0.0.1:0", "--listen"),
    ("agent {cfg} --robot 0", "--robot"),
    ("bridge {cfg} --robot 1 --rate nan", "--rate"),
    ("secure init {cfg} --out {tmp}/s --days 0", "--days"),
]


@pytest.mark.parametrize(("line", "says"), FLAG_CASES)
def test_bad_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str], line: str,
                   says: str) -> None:
    file = tmp_path / "a-file"
    file.write_text("x")
    run = _run_dir(tmp_path)
    argv = line.format(cfg=CASE1, tmp=tmp_path, run=run, file=file).split()
    refused(capsys, *argv, says=says)


def test_bench_json_checked_before_the_benchmark(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The refusal comes from the parser: not one benchmark section has run."""
    ro = tmp_path / "ro"
    ro.mkdir()
    refused(capsys, "bench", "--json", ro, "--sections", "reference", says="is a directory")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere chmod forbids")
def test_out_dir_not_writable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        refused(capsys, "reference", CASE1, "--out", ro / "ref", says="not writable")
    finally:
        ro.chmod(0o700)


# --- bad places: a run directory of another run, read-only, too small --------------------

@pytest.fixture
def small_disk(tmp_path: Path):
    """A 2 MiB tmpfs (mounting needs root), unmounted afterwards; a factory of options."""
    mounted: list[Path] = []

    def make(options: str = "size=2M") -> Path:
        if os.geteuid() != 0:
            pytest.skip("mounting a small tmpfs needs root")
        d = tmp_path / f"disk{len(mounted)}"
        d.mkdir()
        import subprocess

        subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(d)], check=True)
        mounted.append(d)
        return d

    yield make
    import subprocess

    for d in mounted:
        subprocess.run(["umount", "-l", str(d)], check=False)


def test_run_out_holding_a_run_is_refused(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    old = tmp_path / "old"
    old.mkdir()
    (old / "summary.json").write_text("{}")
    (old / "animation.gif").write_bytes(b"GIF89a")
    line = refused(capsys, "run", CASE1, "--out", old, "--quiet", says="holds a run already")
    assert "--force" in line
    assert (old / "summary.json").read_text() == "{}" and (old / "animation.gif").exists()
    assert not (old / "logs").exists()  # no process was started


def test_run_out_on_a_read_only_file_system(small_disk, capsys: pytest.CaptureFixture[str]
                                            ) -> None:
    ro = small_disk("ro,size=1M")
    refused(capsys, "run", CASE1, "--out", ro / "run", "--quiet", says="read-only")
    refused(capsys, "reference", CASE1, "--out", ro / "ref", says="read-only")
    refused(capsys, "scenario", "--robots", "4", "--graph", "ring", "--out", ro / "s.toml",
            says="read-only")


def test_run_out_without_room_for_the_recording(small_disk,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    disk = small_disk("size=2M")
    line = refused(capsys, "run", CASE1, "--out", disk / "run", "--quiet", says="MiB free")
    assert "needs about" in line
    assert not (disk / "run" / "logs").exists()


def test_recover_a_truncated_journal_leaves_no_files(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    import sqlite3

    d = tmp_path / "crashed"
    d.mkdir()
    db = sqlite3.connect(d / "recording.sqlite")
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
    db.executemany("INSERT INTO meta VALUES (?, ?)", [(f"k{i}", "x" * 500) for i in range(200)])
    db.commit()
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    raw = (d / "recording.sqlite").read_bytes()
    (d / "recording.sqlite").write_bytes(raw[: len(raw) // 2])
    for suffix in ("-wal", "-shm"):
        (d / f"recording.sqlite{suffix}").unlink(missing_ok=True)
    code, err = cli(capsys, "recover", d)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "recording.sqlite" in err
    assert sorted(p.name for p in d.iterdir()) == ["recording.sqlite"]


def test_bridge_with_no_router_is_one_line(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = write_config(tmp_path, "paper-case1-eq22", runtime={"clock": "realtime"})
    code, err = cli(capsys, "bridge", cfg, "--robot", "1", "--mavlink", "tcp:127.0.0.1:9",
                    "--connect", f"tcp/127.0.0.1:{port}", "--tlog", tmp_path / "b.tlog")
    assert code == 1, err
    *said, last = err.strip().splitlines()
    assert "Traceback" not in err and all(line.startswith("bridge 1: ") for line in said)
    assert last.startswith("nhfleet bridge: Zenoh refused the session") and "router" in last


def test_check_refuses_a_security_dir_of_another_fleet(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    sec = tmp_path / "sec"
    assert cli(capsys, "secure", "init", CASE1, "--out", sec, "--prefix", "nhfleet/other")[0] == 0
    cfg = write_config(tmp_path, "paper-case1-eq22", runtime={"security_dir": str(sec)})
    line = refused(capsys, "check", cfg, says="[runtime] security_dir")
    assert "written for prefix 'nhfleet/other'" in line
    assert refused(capsys, "run", cfg, "--out", tmp_path / "run", "--quiet") == \
        line.replace("nhfleet check:", "nhfleet run:")


def test_run_foxglove_port_in_use_refused_before_the_fleet(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        refused(capsys, "run", CASE1, "--out", tmp_path / "run", "--quiet", "--foxglove",
                str(port), says=f"--foxglove {port}")
    assert not (tmp_path / "run" / "logs").exists()
