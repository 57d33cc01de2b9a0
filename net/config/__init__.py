"""The configuration every fleet process reads: a scenario file and its runtime tables.

``scenario`` validates the fleet (robots, graph, law, delays, initial state, formation);
``runtime`` the ``[runtime]`` and ``[network]`` tables of a networked run and the options
every process shares; ``security`` a secured fleet's identities and security directory;
``fields`` is the one field reader they use. Importing it imports numpy and the math,
never Zenoh.
"""

from nhfleet.agents.errors import ConfigError
from nhfleet.net.config.runtime import NetworkConfig, RuntimeConfig, load_runtime, resolve_run
from nhfleet.net.config.scenario import Scenario, load_scenario, parse_scenario

__all__ = ["ConfigError", "Scenario", "load_scenario", "parse_scenario", "NetworkConfig",
           "RuntimeConfig", "load_runtime", "resolve_run"]
