"""Validation of the [runtime] and [network] tables (nhfleet.net.config.runtime)."""

from __future__ import annotations

import math

import pytest
from nhfleet.net.config.runtime import (
    RuntimeConfig,
    load_runtime,
    min_link_delay,
    with_duration,
)
from nhfleet.net.config.scenario import ConfigError, load_scenario
from runtime_helpers import write_config


def _load(tmp_path, base="paper-case1-eq22", **tables):
    return load_runtime(load_scenario(write_config(tmp_path, base, **tables)))


def test_defaults(tmp_path):
    rc = _load(tmp_path)
    assert (rc.clock, rc.hold, rc.period_s, rc.time_scale) == ("lockstep", "foh", 0.02, 1.0)
    assert rc.prefix == "nhfleet/paper-case1-eq22"
    assert rc.connect == ("tcp/127.0.0.1:7447",)
    assert rc.network.loss_probability == 0.0 and rc.network.outages == ()


def test_full_tables_are_read(tmp_path):
    rc = _load(tmp_path, runtime={"clock": "realtime", "time_scale": 2.0, "hold": "zoh",
                                  "period_s": 0.01, "prefix": "lab/fleet-a",
                                  "connect": ["tcp/10.0.0.1:7447"]},
               network={"loss_probability": 0.1, "jitter_s": 0.001,
                        "gilbert_elliott": {"p_good_to_bad": 0.05, "p_bad_to_good": 0.5},
                        "outages": [{"sender": 1, "receiver": 2, "start_s": 1.0,
                                     "end_s": 2.0}]})
    assert rc.clock == "realtime" and rc.hold == "zoh" and rc.prefix == "lab/fleet-a"
    assert rc.network.gilbert_elliott.p_good_to_bad == 0.05
    assert rc.network.gilbert_elliott.loss_bad == 1.0
    (o,) = rc.network.outages
    assert (o.sender, o.receiver, o.start_s, o.end_s) == (1, 2, 1.0, 2.0)


@pytest.mark.parametrize("tables, field", [
    ({"network": {"loss_probability": 1.5}}, "[network] loss_probability"),
    ({"network": {"loss_probability": "high"}}, "[network] loss_probability"),
    ({"network": {"jitter_s": -0.1}}, "[network] jitter_s"),
    ({"network": {"gilbert_elliott": {"p_good_to_bad": 2.0}}},
     "[network.gilbert_elliott] p_good_to_bad"),
    ({"network": {"gilbert_elliott": {"p_gb": 0.1}}}, "[network.gilbert_elliott] p_gb"),
    ({"network": {"outages": [{"sender": 2, "receiver": 1, "start_s": 0.0, "end_s": 1.0}]}},
     "[[network.outages]] #1 sender"),  # A1 has no link 2 -> 1 (a_12 = 0)
    ({"network": {"outages": [{"sender": 1, "receiver": 9, "start_s": 0.0, "end_s": 1.0}]}},
     "[[network.outages]] #1 receiver"),
    ({"network": {"outages": [{"sender": 1, "receiver": 2, "start_s": 3.0, "end_s": 1.0}]}},
     "[[network.outages]] #1 end_s"),
    ({"runtime": {"clock": "fast"}}, "[runtime] clock"),
    ({"runtime": {"hold": "spline"}}, "[runtime] hold"),
    ({"runtime": {"period_s": 0.0}}, "[runtime] period_s"),
    ({"runtime": {"prefix": "a/*"}}, "[runtime] prefix"),
    ({"runtime": {"connect": "7447"}}, "[runtime] connect"),
])
def test_bad_fields_are_named(tmp_path, tables, field):
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, **tables)
    assert field in str(err.value)


@pytest.mark.parametrize("table, key", [("runtime", "clok"), ("network", "loss")])
def test_unknown_keys_are_refused_on_load(tmp_path, table, key):
    with pytest.raises(ConfigError) as err:
        load_scenario(write_config(tmp_path, "paper-case1-eq22", **{table: {key: 1}}))
    assert f"[{table}] {key}" in str(err.value)


def test_cli_overrides_are_validated():
    rc = RuntimeConfig(prefix="p")
    assert rc.with_overrides(hold="zoh", period_s=None).hold == "zoh"
    with pytest.raises(ConfigError, match="time_scale"):
        rc.with_overrides(time_scale=-1.0)


def test_duration_must_be_whole_periods(tmp_path):
    sc = load_scenario(write_config(tmp_path, "paper-case1-eq22"))
    rc = load_runtime(sc)
    assert rc.steps(sc.duration) == 1500
    with pytest.raises(ConfigError, match="period_s"):
        rc.with_overrides(period_s=0.07).steps(sc.duration)
    assert with_duration(sc, 2.0).duration == 2.0
    assert with_duration(sc, 2.0).raw["scenario"]["duration_s"] == 2.0


def test_lookahead_is_the_smallest_delay_minus_jitter(tmp_path):
    sc = load_scenario(write_config(tmp_path, "paper-case2-eq31-tau0.5"))
    assert min_link_delay(sc, load_runtime(sc).network) == 0.5
    sc2 = load_scenario(write_config(tmp_path, "paper-case2-eq31-tau0.5",
                                     network={"jitter_s": 0.1}))
    assert math.isclose(min_link_delay(sc2, load_runtime(sc2).network), 0.4)
    sc3 = load_scenario(write_config(tmp_path, "paper-case1-eq22"))
    assert min_link_delay(sc3, load_runtime(sc3).network) == 0.0
