"""The paper's scenarios (``*.toml``), shipped as package data of ``nhfleet.configs``.

A scenario path that names no file on disk (``configs/paper-case1-eq22.toml`` from any
folder, or just ``paper-case1-eq22.toml``) is looked up here by
:func:`nhfleet.net.config.scenario.resolve_scenario_path`.
"""
