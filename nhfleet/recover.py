"""``nhfleet recover DIR``: rebuild ``trajectory.npz`` and ``summary.json`` of a crashed run.

The recorder commits what it files to ``DIR/recording.sqlite`` as it goes (at least every
:data:`nhfleet.recorder.FLUSH_INTERVAL_S` s); if it or the launcher dies before the end
(``kill -9``, out of memory, a power cut), the run directory has no ``trajectory.npz`` or
``summary.json``, but the database holds every sample up to the last commit.
:meth:`nhfleet.recorder.Recording.from_sqlite` files them again and
:meth:`~nhfleet.recorder.Recording.write` writes the run directory with the recorder's own
code, so the files have the schema and the figures of a normal run:

* ``recording.complete`` is false and ``recording.reason`` says the run was recovered and
  up to when; the samples never committed are gaps, listed per robot as usual;
* ``recording.recovered`` is true (``recording.recovered_from`` names the database);
* a recording whose recorder did finish (it wrote its files, then they were lost) keeps the
  recorder's own verdict, with "recovered" added to its reason;
* the MAVLink bridges' last statuses and measured paths are journaled too: the summary's
  ``bridges`` section and the ``bridge_pose_<i>`` arrays come back with the rest.

A missing or unreadable database is one line on stderr naming the file, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from nhfleet.net.config import flags
from nhfleet.recorder import DB_NAME, Recording

__all__ = ["add_arguments", "run", "recover"]


def recover(run_dir: str | Path, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Rebuild the run directory ``run_dir`` from its ``recording.sqlite``.

    Parameters
    ----------
    run_dir : str or Path
        The run directory holding ``recording.sqlite``.
    out_dir : str or Path, optional
        Where to write ``trajectory.npz`` and ``summary.json`` (default ``run_dir``).

    Returns
    -------
    dict
        The summary written.

    Raises
    ------
    ValueError
        If the database is missing or unreadable; the message names it.
    """
    db = Path(run_dir) / DB_NAME
    rec = Recording.from_sqlite(db)
    if rec.ended is None:
        complete = False
        when = ("no commit time" if rec.flushed_wall is None else "last commit " +
                time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(rec.flushed_wall)))
        reason = (f"recovered from {DB_NAME}: the recorder ended without writing its files; "
                  f"every sample up to its last commit ({when})")
    else:
        complete = rec.ended.get("complete") is True
        reason = f"{rec.ended.get('reason')} (recovered from {DB_NAME})"
    return rec.write(Path(run_dir) if out_dir is None else Path(out_dir), complete, reason)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet recover``."""
    parser.add_argument("dir", metavar="DIR", help=f"run directory holding {DB_NAME}")
    parser.add_argument("--out", default=None, metavar="DIR", type=flags.out_dir,
                        help="write trajectory.npz and summary.json there (default: DIR)")


def run(args: argparse.Namespace) -> int:
    """Recover one run directory; 0 once written, 2 if the database is unusable."""
    out = Path(args.out or args.dir)
    try:
        summary = recover(args.dir, out)
    except ValueError as exc:
        print(f"nhfleet recover: {exc}", file=sys.stderr, flush=True)
        return 2
    except OSError as exc:
        print(f"nhfleet recover: cannot write {out}: {exc}", file=sys.stderr, flush=True)
        return 1
    rec = summary["recording"]
    print(f"nhfleet recover: wrote {out}/trajectory.npz and summary.json: "
          f"{rec['samples_received']} of {rec['samples_expected']} samples "
          f"({rec['reason']})", flush=True)
    return 0
