"""``nhfleet report``: figures and report.md of a run directory."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from nhfleet.cli import main
from nhfleet.report import FIGURES, fmt, write_report

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _short_config(tmp: Path, name: str, duration_s: float = 3.0) -> Path:
    text = (CONFIGS / f"{name}.toml").read_text()
    assert "duration_s = " in text
    lines = [f"duration_s = {duration_s}" if ln.startswith("duration_s") else ln
             for ln in text.splitlines()]
    cfg = tmp / f"{name}.toml"
    cfg.write_text("\n".join(lines) + "\n")
    return cfg


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3 s reference run of the paper's Case 1 under law (22), reported once."""
    tmp = tmp_path_factory.mktemp("case1")
    out = tmp / "run"
    assert main(["reference", str(_short_config(tmp, "paper-case1-eq22")), "--out",
                 str(out)]) == 0
    write_report(out)
    return out


def _copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in ("trajectory.npz", "summary.json"):
        shutil.copy(src / f, dst / f)
    return dst


def _assert_figure(path: Path) -> None:
    assert path.read_bytes()[:8] == PNG_MAGIC, path
    img = imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4), img.shape
    h, w = img.shape[:2]
    assert 800 <= h <= 4000 and 800 <= w <= 4000, (path.name, img.shape)
    rgb = img[..., :3]
    assert rgb.std() > 0.05, f"{path.name} looks blank"
    # drawn lines in colour, not only black axes on white
    assert (rgb.max(axis=-1) - rgb.min(axis=-1) > 0.3).mean() > 1e-3, path.name


def test_figures_are_valid_pngs(run_dir: Path) -> None:
    for name in FIGURES:
        _assert_figure(run_dir / name)


def test_report_md_embeds_figures_and_summary_values(run_dir: Path) -> None:
    md = (run_dir / "report.md").read_text()
    summary = json.loads((run_dir / "summary.json").read_text())
    for name in FIGURES:
        assert f"]({name})" in md
    assert summary["scenario"] in md
    assert "Eq. (22)" in md and "Theorem 2" in md and "reference, model z" in md
    for comp in ("z1", "z2", "z3", "z4", "z5"):
        assert f"| {comp} | {fmt(summary['final_spread'][comp])} | " \
               f"{fmt(summary['final_abs_max'][comp])} |" in md
    cons = summary["consensus"]
    for c in ("c1", "c4", "c5"):
        row = (f"| {c} | {fmt(cons['predicted'][c])} | {fmt(cons['reached_mean'][c])} | "
               f"{fmt(cons['abs_error'][c])} |")
        assert row in md
    for key, v in summary["singular_margin"].items():
        assert f"| {key} | {fmt(v['min'])} | {fmt(v['t_s'])} | {v['robot']} |" in md
    for robot, v in summary["peak_abs_nu"].items():
        assert f"| {robot} | {fmt(v['nu1'])} | {fmt(v['nu2'])} | {fmt(v['nu3'])} | " \
               f"{fmt(v['norm'])} |" in md
    assert "not in summary.json" not in md
    assert "## Notes" not in md


def test_cli_report_prints_path(run_dir: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    d = _copy_run(run_dir, tmp_path / "copy")
    assert main(["report", str(d)]) == 0
    assert f"wrote {d / 'report.md'}" in capsys.readouterr().out
    assert all((d / name).is_file() for name in FIGURES)


def test_nan_inputs_and_missing_keys_do_not_crash(run_dir: Path, tmp_path: Path) -> None:
    d = _copy_run(run_dir, tmp_path / "broken")
    with np.load(d / "trajectory.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["nu"][10:20, 0, :] = np.nan  # a singular point
    arrays["nu"][25, 1, 0] = np.inf
    arrays["nu"][:, 2, :] = 0.0  # nothing positive to show on a log axis
    del arrays["margin"], arrays["robots"]  # optional: recomputed from q / numbered 1..N
    arrays["hops"] = np.zeros((arrays["t"].size, 4))  # unknown extra array: ignored
    np.savez(d / "trajectory.npz", **arrays)
    summary = json.loads((d / "summary.json").read_text())
    for key in ("consensus", "peak_abs_nu", "producer"):
        del summary[key]
    summary["network"] = {"messages": {"sent": 1234, "lost": 5}, "transport": "zenoh"}
    summary["huge"] = {"samples": list(range(500))}
    (d / "summary.json").write_text(json.dumps(summary))

    md = write_report(d).read_text()
    for name in FIGURES:
        _assert_figure(d / name)
    assert "`consensus` is not in summary.json" in md
    assert "`peak_abs_nu` is not in summary.json" in md
    assert "missing from summary.json: `consensus`, `peak_abs_nu`, `producer`" in md
    assert "`nu` has 11 non-finite samples" in md
    assert "| messages.sent | 1234 |" in md and "| transport | zenoh |" in md
    assert "`huge`: not a simple table" in md


def test_without_summary_json(run_dir: Path, tmp_path: Path) -> None:
    d = _copy_run(run_dir, tmp_path / "nosummary")
    (d / "summary.json").unlink()
    md = write_report(d).read_text()
    assert "`summary.json` is missing" in md
    assert all((d / name).is_file() for name in FIGURES)


def test_missing_trajectory_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="trajectory"):
        write_report(tmp_path)


def test_formation_run_reports_offsets(tmp_path: Path) -> None:
    out = tmp_path / "formation"
    cfg = _short_config(tmp_path, "formation-square-eq22", duration_s=2.0)
    assert main(["reference", str(cfg), "--out", str(out)]) == 0
    md = write_report(out).read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert "### Formation" in md
    for i, off in enumerate(summary["formation"]["offsets_m"]):
        assert f"| {i + 1} | {fmt(off)} |" in md
    assert "Formation (barred, Eq. 34)" in md
    _assert_figure(out / "paths.png")
