"""A disk that fills up during a run (issue 18): the fleet stops in order, the run says why
in one line, and the journal holds every sample committed before, for ``nhfleet recover``.

The disk is a small tmpfs (mounting needs root: the test is skipped otherwise); once the
recorder's journal is being written, a ballast file takes every byte left.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
from runtime_helpers import (
    CONFIGS,
    NHFLEET,
    REPO,
    fleet_command,
    free_port,
    kill_all,
    processes_with,
    unique_prefix,
)

pytestmark = [pytest.mark.fleet,
              pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root")]


@pytest.fixture
def disk(tmp_path: Path):
    d = tmp_path / "disk"
    d.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8M", "tmpfs", str(d)], check=True)
    yield d
    subprocess.run(["umount", "-l", str(d)], check=False)


def test_a_disk_full_mid_run_stops_in_order_with_the_journal_intact(disk: Path) -> None:
    out = disk / "run"
    prefix, port = unique_prefix("full"), free_port()
    # realtime: the disk must fill while the fleet runs (a lockstep Case 1 now writes its
    # whole recording within a few seconds, before the ballast could come)
    cmd = fleet_command(CONFIGS / "paper-case1-eq22.toml", out, port, prefix, "--quiet",
                        "--clock", "realtime")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO)
    try:
        deadline = time.monotonic() + 120
        journal = out / "recording.sqlite-wal"
        while not (journal.is_file() and journal.stat().st_size > 100_000):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        with open(disk / "ballast", "wb") as f:  # every byte left
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        _, err = proc.communicate(timeout=240)
    finally:
        kill_all(prefix, f"127.0.0.1:{port}")
    assert proc.returncode == 1, err
    assert "Traceback" not in err
    assert f"the file system of {out} is full" in err and f"nhfleet recover {out}" in err
    assert processes_with(prefix) == []  # stopped in order, nothing left behind
    (disk / "ballast").unlink()
    res = subprocess.run([*NHFLEET, "recover", str(out)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    import json

    rec = json.loads((out / "summary.json").read_text())["recording"]
    assert 0 < rec["samples_received"] < rec["samples_expected"]
