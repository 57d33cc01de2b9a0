"""The run directory ``--out``: checked before any process of the fleet starts.

* A directory that holds a run already (``summary.json``, ``trajectory.npz``, the journal
  ``recording.sqlite``) is refused: a new run would overwrite its recording and leave its
  figures, animation or MCAP beside the new one. ``--force`` clears it first (everything in
  it: it is a run directory).
* A directory that cannot be created or written in (a read-only file system, no
  permission) is refused, by writing a probe file, not by guessing from mode bits.
* A file system without room for the recording (the journal and the files written at the
  end, estimated from the number of robot periods) is refused, naming what is free and what
  is needed; a disk that fills up during the run anyway is the recorder's to survive (its
  journal keeps what was committed; ``nhfleet recover`` rebuilds the files from it).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from nhfleet.agents.errors import ConfigError
from nhfleet.runfiles import RECORDING_DB

__all__ = ["RUN_FILES", "BYTES_PER_ROBOT_PERIOD", "recording_bytes", "prepare_out"]

#: The files that make a directory a run directory (what ``nhfleet run`` would overwrite).
RUN_FILES = ("summary.json", "trajectory.npz", RECORDING_DB, RECORDING_DB + "-wal",
             RECORDING_DB + "-shm")
#: Disk bytes per robot and control period: the journal's row with its index and WAL copy
#: (~430 B) and ``trajectory.npz`` (~145 B), measured on a lockstep Case 1 run, rounded up.
BYTES_PER_ROBOT_PERIOD = 600
#: Disk bytes of a run whatever its length: ``summary.json``, logs, the journal's pages.
_FIXED_BYTES = 1 << 20


def recording_bytes(robots: int, periods: int) -> int:
    """About how many bytes the run directory of ``robots`` x ``periods`` takes."""
    return _FIXED_BYTES + BYTES_PER_ROBOT_PERIOD * robots * periods


def _mib(n: float) -> str:
    return f"{n / 2**20:.1f} MiB"


def _clear(out: Path) -> None:
    for entry in out.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def prepare_out(out: Path, *, force: bool, need_bytes: int, records: bool = True) -> None:
    """Make ``out`` ready for a run, or refuse it in one line (a ConfigError naming --out).

    Parameters
    ----------
    out : Path
        The run directory.
    force : bool
        ``--force``: clear a directory that holds a run instead of refusing it.
    need_bytes : int
        What the recording will take (:func:`recording_bytes`).
    records : bool
        Whether the recorder writes here (a part of a split fleet without it writes logs).
    """
    held = [name for name in RUN_FILES if (out / name).exists()] \
        if records and out.is_dir() else []
    if held and not force:
        raise ConfigError(f"--out {out}: holds a run already ({', '.join(held)}); give a new "
                          "directory, or add --force to clear it first")
    try:
        if held:
            _clear(out)
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".nhfleet-probe-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there ({exc.strerror or exc}); give a "
                          "directory on a writable file system") from None
    if records:
        free = shutil.disk_usage(out).free
        if free < need_bytes:
            raise ConfigError(f"--out {out}: {_mib(free)} free on its file system, the "
                              f"recording needs about {_mib(need_bytes)}; free some space, "
                              "or give a directory on a larger file system")
