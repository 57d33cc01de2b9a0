"""The launcher: ``nhfleet run CONFIG --out DIR [--clock lockstep|realtime] [--time-scale S]
[--hold zoh|foh] [--period SECONDS]``.

Starts the fleet as separate OS processes, each a fresh interpreter (``subprocess``; a
Zenoh session opened before a ``fork`` would hang the child): the Zenoh router (unless
``--no-router``: then every process connects to ``--connect``), the network emulator, the
recorder and one agent per robot. While the run goes on it prints the simulated time, the
consensus spread, the message counts and the drops. At the end, on Ctrl-C, SIGTERM or
SIGHUP, or when a process fails, it stops them all in order (agents, emulator, recorder,
router), so the recording is flushed and no process is left behind; ``DIR`` then holds the
run (``trajectory.npz``, ``summary.json``) and ``DIR/logs/*.log``. After a signal it exits
with ``128 + signal number`` (130 for Ctrl-C, 143 for SIGTERM), once the recording is
written. A realtime run whose robots published more than one period late is reported
with a warning (the fleet did not keep up with ``--time-scale``).

Four modules, one job each (layer: tools and CLI):

* :mod:`nhfleet.launcher.plan`: planning a run, which processes and their command lines
  (:func:`~nhfleet.launcher.plan.plan_run`, a frozen :class:`~nhfleet.launcher.plan.RunPlan`;
  no I/O), for a whole fleet or a part of one (``--only`` / ``--robots``);
* :mod:`nhfleet.launcher.supervise`: carrying it out: start, watch, restart
  (``--restart``), stop in order (:class:`~nhfleet.launcher.supervise.Fleet`);
* :mod:`nhfleet.launcher.progress`: what it says: progress lines, the final report;
* :mod:`nhfleet.launcher.command`: ``nhfleet run`` itself, its options and the three above
  put together.
"""

from nhfleet.launcher.command import add_arguments, main, run, run_split
from nhfleet.launcher.plan import (
    SPLIT_ROLES,
    ProcessSpec,
    RunPlan,
    client_endpoint,
    parse_only,
    plan_run,
)
from nhfleet.launcher.progress import Progress, final_lines, late_warning, report_run
from nhfleet.launcher.supervise import MAX_RESTARTS, STOP_SIGNALS, Child, Fleet

# the names these had in the one-module launcher (nhfleet.compose and tests use them)
_Progress = Progress
_final_lines = final_lines
_late_warning = late_warning

__all__ = ["Child", "Fleet", "add_arguments", "run", "main", "client_endpoint",
           "run_split", "parse_only", "SPLIT_ROLES", "MAX_RESTARTS", "STOP_SIGNALS",
           "ProcessSpec", "RunPlan", "plan_run", "Progress", "final_lines", "late_warning",
           "report_run"]
