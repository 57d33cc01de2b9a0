"""Command-line flags checked as they are parsed: types with ranges, and one-line errors.

Every numeric flag of every command has one of these types, so ``--fps 0``, ``--speed nan``,
``--loss 2`` or ``--listen tcp/127.0.0.1:99999`` stop the command before it does anything,
with one line naming the flag and what it takes (:class:`OneLineParser`), exit status 2;
never a traceback, and never after a fleet or a benchmark ran.

Paths: :func:`out_file` and :func:`out_dir` refuse an output where it cannot be written
(a directory given for a file, a file for a directory, a wrong suffix, a read-only
place) before the work that would write it.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from nhfleet.net.config.fields import endpoint_problem

__all__ = ["OneLineParser", "real", "positive", "nonneg", "fraction", "integer", "port",
           "endpoint", "int_list", "out_file", "out_dir", "writable_place"]


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``prog: what is wrong (see --help)``.

    argparse prints the usage, then the error; a bad flag of a long command line is easier
    to read as one line, and scripts can match it.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _named(fn: Callable[[str], Any], name: str) -> Callable[[str], Any]:
    fn.__name__ = name  # argparse names the type in some messages
    return fn


def real(lo: float | None = None, hi: float | None = None) -> Callable[[str], float]:
    """A finite float in ``[lo, hi]`` (either bound optional)."""
    def parse(text: str) -> float:
        v = _number(text)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            shown = (f"in [{lo}, {hi}]" if lo is not None and hi is not None
                     else f">= {lo}" if lo is not None else f"<= {hi}")
            raise argparse.ArgumentTypeError(f"must be {shown}, got {text!r}")
        return v
    return _named(parse, "real")


def positive(text: str) -> float:
    """A finite float > 0."""
    v = _number(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def nonneg(text: str) -> float:
    """A finite float >= 0."""
    v = _number(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


#: A probability: a finite float in [0, 1].
fraction = real(0.0, 1.0)


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer in ``lo..hi`` (either bound optional)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            shown = f"{'' if lo is None else lo}..{'' if hi is None else hi}"
            raise argparse.ArgumentTypeError(f"must be an integer in {shown}, got {text!r}")
        return v
    return _named(parse, "integer")


#: A TCP/UDP port, 1..65535.
port = integer(1, 65535)


def endpoint(text: str) -> str:
    """A Zenoh endpoint such as ``tcp/127.0.0.1:7447`` (see ``endpoint_problem``)."""
    problem = endpoint_problem(text)
    if problem is not None:
        raise argparse.ArgumentTypeError(problem)
    return text


def int_list(lo: int = 1) -> Callable[[str], list[int]]:
    """Comma-separated integers >= ``lo``, e.g. ``4,16,100``."""
    def parse(text: str) -> list[int]:
        try:
            values = [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be comma-separated integers like 4,16,100, got {text!r}") from None
        if not values or min(values) < lo:
            raise argparse.ArgumentTypeError(
                f"must be comma-separated integers >= {lo}, got {text!r}")
        return values
    return _named(parse, "int_list")


def writable_place(path: Path) -> str | None:
    """Why nothing can be created at ``path`` (None: it can): its nearest existing parent
    must be a directory this process may write in."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        try:
            ro = bool(os.statvfs(parent).f_flag & os.ST_RDONLY)
        except OSError:  # pragma: no cover
            ro = False
        return f"{parent} is {'on a read-only file system' if ro else 'not writable'}"
    return None


def out_file(*suffixes: str) -> Callable[[str], str]:
    """A file to write: not a directory, in a writable place, ending in one of ``suffixes``
    (any name if none given)."""
    def parse(text: str) -> str:
        p = Path(text)
        if p.is_dir() or text.endswith(os.sep):
            raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file name"
                                             + (f" ending in {'/'.join(suffixes)}"
                                                if suffixes else ""))
        if suffixes and p.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(
                f"{text!r}: write a {' or '.join(suffixes)} file, got {p.suffix or 'no suffix'}")
        problem = writable_place(p) if not p.exists() else (
            None if os.access(p, os.W_OK) else f"{p} is not writable")
        if problem:
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: {problem}")
        return text
    return _named(parse, "out_file")


def out_dir(text: str) -> str:
    """A directory to write into: an existing directory, or a place to create one."""
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file, not a directory; give a "
                                         "directory to write into")
    if p.is_dir():
        problem = None if os.access(p, os.W_OK | os.X_OK) else writable_place(p / "x")
    else:
        problem = writable_place(p)
    if problem:
        raise argparse.ArgumentTypeError(f"cannot write into {text!r}: {problem}")
    return text
