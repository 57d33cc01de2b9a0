"""Former home of the runtime configuration (old imports work): :mod:`net.config.runtime`."""

from net.config.runtime import (
    NetworkConfig,
    RuntimeConfig,
    load_runtime,
    resolve_run,
)

__all__ = ["NetworkConfig", "RuntimeConfig", "load_runtime", "resolve_run"]
