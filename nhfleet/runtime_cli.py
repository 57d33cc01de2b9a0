"""Sub-commands of the networked fleet, registered with :mod:`nhfleet.cli`.

::

    nhfleet run CONFIG --out DIR [--clock lockstep|realtime] [--time-scale S]
                [--hold zoh|foh] [--period SECONDS] [--duration SECONDS] [--prefix P]
                [--connect ENDPOINT] [--listen ENDPOINT] [--no-router]
    nhfleet router [--listen ENDPOINT] [--connect ENDPOINT]
    nhfleet agent CONFIG --robot I [shared options]
    nhfleet emulator CONFIG [shared options]
    nhfleet recorder CONFIG --out DIR [shared options]

Each of ``router``, ``agent``, ``emulator``, ``recorder`` is also ``python -m net.router``,
``python -m agents.process``, ``python -m net.emulator``, ``python -m nhfleet.recorder``.
Processes started by hand must agree on the shared options (config, clock, hold, period,
duration, prefix).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from nhfleet.cli import register

__all__: list[str] = []


def _lazy(module: str, attr: str) -> Callable[..., object]:
    def call(*args: object) -> object:
        import importlib

        return getattr(importlib.import_module(module), attr)(*args)

    return call


def _adder(module: str) -> Callable[[argparse.ArgumentParser], None]:
    return _lazy(module, "add_arguments")  # type: ignore[return-value]


def _runner(module: str) -> Callable[[argparse.Namespace], int]:
    return _lazy(module, "run")  # type: ignore[return-value]


for _name, _module, _help in (
    ("run", "nhfleet.launcher", "run a networked fleet: router, emulator, recorder, N agents"),
    ("router", "net.router", "the fleet's Zenoh router"),
    ("agent", "agents.process", "one robot agent"),
    ("emulator", "net.emulator", "the network emulator and lockstep clock"),
    ("recorder", "nhfleet.recorder", "record a networked run into a run directory"),
):
    register(_name, _help, _adder(_module), _runner(_module))
