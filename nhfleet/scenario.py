"""Former home of the scenario loader (old imports keep working).

See :mod:`nhfleet.net.config.scenario`.
"""

from nhfleet.net.config.scenario import (
    KNOWN_TABLES,
    ConfigError,
    Scenario,
    load_scenario,
    parse_scenario,
    warn_unproven,
)

__all__ = ["KNOWN_TABLES", "ConfigError", "Scenario", "load_scenario", "parse_scenario",
           "warn_unproven"]
