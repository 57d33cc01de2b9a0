"""``nhfleet run --out`` onto an earlier run's directory: refused (tests/test_bad_input.py),
or with ``--force`` cleared first, so nothing of the old run (its figures, animation, MCAP)
is left beside the new recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from runtime_helpers import CONFIGS, run_fleet

pytestmark = pytest.mark.fleet


def test_force_clears_an_earlier_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "summary.json").write_text('{"old": true}')
    (out / "recording.sqlite").write_bytes(b"old")
    for name in ("animation.gif", "run.mcap", "report.md", "logs/agent-9.log"):
        (out / name).write_text("old")
    res = run_fleet(CONFIGS / "paper-case1-eq22.toml", out, "--duration", "1", "--quiet",
                    "--force", tag="force")
    assert res.returncode == 0, res.stderr
    assert not any((out / n).exists() for n in ("animation.gif", "run.mcap", "report.md",
                                                "logs/agent-9.log"))
    summary = json.loads((out / "summary.json").read_text())
    assert "old" not in summary and summary["recording"]["complete"]
