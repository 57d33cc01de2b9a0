"""``nhfleet check CONFIG``: validate a scenario and print its theorem check as JSON.

It reads what ``nhfleet run`` reads, through the same readers: the scenario, ``[runtime]``
and ``[network]``, then :func:`nhfleet.net.config.preflight.check_run` (``[faults]``,
``[[bridge]]``, the files they name, the duration against the period, the sizes) and the
Zenoh configuration file as Zenoh parses it. What ``check`` accepts, ``run`` does not
refuse for its configuration.
"""

from __future__ import annotations

import argparse
import json

from nhfleet.net.config.preflight import check_run
from nhfleet.net.config.runtime import load_runtime, secure_runtime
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
    # a security directory written for this fleet (its prefix and robots), as run requires
    rc = secure_runtime(rc, scenario, None, source=scenario.source)
    plan = check_run(scenario, rc)
    if rc.zenoh_config is not None:
        from nhfleet.net.session import check_config_file  # imports Zenoh: only if needed

        check_config_file(rc.zenoh_config, scenario.source)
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
        "faults": plan.faults.to_json(),
        "bridges": [b.to_json() for b in plan.bridges],
        "control_periods": plan.periods,
    }, indent=2))
    return 0
