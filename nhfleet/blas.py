"""Hold the BLAS libraries numpy and scipy loaded at one thread (:func:`one_blas_thread`)."""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator
from typing import Any

__all__ = ["one_blas_thread"]

#: (get, set) thread-count functions of the OpenBLAS builds numpy and scipy ship, and of a
#: plain OpenBLAS.
_OPENBLAS_API = (
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Hold every loaded OpenBLAS at one thread, restoring the count on exit.

    The solver's only BLAS calls are DOP853's stage combinations, ``(16 x 5N)``
    matrix-vector products far too small to gain from threads: on the 2-core machine the
    threads cost more than they save (10,000 robots, law (31): 31 s with two BLAS threads,
    11 s with one). Nothing happens where no OpenBLAS is found (``/proc/self/maps``).
    """
    restore: list[tuple[Any, int]] = []
    try:
        with open("/proc/self/maps") as maps:
            paths = {parts[5].strip() for parts in (line.split(maxsplit=5) for line in maps)
                     if len(parts) == 6 and "openblas" in parts[5].lower()}
    except OSError:
        paths = set()
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in _OPENBLAS_API:
            if hasattr(lib, get) and hasattr(lib, put):
                before = int(getattr(lib, get)())
                getattr(lib, put)(1)
                restore.append((getattr(lib, put), before))
                break
    try:
        yield
    finally:
        for put, before in restore:
            put(before)
