"""``nhfleet compare`` and ``nhfleet paper``: overlaid z profiles in the paper's style."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from nhfleet.cli import main
from nhfleet.report import PAPER_CASES, RUN_STYLES, fmt, write_comparison

__all__: list[str] = []

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
COMPONENTS = [f"z{c}" for c in range(1, 6)]

# A three-robot directed ring (balanced, with a spanning tree: Assumption 1), 3 s long.
_RING = """\
[scenario]
name = "{name}"
duration_s = 3.0
output_dt_s = 0.01

[transform]
rho_rad_s = 1.0

[law]
equation = {equation}
{gains}
[graph]
adjacency_per_s = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]

[initial]
z = [[0.4, 0.5, -0.5, 1.0, -1.0], [-0.3, -1.0, 1.0, 2.0, 0.5], [0.1, 0.0, 0.3, -1.5, 1.5]]
"""
_PINNING = """\
p_per_s = [1.0, 0.0, 0.0]
q_per_s = [0.0, 1.0, 0.0]
k_per_s = [0.0, 0.0, 1.0]
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two short reference runs of the ring: consensus law (17) and pinned law (22)."""
    tmp = tmp_path_factory.mktemp("ring")
    dirs = []
    for name, equation, gains in (("ring-eq17", 17, ""), ("ring-eq22", 22, _PINNING)):
        cfg = tmp / f"{name}.toml"
        cfg.write_text(_RING.format(name=name, equation=equation, gains=gains))
        out = tmp / name
        assert main(["reference", str(cfg), "--out", str(out)]) == 0
        dirs.append(out)
    return dirs


@pytest.fixture(scope="module")
def compared(runs: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``nhfleet compare`` of the two ring runs."""
    out = tmp_path_factory.mktemp("compare") / "cmp"
    assert main(["compare", *map(str, runs), "--labels", "law (17)", "law (22)", "--out",
                 str(out), "--title", "ring: law (17) vs law (22)", "--stem", "ring"]) == 0
    return out


def _assert_figure(path: Path) -> np.ndarray:
    """A real, non-blank PNG with coloured lines; returns its RGB pixels."""
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC, path
    rgb = imread(path)[..., :3]
    assert rgb.shape[0] >= 600 and rgb.shape[1] >= 600, (path.name, rgb.shape)
    assert rgb.std() > 0.05, f"{path.name} looks blank"
    colourful = (rgb.max(axis=-1) - rgb.min(axis=-1)) > 0.3
    assert colourful.mean() > 1e-3, f"{path.name} has no coloured robot lines"
    return rgb


def _table_rows(md: str, heading: str) -> dict[str, list[str]]:
    """The body rows of the first markdown table after ``heading``, keyed by first cell."""
    lines = md.split(heading, 1)[1].splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("|"))
    block = []
    for line in lines[start + 2:]:  # after the header and the |---| line
        if not line.startswith("|"):
            break
        block.append([c.strip() for c in line.strip().strip("|").split("|")])
    return {r[0]: r[1:] for r in block}


def test_compare_writes_five_component_figures_and_a_combined_one(compared: Path) -> None:
    names = [f"ring_z{c}.png" for c in range(1, 6)] + ["ring_z.png"]
    pixels = [_assert_figure(compared / n) for n in names]
    # One component per figure: no two of the five single-component figures are alike.
    for a in range(5):
        for b in range(a + 1, 5):
            assert pixels[a].shape != pixels[b].shape or not np.array_equal(
                pixels[a], pixels[b]), (names[a], names[b])
    combined = imread(compared / "ring_z.png")
    single = imread(compared / "ring_z1.png")
    assert combined.shape[0] > 1.5 * single.shape[0], "the combined figure has five panels"


def test_compare_markdown_embeds_figures_and_tabulates_summaries(
    runs: list[Path], compared: Path
) -> None:
    md = (compared / "ring.md").read_text()
    for n in [f"ring_z{c}.png" for c in range(1, 6)] + ["ring_z.png"]:
        assert f"]({n})" in md, n
    assert "ring: law (17) vs law (22)" in md
    styles = _table_rows(md, "# ring: law (17) vs law (22)")
    assert styles["law (17)"][0] == RUN_STYLES[0][0] == "solid"
    assert styles["law (22)"][0] == RUN_STYLES[1][0] == "dash-dot"

    spread = _table_rows(md, "### Spread")
    absmax = _table_rows(md, "### max_i |z_ic|")
    for label, run in zip(("law (17)", "law (22)"), runs, strict=True):
        summary = json.loads((run / "summary.json").read_text())
        assert spread[label] == [fmt(summary["final_spread"][c]) for c in COMPONENTS]
        assert absmax[label] == [fmt(summary["final_abs_max"][c]) for c in COMPONENTS]
    # The pinned law (22) drives z1 towards zero, the consensus law (17) does not: the two
    # rows come from different runs, not from one summary read twice.
    assert spread["law (17)"] != spread["law (22)"]


def test_compare_draws_each_run_component_robot(
    runs: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The drawn lines are the runs' data: component c in figure c, colour per robot (the
    same in both runs), line style per run (solid, then dash-dot)."""
    from matplotlib.colors import to_rgba
    from matplotlib.figure import Figure

    import nhfleet.report.figures as report

    figures: dict[str, Figure] = {}
    save = report._save

    def keep(fig: Figure, path: Path) -> None:
        figures[path.name] = fig
        save(fig, path)

    monkeypatch.setattr(report, "_save", keep)
    write_comparison(runs, ["A", "B"], tmp_path, "data check", "d")
    data = []
    for r in runs:
        with np.load(r / "trajectory.npz") as npz:
            data.append({k: npz[k] for k in ("t", "z")})
    for c in range(5):
        (ax,) = figures[f"d_z{c + 1}.png"].axes
        lines = [ln for ln in ax.get_lines() if ln.get_xdata().size > 1]
        assert len(lines) == 2 * 3, "one line per robot and run"
        for k, d in enumerate(data):
            for i in range(3):
                ln = lines[3 * k + i]
                np.testing.assert_array_equal(ln.get_xdata(), d["t"])
                np.testing.assert_array_equal(ln.get_ydata(), d["z"][:, i, c])
                assert to_rgba(ln.get_color()) == to_rgba(lines[i].get_color())
                assert (ln.get_linestyle() == "-") == (k == 0), "solid, then dashed"
        assert len({to_rgba(lines[i].get_color()) for i in range(3)}) == 3
    combined = figures["d_z.png"].axes
    assert len(combined) == 5
    for c, ax in enumerate(combined):
        np.testing.assert_array_equal(ax.get_lines()[0].get_ydata(), data[0]["z"][:, 0, c])


def test_compare_rejects_bad_arguments(runs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "bad"
    assert main(["compare", *map(str, runs), "--labels", "only one", "--out", str(out)]) == 2
    assert not out.exists() or not any(out.iterdir())
    assert main(["compare", str(tmp_path), "--out", str(out)]) == 2  # not a run directory
    with pytest.raises(ValueError, match="line style"):
        write_comparison([runs[0]] * (len(RUN_STYLES) + 1), ["x"] * (len(RUN_STYLES) + 1),
                         out, "too many", "many")
    with pytest.raises(ValueError, match="plain file name"):
        write_comparison(runs, ["a", "b"], out, "t", "sub/dir")


def test_compare_labels_default_to_directory_names(runs: list[Path], tmp_path: Path) -> None:
    assert main(["compare", *map(str, runs), "--out", str(tmp_path)]) == 0
    md = (tmp_path / "compare.md").read_text()
    assert "# ring-eq17 vs ring-eq22" in md


@pytest.mark.slow  # every paper case through the reference solver and its figures
def test_paper_reproduces_every_simulation_figure(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--model", "z"]) == 0
    index = (out / "README.md").read_text()
    mapping = dict(re.findall(r"^\| Fig\. (\d+) \|.*\]\(([^)]+\.png)\) \|$", index, re.M))
    assert sorted(map(int, mapping)) == [3, 4, 5, 6, 7, 9, 10, 11, 12, 13]
    for num, name in mapping.items():
        case = next(c for c in PAPER_CASES if int(num) in c.figures)
        assert name == f"{case.stem}_z{case.figures.index(int(num)) + 1}.png", (num, name)
        _assert_figure(out / name)
    for case in PAPER_CASES:
        _assert_figure(out / f"{case.stem}_z.png")
        md = (out / f"{case.stem}.md").read_text()
        assert f"Paper Figs. {case.figures[0]}-{case.figures[-1]}" in md
        spread = _table_rows(md, "### Spread")
        for name, label in case.runs:
            run = out / "runs" / name
            assert (run / "report.md").is_file(), run
            summary = json.loads((run / "summary.json").read_text())
            assert summary["producer"]["model"] == "z"
            assert spread[label] == [fmt(summary["final_spread"][c]) for c in COMPONENTS]
            assert f"(runs/{name}/report.md)" in index
    # What the paper's figures show: law (17) reaches consensus on z1, z4, z5 (Theorem 1);
    # law (22) and law (31) bring every state near zero (Theorems 2 and 4).
    s17 = json.loads((out / "runs/paper-case1-eq17/summary.json").read_text())
    assert max(s17["final_spread"][c] for c in ("z1", "z4", "z5")) < 1e-6
    assert s17["final_abs_max"]["z4"] > 1.0  # consensus on c4 = 1.525, not on zero
    for name in ("paper-case1-eq22", "paper-case2-eq31-tau0.5", "paper-case2-eq31-tau2.5"):
        s = json.loads((out / "runs" / name / "summary.json").read_text())
        assert max(s["final_abs_max"].values()) < 0.5, name
