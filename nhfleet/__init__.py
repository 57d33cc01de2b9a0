"""Orchestration for nhfleet: scenarios, the reference solver, the launcher, reports and the CLI."""

__version__ = "0.1.0"
