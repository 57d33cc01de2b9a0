"""``nhfleet paper --out DIR``: the paper's Figs. 3-7 and 9-13 from its four configs.

:func:`write_paper` runs the reference solver (:func:`nhfleet.reference.run_reference`) on
every config of :data:`PAPER_CASES` into ``DIR/runs/<config name>/`` with its
``report.md``, overlays each case's two runs with
:func:`~nhfleet.report.compare.write_comparison` into ``DIR/<stem>_*`` and writes the index
``DIR/README.md``, which maps each paper figure number to its file.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from nhfleet.net.config import flags
from nhfleet.report.compare import write_comparison
from nhfleet.report.markdown import span, table
from nhfleet.report.single import write_report
from nhfleet.report.styles import RUN_STYLES

__all__ = ["PaperCase", "PAPER_CASES", "default_configs_dir", "write_paper",
           "add_paper_arguments", "paper_main"]


@dataclass(frozen=True)
class PaperCase:
    """One simulation case of the paper's Section 5 and the figures it plots.

    Attributes
    ----------
    stem : str
        Prefix of the comparison files (:func:`~nhfleet.report.compare.write_comparison`).
    title : str
        Title of the comparison; the figure numbers are prepended.
    figures : tuple of int
        The paper's figure numbers of ``z_i1 .. z_i5``.
    runs : tuple of (str, str)
        ``(config name, legend label)`` in the paper's line-style order (solid, dash-dot).
    caption : str
        The paper's caption, with ``{c}`` for the component number.
    """

    stem: str
    title: str
    figures: tuple[int, ...]
    runs: tuple[tuple[str, str], ...]
    caption: str


#: The paper's two cases: Figs. 3-7 (Case 1) and Figs. 9-13 (Case 2).
PAPER_CASES = (
    PaperCase(
        "fig3-7_case1", "Case 1, graph A1 without delay: law (17) vs law (22)", (3, 4, 5, 6, 7),
        (("paper-case1-eq17", "law (17)"), ("paper-case1-eq22", "law (22)")),
        "Profiles of the states z_i{c} with controller (17) and controller (22)",
    ),
    PaperCase(
        "fig9-13_case2", "Case 2, law (31) on graph A2: delay τ = 0.5 s vs 2.5 s",
        (9, 10, 11, 12, 13),
        (("paper-case2-eq31-tau0.5", "τ = 0.5 s"), ("paper-case2-eq31-tau2.5", "τ = 2.5 s")),
        "Profiles of the states z_i{c} with communication delays τ = 0.5 s and τ = 2.5 s",
    ),
)


def default_configs_dir() -> Path:
    """The paper's scenarios shipped with the package (``nhfleet.configs``, package data)."""
    from importlib import resources

    return Path(str(resources.files("nhfleet.configs")))


def write_paper(
    out_dir: str | Path,
    model: str = "z",
    configs_dir: str | Path | None = None,
    log: Callable[[str], None] | None = print,
) -> Path:
    """Reproduce the paper's Figs. 3-7 and 9-13 from its four shipped configs.

    Runs the reference solver on every config of :data:`PAPER_CASES` into
    ``out_dir/runs/<config name>/`` and writes its
    :func:`~nhfleet.report.single.write_report`, then the comparisons ``out_dir/<stem>_*``
    of :func:`~nhfleet.report.compare.write_comparison` and the index
    ``out_dir/README.md``, which maps each paper figure number to its file.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (created if needed; existing files are overwritten).
    model : {"z", "plant"}
        Model of the reference solver (:func:`nhfleet.reference.solve_reference`).
    configs_dir : str or Path, optional
        Directory of the ``paper-*.toml`` configs; default :func:`default_configs_dir`.
    log : callable, optional
        Receives one line per step; ``None`` for silence.

    Returns
    -------
    Path
        The path of ``out_dir/README.md``.
    """
    # the solver (scipy) is needed by this command only, not by report or compare
    from nhfleet.reference import run_reference

    out = Path(out_dir)
    configs = Path(configs_dir) if configs_dir is not None else default_configs_dir()
    say = log or (lambda _line: None)
    written: list[tuple[PaperCase, list[Path]]] = []
    run_rows: list[tuple[str, str, str]] = []
    for case in PAPER_CASES:
        dirs = []
        for k, (name, label) in enumerate(case.runs):
            cfg, run = configs / f"{name}.toml", out / "runs" / name
            started = time.perf_counter()
            _, res, _ = run_reference(cfg, run, model=model)
            write_report(run)
            say(f"{name}: {res.t.size} samples in {time.perf_counter() - started:.1f} s, "
                f"report {run / 'report.md'}")
            dirs.append(run)
            rel = run.relative_to(out).as_posix()
            run_rows.append((f"[{name}]({rel}/report.md)", cfg.as_posix(),
                             f"{label}: {RUN_STYLES[k][0]} in {case.stem}_*"))
        paths = write_comparison(dirs, [lab for _, lab in case.runs], out, case.title,
                                 case.stem, figure_numbers=case.figures)
        say(f"Figs. {span(case.figures)}: {paths[-1]}")
        written.append((case, paths))
    index = out / "README.md"
    index.write_text(_paper_index(written, run_rows, model))
    say(f"index: {index}")
    return index


def _paper_index(
    written: Sequence[tuple[PaperCase, list[Path]]], run_rows: Sequence[tuple[str, ...]],
    model: str,
) -> str:
    """``README.md`` of ``nhfleet paper``: paper figure -> file, then the runs."""
    rows = []
    for case, paths in written:
        for c, num in enumerate(case.figures):
            name = paths[c].name
            rows.append((f"Fig. {num}", case.caption.format(c=c + 1), f"[{name}]({name})"))
    parts = [
        "# The paper's simulation figures, reproduced by nhfleet",
        f"Written by `nhfleet paper --model {model}`: the reference solver on the paper's "
        "four configs, one figure per paper figure. Colour: robot; solid and dash-dot lines: "
        "the paper's first and second simulation of each case.",
        table(("paper figure", "paper caption", "reproduced by"), rows),
        "## All five components at once, and the final values",
        # paths of write_comparison: 5 single-component figures, the combined one, the .md
        table(("figures", "combined figure", "figures and tables"),
              [(f"Figs. {span(case.figures)}", f"[{paths[5].name}]({paths[5].name})",
                f"[{paths[6].name}]({paths[6].name})") for case, paths in written]),
        "## Runs",
        table(("run report", "config", "drawn as"), run_rows),
        "## Not reproduced",
        "Figs. 1, 2 and 8 are not simulation output: a drawing of the robot and the "
        "communication graphs G1 and G2, which the configs give as their adjacency matrices "
        "A1 (Eq. 36) and A2 (Eq. 37). The paper's text names law (27) for Case 2; its gains "
        "p1 = q2 = k3 = 1.5 are those of law (31), which the configs use (ERRATA.md, "
        "section 6).",
    ]
    return "\n\n".join(parts) + "\n"


def add_paper_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet paper``."""
    p.add_argument("--out", required=True, type=flags.out_dir, help="output directory")
    p.add_argument("--model", choices=("z", "plant"), default="z",
                   help="integrate the transformed system (4), as the paper, or the plants (2)")
    p.add_argument("--configs", default=None,
                   help="directory of the paper-*.toml configs (default: the shipped ones)")
    p.add_argument("--html", action="store_true",
                   help="also write DIR/report.html: the index with every figure inline")


def paper_main(args: argparse.Namespace) -> int:
    """Run ``nhfleet paper``."""
    write_paper(args.out, model=args.model, configs_dir=args.configs)
    if getattr(args, "html", False):
        from nhfleet.report.html import write_paper_html

        print(f"wrote {write_paper_html(args.out)}")
    return 0
