"""Ctrl-C while a command is still importing its modules: no traceback.

Python's own SIGINT handler raises KeyboardInterrupt wherever the main thread is, the
middle of an import included; an import cut short leaves a half-made module, and numpy's
C extensions turn the interrupt into an ``ImportError`` with a page of advice. A command's
first quarter second is mostly imports (numpy, scipy, matplotlib, Zenoh), so a Ctrl-C then
printed a traceback. :func:`quiet_imports` installs a handler that raises KeyboardInterrupt
just as Python's does, except inside an import: then the signal is sent again a moment
later, once that import is over, and the command ends as on any Ctrl-C (exit 130).
"""

from __future__ import annotations

# only what Python has loaded already (os, types) or loads in a millisecond (signal, and
# the built-in _thread and time): until the handler is installed, a Ctrl-C is Python's own
# (threading and typing took ~10 ms here, and a Ctrl-C 50 ms after the start fell in them)
import _thread
import os
import signal
import time
from types import FrameType

__all__ = ["quiet_imports", "finish", "RETRY_S"]

#: How soon a Ctrl-C that came in the middle of an import is delivered again, s.
RETRY_S = 0.02

#: ``pending``: a Ctrl-C came in an import and is not delivered yet; ``finished``: the
#: command returned (a late delivery would only cut the interpreter's exit short).
_state = {"pending": False, "finished": False}


def _importing(frame: FrameType | None) -> bool:
    """Whether ``frame`` runs inside an import (module code run by importlib)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _deliver() -> None:
    time.sleep(RETRY_S)
    if not _state["finished"]:
        os.kill(os.getpid(), signal.SIGINT)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    if _importing(frame):
        # nothing imported here: the import this signal fell in may be one that another
        # import needs (threading's needs _weakrefset, and a Ctrl-C inside _weakrefset's
        # made threading's fail and the interrupt come as a traceback). A bare _thread
        # thread is never waited for at exit.
        try:
            _thread.start_new_thread(_deliver, ())
        except RuntimeError:  # no thread to be had: Python's own behaviour
            raise KeyboardInterrupt from None
        _state["pending"] = True
        return
    _state["pending"] = False
    raise KeyboardInterrupt


def finish() -> bool:
    """The command returned: no Ctrl-C is delivered any more. True if one came in an import
    and was not delivered yet (the command was interrupted all the same)."""
    _state["finished"] = True
    return bool(_state["pending"])


def quiet_imports() -> None:
    """Install the handler (main thread only; elsewhere signals are not ours to set)."""
    _state.update(pending=False, finished=False)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        try:
            signal.signal(signal.SIGINT, _interrupt)
        except ValueError:  # not the main thread
            pass
