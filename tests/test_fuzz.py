"""Property-based tests: no payload and no scenario value makes a process raise.

* Every decoder of the wire contract returns a message or a :class:`WireError` for any
  bytes and any msgpack map, and whatever it accepts satisfies the schema.
* Every scenario field given any TOML value either loads or raises one
  :class:`ConfigError` whose message names that field, never another exception.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import msgpack
import pytest
from config_helpers import load_toml, with_changes
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nhfleet.agents.errors import ConfigError, WireError
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import KNOWN_TABLES, parse_scenario
from nhfleet.net.wire import MESSAGES, WIRE_VERSION, Message, decode, parse, parse_state

FAST = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.binary(max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)


def _field_values(kind: str) -> st.SearchStrategy[dict[str, Any]]:
    """Maps that look like ``kind`` (its field names, any values, sometimes the right ones)."""
    names = list(MESSAGES[kind].fields_doc()) + ["extra_field"]
    good = st.one_of(st.integers(0, 9), st.floats(-1e3, 1e3),
                     st.lists(st.floats(-1e3, 1e3), min_size=5, max_size=5),
                     st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3), st.booleans())
    return st.dictionaries(st.sampled_from(names), st.one_of(values, good), max_size=len(names))


@FAST
@given(st.binary(max_size=300))
def test_any_bytes_decode_to_a_message_or_an_error(payload: bytes) -> None:
    for fn in (decode, parse):
        out = fn(payload)
        assert isinstance(out, WireError | dict | Message)
    assert isinstance(parse_state(payload, 1, 4), WireError | Message)


@FAST
@given(st.sampled_from(sorted(MESSAGES)), st.data())
def test_any_map_of_a_kind_is_accepted_only_if_it_meets_the_schema(kind: str, data) -> None:
    fields = data.draw(_field_values(kind))
    v = data.draw(st.sampled_from([WIRE_VERSION] * 3 + [1, True, float(WIRE_VERSION), "2"]))
    payload = msgpack.packb({"v": v, "kind": kind, **fields}, use_bin_type=True)
    out = parse(payload)
    if isinstance(out, WireError):
        return
    assert type(v) is int and v == WIRE_VERSION
    for name, (spec, required, _doc) in MESSAGES[kind].fields_doc().items():
        if required:
            assert name in fields
        if name not in fields:
            continue
        value = fields[name]
        if spec == "float" or isinstance(spec, int):
            items = [value] if spec == "float" else value
            assert all(isinstance(x, int | float) and not isinstance(x, bool)
                       and math.isfinite(x) for x in items)
            if isinstance(spec, int):
                assert len(value) == spec
        elif spec == "int":
            assert isinstance(value, int) and not isinstance(value, bool)
        elif spec == "bool":
            assert isinstance(value, bool)
        elif spec == "list" and kind in ("bundle", "states"):
            assert all(isinstance(item, dict) for item in value)
    assert parse(out.to_wire()) == out  # and it survives a round trip


#: Every field of the paper config a user can write, with its table.
FIELDS = [(t, k) for t, keys in KNOWN_TABLES.items() for k in sorted(keys)
          if t not in ("network",)]


@FAST
@given(st.sampled_from(FIELDS), values)
def test_any_value_of_any_scenario_field_loads_or_names_the_field(field: tuple[str, str],
                                                                  value: Any) -> None:
    table, key = field
    if isinstance(value, bytes) or value is None:
        value = str(value)  # TOML has no bytes and no null
    data = with_changes(load_toml("paper-case2-eq31-tau0.5"), **{f"{table}__{key}": value})
    if table == "delay":  # one delay form at a time
        data["delay"] = {key: value}
    if table == "initial":
        data["initial"] = {key: value}
    try:
        sc = parse_scenario(data, source="fuzz.toml")
        load_runtime(sc)
    except ConfigError as exc:
        text = str(exc)
        assert text.startswith("fuzz.toml: ") and "\n" not in text
        assert f"[{table}]" in text or table in text or key in text, text


@pytest.mark.fleet
def test_ten_thousand_junk_messages_during_a_run_are_all_counted(tmp_path) -> None:
    """Junk on every kind of fleet key while a lockstep run goes on: no process crashes,
    each counts what it received, and the trajectory is the clean run's, bit for bit."""
    import random
    import subprocess
    import threading

    import numpy as np
    import zenoh
    from nhfleet.net.config.scenario import load_scenario
    from nhfleet.net.lockstep import simulate_lockstep
    from runtime_helpers import (
        REPO,
        fleet_command,
        free_port,
        kill_all,
        plain_client_config,
        unique_prefix,
        wait_for_port,
        write_config,
    )

    cfg = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": 20.0})
    port, prefix = free_port(), unique_prefix("junk10k")
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_command(cfg, out, port, prefix, "--quiet"), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rng = random.Random(7)
    junk = [b"", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": 2, "kind": "state"}),
            msgpack.packb({"v": 1, "kind": "state", "robot": 9, "seq": 0, "t": 0.0}),
            msgpack.packb({"v": 1, "kind": "delivery", "robot": 1, "to": 2, "seq": 1,
                           "t": float("nan")}),
            msgpack.packb({"v": 1, "kind": "grant", "robot": 2, "t": 1e308, "expect": [1]}),
            msgpack.packb({"v": 2, "kind": "bundle", "robot": 2, "t": 1e308, "tick": True,
                           "d": [{"robot": 1}]}),
            msgpack.packb({"v": 2, "kind": "states", "robot": 1, "s": [{"robot": 1}]}),
            msgpack.packb({"v": 1, "kind": "netstats", "final": "yes"})]
    # robot 2's inbox and clock, robot 1's state (read by emulator and recorder), the stats
    keys = [f"{prefix}/robot/2/inbox", f"{prefix}/robot/2/clock", f"{prefix}/robot/1/state",
            f"{prefix}/emulator/stats", f"{prefix}/robot/3/status"]
    sent = dict.fromkeys(keys, 0)
    try:
        wait_for_port(port)
        with zenoh.open(plain_client_config(port)) as session:
            pubs = {k: session.declare_publisher(
                k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys}
            running = threading.Event()
            with session.declare_subscriber(f"{prefix}/robot/4/state",
                                            lambda _s: running.set()):
                assert running.wait(120), "the fleet never started"
            for n in range(10_000):  # while the run goes on (it lasts several seconds)
                key = keys[n % len(keys)]
                payload = junk[rng.randrange(len(junk))] if n % 3 else rng.randbytes(
                    rng.randrange(40))
                pubs[key].put(payload)
                sent[key] += 1
                if n % 200 == 0:
                    time.sleep(0.01)
        output, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, output
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    s = json.loads((out / "summary.json").read_text())
    assert s["recording"]["complete"]
    # each process counted every junk message on a key it reads, and nothing more
    assert s["agents"]["2"]["malformed"] == sent[keys[0]] + sent[keys[1]]
    assert s["network"]["malformed"] == sent[keys[2]]
    rec = s["recording"]["malformed"]
    assert rec >= sent[keys[2]] + sent[keys[3]]
    sc = load_scenario(cfg)
    clean = simulate_lockstep(sc, load_runtime(sc))
    assert np.array_equal(np.load(out / "trajectory.npz")["z"], clean.z)
