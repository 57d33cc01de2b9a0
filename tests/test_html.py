"""``nhfleet report DIR --html`` and ``nhfleet paper --html``: one self-contained page,
loaded in headless Chromium (installed from Debian's ``chromium`` package when missing):
every figure rendered, no console error, the tables a user reads."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
from browser_helper import chromium, inspect_page
from config_helpers import write_config
from runtime_helpers import run_fleet

from nhfleet.cli import main
from nhfleet.report.html import HTML_NAME
from nhfleet.runfiles import read_summary

OUTAGE = {"sender": 3, "receiver": 1, "start_s": 1.0, "end_s": 2.0}


@pytest.fixture(scope="module")
def browser() -> str:
    path, why = chromium()
    if path is None:
        pytest.skip(f"headless Chromium unavailable: {why}")
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s networked lockstep run of the formation with 5 % loss and an outage, reported."""
    tmp = tmp_path_factory.mktemp("html")
    cfg = write_config(tmp, "formation-square-eq22", name="html-form",
                       scenario={"duration_s": 4.0},
                       network={"loss_probability": 0.05, "outages": [OUTAGE]})
    out = tmp / "run"
    res = run_fleet(cfg, out, tag="html")
    assert res.returncode == 0, res.stdout + res.stderr
    assert main(["report", str(out), "--html"]) == 0
    return out


@pytest.mark.fleet
def test_the_page_needs_no_other_file(run_dir: Path) -> None:
    text = (run_dir / HTML_NAME).read_text()
    srcs = re.findall(r'(?:src|href)="([^"]*)"', text)
    assert srcs, "no image at all"
    for s in srcs:
        # images inline; the only links left are to the other reports beside it (none here)
        assert s.startswith("data:") or s.startswith("#"), s
    assert "<script" not in text and "http://" not in text and "https://" not in text
    assert not (run_dir / "animation.gif").exists()  # drawn for the page, not left behind


@pytest.mark.browser
@pytest.mark.fleet
def test_chromium_renders_every_figure_without_an_error(run_dir: Path, browser: str,
                                                        tmp_path: Path) -> None:
    # moved alone to another directory: what a colleague who got it by mail opens
    alone = tmp_path / "mailed.html"
    shutil.copy(run_dir / HTML_NAME, alone)
    shown = inspect_page(browser, alone)
    assert shown["errors"] == []
    imgs = shown["images"]
    assert [i["alt"] for i in imgs] == ["animation of the fleet", "z_profiles", "paths",
                                        "actuation"]
    for img in imgs:
        assert img["complete"] and img["naturalWidth"] > 0 and img["naturalHeight"] > 0, img
    assert imgs[0]["src"].startswith("data:image/gif;base64,")
    text = shown["text"]
    summary = read_summary(run_dir)
    assert shown["title"] == "nhfleet run report: formation-square-eq22"
    for heading in ("Animation", "Figures", "Summary", "Consensus", "Singular margins",
                    "Network statistics", "Assumption checks", "Scenario"):
        assert heading in text, heading
    assert "Theorem 2" in text and "every assumption holds" in text
    # the network table: the link in outage, 3 -> 1, with its own counts
    link = next(ln for ln in summary["network"]["links"]
                if (ln["sender"], ln["receiver"]) == (3, 1))
    assert link["dropped_outage"] > 0
    row = (f"3 → 1\t{link['tau_s']:g}\t{link['sent']}\t{link['delivered']}\t"
           f"{link['dropped']}\t{link['dropped_loss']}\t{link['dropped_burst']}\t"
           f"{link['dropped_outage']}")
    assert row in text, text[text.find("Network statistics"):][:800]
    assert '"loss_probability": 0.05' in text  # the scenario as run
    assert shown["tables"] >= 8


@pytest.mark.browser
def test_the_checker_sees_a_broken_image_and_a_console_error(browser: str,
                                                             tmp_path: Path) -> None:
    """The browser test can fail: a missing figure and a script error are both reported."""
    bad = tmp_path / "bad.html"
    bad.write_text('<!DOCTYPE html><html><head><link rel="icon" href="data:,"></head><body>'
                   '<img alt="gone" src="nowhere.png"><script>console.error("boom")</script>'
                   "</body></html>")
    shown = inspect_page(browser, bad)
    assert shown["images"][0]["naturalWidth"] == 0
    assert any("boom" in e for e in shown["errors"])
    assert any("nowhere.png" in e or "ERR_FILE_NOT_FOUND" in e for e in shown["errors"])


@pytest.mark.browser
def test_paper_html_shows_every_reproduced_figure(browser: str, tmp_path: Path) -> None:
    configs = tmp_path / "configs"
    configs.mkdir()
    for name in ("paper-case1-eq17", "paper-case1-eq22", "paper-case2-eq31-tau0.5",
                 "paper-case2-eq31-tau2.5"):
        write_config(configs, name, scenario={"duration_s": 3.0})
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--configs", str(configs), "--html"]) == 0
    shown = inspect_page(browser, out / HTML_NAME)
    assert shown["errors"] == []
    titles = [i["alt"] for i in shown["images"]]
    # Figs. 3-7 and 9-13 one by one, then the two combined figures
    assert len(titles) == 12, titles
    assert all(i["naturalWidth"] > 0 for i in shown["images"])
    for fig in (3, 4, 5, 6, 7, 9, 10, 11, 12, 13):
        assert f"Fig. {fig}\t" in shown["text"]


@pytest.mark.fleet
def test_a_broken_assumption_is_shown(run_dir: Path, tmp_path: Path) -> None:
    """Law (22) needs a balanced graph: an unbalanced one is named on the page."""
    import json

    from nhfleet.report.html import _checks_section
    from nhfleet.runfiles import load_run

    dst = tmp_path / "run"
    dst.mkdir()
    for f in ("trajectory.npz", "summary.json"):
        shutil.copy(run_dir / f, dst / f)
    s = json.loads((dst / "summary.json").read_text())
    s["config"]["graph"]["adjacency_per_s"][0][1] = 0.7  # robot 1 also hears 2: unbalanced
    (dst / "summary.json").write_text(json.dumps(s))
    section = _checks_section(load_run(dst))
    assert "assumptions fail" in section and "balanced" in section, section
    assert "recorded at run time: []" in section


def test_reference_run_page_says_it_has_no_network(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, "paper-case1-eq17", scenario={"duration_s": 2.0})
    out = tmp_path / "ref"
    assert main(["reference", str(cfg), "--out", str(out)]) == 0
    from nhfleet.report import write_report
    from nhfleet.report.html import write_run_html

    write_report(out)
    text = write_run_html(out, animation=False).read_text()
    assert "a reference run has no network" in text and "<h2>Animation</h2>" not in text
    # law (17): consensus on z1, z4, z5 at the averages of Eq. (20), checked afresh
    assert "Theorem 1" in text and "every assumption holds" in text
    assert text.count("data:image/png;base64,") == 3
