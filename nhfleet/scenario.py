"""Former home of the scenario loader (old imports keep working): :mod:`net.config.scenario`."""

from net.config.scenario import (
    KNOWN_TABLES,
    ConfigError,
    Scenario,
    load_scenario,
    parse_scenario,
    warn_unproven,
)

__all__ = ["KNOWN_TABLES", "ConfigError", "Scenario", "load_scenario", "parse_scenario",
           "warn_unproven"]
