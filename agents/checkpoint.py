"""A lockstep agent's checkpoint file: the newest of two slots, one ``pwrite`` per round.

Under ``[faults] on_robot_lost = "wait"`` an agent saves its whole state at every round
(:meth:`nhfleet.agents.process.Agent._put_states`); a write-and-rename per round cost
~1.4 ms of system time here (four system calls and a directory update), a ``pwrite`` into
a file kept open ~6 us. A process killed in the middle of a ``pwrite`` can leave that slot
torn, so records alternate between two slots and each carries a counter and a CRC-32: the
newest whole one is the checkpoint. It must survive the process, not the machine: nothing
is synced to disk.

Record: ``MAGIC`` (4 bytes), counter (8), length (8), CRC-32 of the payload (4), payload;
slot ``s`` starts at ``s * SLOT_BYTES`` (the file is sparse).
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

from nhfleet.agents.errors import ConfigError

__all__ = ["SLOT_BYTES", "CheckpointFile", "read_checkpoint"]

MAGIC = b"NHCK"
_HEAD = struct.Struct("<4sQQI")
#: The room of one slot, header included (a sparse file: only what is written takes disk).
SLOT_BYTES = 64 << 20


class CheckpointFile:
    """The checkpoint file of one agent, open for its life; :meth:`save` one record."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        _, self.counter = _newest(self.path)  # a restarted agent goes on counting
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)

    def save(self, payload: bytes) -> None:
        """Write ``payload`` as the newest record (the older slot is overwritten).

        Raises
        ------
        ConfigError
            The payload does not fit in a slot.
        """
        if len(payload) + _HEAD.size > SLOT_BYTES:
            raise ConfigError(f"{self.path}: a checkpoint of {len(payload)} bytes does not fit "
                              f"in a slot of {SLOT_BYTES} bytes")
        self.counter += 1
        head = _HEAD.pack(MAGIC, self.counter, len(payload), zlib.crc32(payload))
        os.pwrite(self.fd, head + payload, (self.counter % 2) * SLOT_BYTES)

    def close(self) -> None:
        os.close(self.fd)


def _slot(fh, s: int) -> tuple[bytes, int] | None:
    fh.seek(s * SLOT_BYTES)
    head = fh.read(_HEAD.size)
    if len(head) < _HEAD.size:
        return None
    magic, counter, length, crc = _HEAD.unpack(head)
    if magic != MAGIC or length > SLOT_BYTES - _HEAD.size:
        return None
    payload = fh.read(length)
    if len(payload) != length or zlib.crc32(payload) != crc:
        return None  # torn by a kill in the middle of its write
    return payload, counter


def _newest(path: Path) -> tuple[bytes | None, int]:
    try:
        with open(path, "rb") as fh:
            found = [r for r in (_slot(fh, 0), _slot(fh, 1)) if r is not None]
    except FileNotFoundError:
        return None, 0
    if not found:
        return None, 0
    payload, counter = max(found, key=lambda r: r[1])
    return payload, counter


def read_checkpoint(path: Path | str) -> bytes | None:
    """The newest whole record of the file, or None (no file, or no whole record)."""
    return _newest(Path(path))[0]
