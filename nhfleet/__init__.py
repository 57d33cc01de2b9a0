"""nhfleet: the one top-level name this distribution installs, and its tools.

The folders ``agents/``, ``net/``, ``bridge/`` and ``configs/`` of the repository are
installed beneath it (``nhfleet.agents``, ``nhfleet.net``, ``nhfleet.bridge``,
``nhfleet.configs``: setuptools ``package-dir``), so no generic name lands in site-packages.

This folder's own layers (``tests/test_layers.py``; the layers 0-2 are in ``agents/`` and
``net/``):

* 3 processes: ``recorder/`` (the recorder: collector, journal and recovery, process),
  ``runfiles`` (the run directory's schema);
* 4 tools and CLI: ``cli`` and ``commands`` (the one command table), ``launcher/`` (plan,
  supervise, progress: ``nhfleet run``), ``live``, ``reference`` with ``dde_history`` and
  ``blas`` (the centralized reference solver), ``report/``, ``animate``, ``foxglove/``,
  ``bench*``, ``compose``, ``generate``, ``check``, ``recover``, ``secure``, ``soak``.

No module of ``agents/``, ``net/`` or ``bridge/`` imports these.
"""

__version__ = "0.1.0"
