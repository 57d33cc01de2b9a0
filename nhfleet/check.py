"""``nhfleet check CONFIG``: validate a scenario and print its theorem check as JSON."""

from __future__ import annotations

import argparse
import json

from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import load_scenario

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet check``."""
    p.add_argument("config", help="scenario TOML file")
    p.add_argument("--allow-unproven", action="store_true",
                   help="accept a law whose theorem's assumptions fail (and list them)")


def run(args: argparse.Namespace) -> int:
    """Validate everything ``nhfleet run`` would read; print the assumptions and predictions."""
    scenario = load_scenario(args.config, allow_unproven=args.allow_unproven)
    rc = load_runtime(scenario)  # [runtime] and [network] too, as `nhfleet run` would
    law = scenario.law
    predicted = law.predicted_consensus(scenario.z0)
    print(json.dumps({
        "scenario": scenario.name,
        "robots": scenario.n,
        "law": law.equation,
        "theorem": law.theorem,
        "assumption_violations": scenario.violations(),
        "predicted_consensus": None if predicted is None else predicted.tolist(),
        "runtime": rc.to_json(),
    }, indent=2))
    return 0
