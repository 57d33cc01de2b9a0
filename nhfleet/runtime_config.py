"""Former home of the runtime configuration (old imports work).

See :mod:`nhfleet.net.config.runtime`.
"""

from nhfleet.net.config.runtime import (
    NetworkConfig,
    RuntimeConfig,
    load_runtime,
    resolve_run,
)

__all__ = ["NetworkConfig", "RuntimeConfig", "load_runtime", "resolve_run"]
