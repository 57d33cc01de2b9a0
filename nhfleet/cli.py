"""The ``nhfleet`` command line.

Sub-commands::

    nhfleet reference CONFIG --out DIR [--model z|plant] [--allow-unproven]
    nhfleet report DIR
    nhfleet check CONFIG
    nhfleet paper --out DIR [--model z|plant]
    nhfleet compare DIR1 DIR2 ... [--labels A B ...] --out DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from nhfleet.reference import ReferenceResult
    from nhfleet.scenario import Scenario

__all__ = ["main", "build_parser", "register", "lazy", "run_reference"]

#: Extra sub-commands registered by other modules: name -> (add_arguments, run).
_EXTRA: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None],
                        Callable[[argparse.Namespace], int]]] = {}


def register(
    name: str,
    help_text: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
) -> None:
    """Register a sub-command (used by the runtime modules)."""
    _EXTRA[name] = (help_text, add_arguments, run)


def run_reference(
    config: str | Path,
    out: str | Path,
    *,
    model: str = "z",
    rtol: float = 1e-11,
    atol: float = 1e-12,
    allow_unproven: bool = False,
) -> tuple[Scenario, ReferenceResult, dict[str, Any]]:
    """Solve a scenario with the reference solver and write its run directory.

    Parameters
    ----------
    config : str or Path
        Scenario TOML file.
    out : str or Path
        Run directory to write (``trajectory.npz``, ``summary.json``).
    model : {"z", "plant"}
        Integrate the transformed system (4) or the real plants (2).
    rtol, atol : float
        Tolerances of the adaptive solver.
    allow_unproven : bool
        Run even if the graph or gains break the law's theorem.

    Returns
    -------
    tuple
        The scenario, the solver's result and the written summary.
    """
    from nhfleet.reference import solve_reference
    from nhfleet.runfiles import write_run
    from nhfleet.scenario import load_scenario, warn_unproven

    scenario = load_scenario(config, allow_unproven=allow_unproven)
    warn_unproven(scenario)
    res = solve_reference(scenario, model=model, rtol=rtol, atol=atol)
    summary = write_run(
        out, scenario, res.t, res.z, res.q, res.nu, res.u,
        extra_summary={"producer": {"kind": "reference", "model": res.model, "nfev": res.nfev,
                                    "rtol": rtol, "atol": atol}},
    )
    return scenario, res, summary


def _cmd_reference(args: argparse.Namespace) -> int:
    scenario, res, summary = run_reference(
        args.config, args.out, model=args.model, rtol=args.rtol, atol=args.atol,
        allow_unproven=args.allow_unproven)
    print(f"wrote {args.out}/trajectory.npz and summary.json "
          f"({res.t.size} samples, {scenario.n} robots, model {res.model})")
    print("final spread: " + ", ".join(f"{k} {v:.2e}" for k, v in summary["final_spread"].items()))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from nhfleet.report import write_report

    path = write_report(args.run_dir)
    print(f"wrote {path}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from nhfleet.runtime_config import load_runtime
    from nhfleet.scenario import load_scenario

    scenario = load_scenario(args.config, allow_unproven=args.allow_unproven)
    rc = load_runtime(scenario)  # [runtime] and [network] too, as `nhfleet run` would
    law = scenario.law
    print(json.dumps({
        "scenario": scenario.name,
        "robots": scenario.n,
        "law": law.equation,
        "theorem": law.theorem,
        "assumption_violations": law.violations(),
        "predicted_consensus": None if (c := law.predicted_consensus(scenario.z0)) is None
        else c.tolist(),
        "runtime": rc.to_json(),
    }, indent=2))
    return 0


def lazy(module: str, attr: str) -> Callable[..., Any]:
    """A function that imports ``module`` only when called, then calls its ``attr``."""

    def call(*args: Any) -> Any:
        import importlib

        return getattr(importlib.import_module(module), attr)(*args)

    return call


def _chosen_command(argv: Sequence[str] | None) -> str | None:
    args = sys.argv[1:] if argv is None else list(argv)
    return next((a for a in args if not a.startswith("-")), None)


for _name, _module, _run, _add, _help in (
    ("bench", "nhfleet.bench", "main", "add_arguments",
     "time and compare the reference solver's models"),
    ("paper", "nhfleet.report", "paper_main", "add_paper_arguments",
     "reproduce the paper's Figs. 3-7 and 9-13"),
    ("compare", "nhfleet.report", "compare_main", "add_compare_arguments",
     "overlay the z profiles of several runs"),
    ("compose", "nhfleet.compose", "run", "add_arguments",
     "write a docker-compose file: one container per fleet process"),
):
    register(_name, _help, lazy(_module, _add), lazy(_module, _run))


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``nhfleet`` (``argv`` selects which sub-command to build)."""
    parser = argparse.ArgumentParser(
        prog="nhfleet",
        description="Distributed cooperative control of type (1,2) nonholonomic robots.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("reference", help="centralized reference solution of a scenario")
    p.add_argument("config", help="scenario TOML file")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--model", choices=("z", "plant"), default="z",
                   help="integrate the transformed system (4) or the real plants (2)")
    p.add_argument("--rtol", type=float, default=1e-11, help="relative tolerance")
    p.add_argument("--atol", type=float, default=1e-12, help="absolute tolerance")
    p.add_argument("--allow-unproven", action="store_true",
                   help="run even if the graph or gains break the law's theorem")
    p.set_defaults(func=_cmd_reference)

    p = sub.add_parser("report", help="figures and report.md of a run directory")
    p.add_argument("run_dir", help="directory with trajectory.npz and summary.json")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("check", help="validate a scenario and print its theorem check")
    p.add_argument("config")
    p.add_argument("--allow-unproven", action="store_true")
    p.set_defaults(func=_cmd_check)

    _load_runtime_commands()
    chosen = _chosen_command(argv)
    for name, (help_text, add_arguments, run) in _EXTRA.items():
        p = sub.add_parser(name, help=help_text)
        # Only the chosen command's module is imported (figures pull in matplotlib, the
        # runtime pulls in zenoh): `nhfleet --help` and every other command stay fast.
        if name == chosen:
            add_arguments(p)
        p.set_defaults(func=run)
    return parser


def _load_runtime_commands() -> None:
    """Import the runtime's CLI module, which registers its sub-commands, if it is present."""
    try:
        import nhfleet.runtime_cli  # noqa: F401
    except ModuleNotFoundError as exc:
        if exc.name != "nhfleet.runtime_cli":
            raise


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nhfleet`` console script."""
    from agents.chained import SingularStateError
    from nhfleet.scenario import ConfigError

    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"nhfleet: config error: {exc}", file=sys.stderr)
        return 2
    except SingularStateError as exc:
        print(f"nhfleet: singular state: {exc}", file=sys.stderr)
        return 3
    except FileNotFoundError as exc:
        what = f"{exc.filename}: no such file" if exc.filename else str(exc)
        print(f"nhfleet: {what}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    # Run the importable module, not this __main__ copy: sub-commands register there.
    from nhfleet.cli import main as _main

    sys.exit(_main())
