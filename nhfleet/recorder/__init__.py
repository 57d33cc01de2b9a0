"""The recorder: ``python -m nhfleet.recorder CONFIG --out DIR``.

It subscribes to every robot's state (``<prefix>/robot/*/state``), the robots' and the
emulator's status and the emulator's statistics, and writes ``DIR/trajectory.npz`` and
``DIR/summary.json`` with the schema of the reference solver (:func:`nhfleet.runfiles.write_run`):
``t`` on the uniform grid of the control period (thinned to the scenario's ``output_dt_s``
when that is a whole number of periods), ``z``, ``q``, ``nu``, ``u`` per robot 1..N.

Three modules, one job each (layer: processes):

* :mod:`nhfleet.recorder.collector`: :class:`Recording`, the samples filed by robot and
  sequence number, the gaps, the lag behind the realtime schedule, the run directory it
  writes (no I/O but that last write);
* :mod:`nhfleet.recorder.journal`: :class:`Journal`, the crash-safe copy of a recording in
  ``DIR/recording.sqlite``, and the recovery from it (:meth:`Recording.from_sqlite`,
  :meth:`Recording.resume_from`);
* :mod:`nhfleet.recorder.process`: the process: its Zenoh subscriptions, the loop that
  files messages until the run is over (:func:`record`), its command line (:func:`main`).

No sample is lost silently: each sample is filed by its sequence number; a missing one is
left as NaN, marked in the extra array ``received`` (T, N) and listed, per robot, as the
ranges of missing sequence numbers in ``summary.json`` (``recording.gaps``). The summary also
holds the emulator's final network statistics (``network``), the robots' last status
(``agents``) and the runtime configuration (``runtime``).

It writes when every robot's last sample and the emulator's final statistics are in, or
on SIGINT/SIGTERM, a ``stop`` message or the launcher's exit. ``recording.complete`` is
true only if every sample of every robot is in (the last one and no gap before it).

In realtime it also measures how far each publication lagged behind the wall-clock
schedule ``t0_wall + (t - period) / time_scale`` (``t0_wall`` from the emulator's ``go``,
heard on the robots' clock keys; sample ``k`` is put on the bundle of period ``k - 1``):
``recording.max_publish_lag_s`` and ``recording.late_periods``
(publications more than one period late: the fleet could not keep up with the clock).

A message the recorder cannot make sense of, whatever it holds, is counted as malformed
and dropped: a status or statistics map with fields of unexpected types is read as if
those fields were missing.

Crash safety: the journal (:mod:`nhfleet.recorder.journal`, which lists the tables)
loses at most the last :data:`FLUSH_INTERVAL_S` of wall time when the recorder or the
launcher dies (``kill -9``); ``nhfleet recover DIR`` rebuilds the run directory from it.
"""

from nhfleet.recorder.collector import Recording, count_of, gap_ranges, publish_lag
from nhfleet.recorder.journal import DB_NAME, DB_SCHEMA, FLUSH_INTERVAL_S, Journal
from nhfleet.recorder.process import (
    PROGRESS_INTERVAL_S,
    STATS_TIMEOUT_S,
    add_arguments,
    main,
    record,
    run,
)

__all__ = ["Recording", "Journal", "DB_NAME", "FLUSH_INTERVAL_S", "gap_ranges", "count_of",
           "publish_lag", "add_arguments", "run", "main", "record", "DB_SCHEMA",
           "PROGRESS_INTERVAL_S", "STATS_TIMEOUT_S"]
