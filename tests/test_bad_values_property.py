"""Property: a bad value in any field of any table, or in any numeric flag of any command, is
one line on stderr and exit status 2, never a traceback, and nothing is started.

:data:`FIELDS` gives every field of every table a scenario may hold (what
``nhfleet.net.config.scenario.KNOWN_TABLES`` and ``BRIDGE_KEYS`` list: a new field without
an entry here fails :func:`test_every_field_has_a_kind`) a kind; hypothesis draws values
that kind refuses, writes them into Case 1 and runs ``nhfleet check`` in-process (the reader
``nhfleet run`` uses too). :data:`FLAGS` does the same for the flags.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from config_helpers import CONFIGS, load_toml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nhfleet.net.config.bridge import BRIDGE_KEYS
from nhfleet.net.config.scenario import KNOWN_TABLES

from nhfleet.cli import main

CASE1 = str(CONFIGS / "paper-case1-eq22.toml")
N = 4

# --- what each field is ------------------------------------------------------------------

#: (table, field) -> kind. Kinds are defined by :func:`bad_values`.
FIELDS: dict[tuple[str, str], str] = {
    ("scenario", "name"): "string", ("scenario", "description"): "string",
    ("scenario", "duration_s"): "positive", ("scenario", "output_dt_s"): "positive",
    ("scenario", "seed"): "count",
    ("robot", "l_r_m"): "positive", ("robot", "min_singular_margin"): "positive",
    ("robot", "nu_limit_rad_s"): "triple",
    ("transform", "rho_rad_s"): "positive", ("transform", "gamma1_s"): "positive",
    ("transform", "gamma2_s"): "positive",
    ("law", "equation"): "equation", ("law", "p_per_s"): "gains",
    ("law", "q_per_s"): "gains", ("law", "k_per_s"): "gains",
    ("law", "enforce_assumptions"): "boolean",
    ("graph", "adjacency_per_s"): "matrix", ("graph", "edges"): "matrix",
    ("graph", "robots"): "robots",
    ("delay", "tau_s"): "nonneg", ("delay", "tau_i_s"): "gains", ("delay", "tau_ij_s"): "matrix",
    ("delay", "history"): "choice",
    ("initial", "z"): "matrix", ("initial", "q"): "matrix",
    ("formation", "offsets_m"): "matrix",
    ("faults", "on_robot_lost"): "choice", ("faults", "lost_timeout_s"): "positive",
    ("runtime", "clock"): "choice", ("runtime", "time_scale"): "positive",
    ("runtime", "hold"): "choice", ("runtime", "period_s"): "positive",
    ("runtime", "prefix"): "prefix", ("runtime", "connect"): "endpoints",
    ("runtime", "listen"): "endpoints", ("runtime", "zenoh_config"): "file",
    ("runtime", "security_dir"): "file", ("runtime", "rtol"): "positive",
    ("runtime", "atol"): "positive", ("runtime", "start_timeout_s"): "positive",
    ("network", "loss_probability"): "fraction", ("network", "jitter_s"): "nonneg",
    ("network", "stats_interval_s"): "positive", ("network", "gilbert_elliott"): "subtable",
    ("network", "outages"): "outages",
    ("network.gilbert_elliott", "p_good_to_bad"): "fraction",
    ("network.gilbert_elliott", "p_bad_to_good"): "fraction",
    ("network.gilbert_elliott", "loss_good"): "fraction",
    ("network.gilbert_elliott", "loss_bad"): "fraction",
    ("bridge", "robot"): "robot", ("bridge", "mavlink"): "mavlink",
    ("bridge", "profile"): "choice", ("bridge", "rate_hz"): "rate",
    ("bridge", "arm"): "boolean", ("bridge", "signing_key"): "file",
    ("bridge", "feedback"): "bridge-choice", ("bridge", "command"): "bridge-choice",
    ("bridge", "scale_m_per_m"): "positive", ("bridge", "max_speed_m_s"): "positive",
    ("bridge", "max_yaw_rate_rad_s"): "positive", ("bridge", "stale_after_s"): "stale",
    ("bridge", "ready_timeout_s"): "positive", ("bridge", "geofence_circle_m"): "circle",
    ("bridge", "geofence_polygon_m"): "matrix", ("bridge", "geofence_margin_m"): "nonneg",
    ("bridge", "geofence_lookahead_s"): "nonneg", ("bridge", "lookahead_s"): "lookahead",
    ("bridge", "lead_s"): "nonneg", ("bridge", "feedback_tau_s"): "nonneg",
    ("bridge", "heading_gain_per_s"): "nonneg", ("bridge", "feedback_heading_tau_s"): "nonneg",
    ("bridge", "position_gain_per_s"): "nonneg",
    ("bridge", "feedback_leash_m"): "positive", ("bridge", "reverse"): "boolean",
}


def test_every_field_has_a_kind() -> None:
    """A field a loader accepts but this test does not know is a field no one checks here."""
    known = {(t, k) for t, keys in KNOWN_TABLES.items() if t != "bridge" for k in keys}
    known |= {("bridge", k) for k in BRIDGE_KEYS}
    assert known - set(FIELDS) == set(), "give these fields a kind in FIELDS"


# --- values each kind refuses ------------------------------------------------------------

_text = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)
_not_number = st.one_of(_text, st.booleans(), st.lists(st.integers(), max_size=2),
                        st.dictionaries(st.sampled_from("ab"), st.integers(), max_size=1))
_non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
_not_string = st.one_of(st.integers(), st.floats(allow_nan=False), st.booleans(),
                        st.lists(st.integers(), max_size=2))
_not_bool = st.one_of(st.integers(), _text, st.floats(allow_nan=False))


def bad_values(kind: str) -> st.SearchStrategy[Any]:
    """Values that a field of ``kind`` must refuse."""
    negative = st.floats(max_value=-1e-300, allow_nan=False, allow_infinity=False)
    if kind == "positive":
        return st.one_of(_not_number, _non_finite, negative, st.just(0), st.just(0.0))
    if kind == "nonneg":
        return st.one_of(_not_number, _non_finite, negative)
    if kind == "fraction":
        return st.one_of(_not_number, _non_finite, negative,
                         st.floats(min_value=1.0000001, allow_nan=False, allow_infinity=False))
    if kind == "rate":
        return st.one_of(_not_number, _non_finite, negative, st.just(0),
                         st.floats(min_value=50.001, max_value=1e9))
    if kind == "lookahead":
        return st.one_of(_not_number, _non_finite, negative, st.just(0),
                         st.floats(min_value=5.001, max_value=1e9))
    if kind == "stale":
        return st.one_of(_not_number, _non_finite, negative, st.just(0),
                         st.floats(min_value=0.5001, max_value=1e9))
    if kind == "count":
        return st.one_of(_text, st.booleans(), st.integers(max_value=-1),
                         st.floats(min_value=0.01, max_value=0.99), _non_finite)
    if kind in ("robot", "robots"):
        return st.one_of(_text, st.booleans(), st.integers(max_value=0),
                         st.integers(min_value=N + 1, max_value=10**6),
                         st.floats(min_value=1.1, max_value=1.9))
    if kind == "equation":
        return st.one_of(_text, st.booleans(), st.integers().filter(
            lambda v: v not in (17, 22, 27, 31)), _non_finite)
    if kind in ("choice", "bridge-choice"):
        words = _text.filter(lambda s: s not in (
            "lockstep", "realtime", "zoh", "foh", "hold", "drop", "wait", "constant",
            "ardupilot-rover",
            "px4", "velocity", "pose", "none", "", "position", "track"))
        # a bridge's feedback may be true or false too
        return st.one_of(words, _not_string if kind == "choice" else st.integers())
    if kind == "string":
        return _not_string
    if kind == "boolean":
        return _not_bool
    if kind == "mavlink":
        return st.one_of(_not_string, st.sampled_from(["", " ", "\t"]))
    if kind == "prefix":
        return st.one_of(_not_string, st.sampled_from(["", "a//b", "a/", "/a", "a/*", "x y",
                                                       "a/**/b", "a$"]))
    if kind == "endpoints":
        return st.one_of(_not_string.filter(lambda v: not isinstance(v, list)),
                         st.just([]), st.sampled_from(["garbage", "tcp/127.0.0.1:99999",
                                                       "tcp/127.0.0.1", "tcp/:7447",
                                                       "carrier-pigeon/x:1", "tcp/h:0"]),
                         st.lists(st.integers(), min_size=1, max_size=2))
    if kind == "file":
        return st.one_of(_not_string, st.sampled_from(["/nonexistent/x", "/", "/proc/self"]))
    if kind == "triple":
        return st.one_of(_not_number, st.lists(st.floats(min_value=0.1, max_value=9), max_size=2),
                         st.just([1.0, 1.0, -1.0]), st.just([1.0, 0.0, 1.0]))
    if kind == "circle":
        return st.one_of(_not_number, st.lists(st.floats(min_value=0.1, max_value=9), max_size=2),
                         st.just([0.0, 0.0, 0.0]), st.just([0.0, 0.0, -5.0]))
    if kind == "gains":
        return st.one_of(_text, st.booleans(), _non_finite, negative,
                         st.lists(st.floats(min_value=0, max_value=1), min_size=1, max_size=3),
                         st.just([0.5, 0.5, -0.5, 0.5]), st.just([[1, 2], [3]]))
    if kind == "matrix":
        return st.one_of(_text, st.booleans(), st.integers(), st.just([[1, 2], [3]]),
                         st.just([[math.nan] * 5] * N), st.just([]), st.just([["a"]]))
    if kind == "subtable":
        return st.one_of(st.integers(), _text, st.lists(st.integers(), max_size=2),
                         st.dictionaries(st.sampled_from(["bogus", "p_good"]), st.floats(0, 1),
                                         min_size=1, max_size=1))
    if kind == "outages":
        good = {"sender": 4, "receiver": 2, "start_s": 1.0, "end_s": 2.0}  # a_24 = 0.5
        return st.one_of(st.integers(), _text, st.just({"sender": 1}), st.just([1, 2]),
                         st.just([{**good, "end_s": 0.5}]),
                         st.just([{**good, "sender": 9}]), st.just([{**good, "bogus": 1}]),
                         st.just([{**good, "receiver": 4}]))
    raise AssertionError(kind)


def _document(table: str, field: str, value: Any) -> dict[str, Any]:
    data = load_toml("paper-case1-eq22")
    if table == "bridge":
        data["runtime"] = {"clock": "realtime"}
        data["bridge"] = [{"robot": 1, "mavlink": "tcp:127.0.0.1:5760", field: value}]
    elif table == "network.gilbert_elliott":
        data.setdefault("network", {})["gilbert_elliott"] = {field: value}
    else:
        data.setdefault(table, {})[field] = value
    return data


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str], what: str,
             names: str) -> None:
    """``nhfleet argv``: exit 2, one line on stderr, naming ``names`` (the field, the flag)."""
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, (what, err)
    assert code == 2, (what, code, err)
    assert len(err.strip().splitlines()) == 1, (what, err)
    assert names in err, (what, err)


_CASES = sorted(FIELDS.items())


@settings(max_examples=400, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_a_bad_value_of_any_field_is_one_line_and_exit_2(
        data: st.DataObject, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (table, field), kind = data.draw(st.sampled_from(_CASES), label="field")
    value = data.draw(bad_values(kind), label=f"[{table}] {field}")
    try:
        text = tomli_w.dumps(_document(table, field, value))
    except (TypeError, ValueError):
        return  # not representable in TOML: no file can hold it
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    _refused(["check", str(cfg)], capsys, f"[{table}] {field} = {value!r}", field)


# a table that is not a table at all
@pytest.mark.parametrize("table", sorted(KNOWN_TABLES))
def test_a_table_that_is_not_a_table(table: str, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    data = load_toml("paper-case1-eq22")
    data[table] = 3
    cfg = tmp_path / "bad.toml"
    cfg.write_text(tomli_w.dumps(data))
    _refused(["check", str(cfg)], capsys, f"[{table}] = 3", f"[{table}]")


# --- flags -----------------------------------------------------------------------------------

#: (command line before the flag, flag, kind) for every numeric or typed flag of every command.
FLAGS: list[tuple[str, str, str]] = [
    *[(f"run {CASE1} --out {{tmp}}/r", f, k) for f, k in (
        ("--time-scale", "positive"), ("--period", "positive"), ("--duration", "positive"),
        ("--progress-interval", "positive"), ("--foxglove", "port"), ("--listen", "endpoint"),
        ("--connect", "endpoint"), ("--mesh", "endpoint"))],
    *[(f"reference {CASE1} --out {{tmp}}/ref", f, "positive") for f in ("--rtol", "--atol")],
    *[("bench", f, k) for f, k in (("--sizes", "sizes"), ("--duration", "positive"),
                                   ("--lockstep-n", "robots"))],
    *[("scenario --graph ring --out {tmp}/s.toml", f, k) for f, k in (
        ("--robots", "robots"), ("--degree", "count1"), ("--seed", "count"),
        ("--delay", "positive"), ("--duration", "positive"))],
    (f"compose {CASE1} --out {{tmp}}/c.json", "--cpu-rt-runtime", "count1"),
    (f"compose {CASE1} --out {{tmp}}/c.json", "--period", "positive"),
    (f"secure init {CASE1} --out {{tmp}}/s", "--days", "count1"),
    *[(f"soak {CASE1} --out {{tmp}}/soak", f, k) for f, k in (
        ("--minutes", "positive"), ("--loss", "fraction"), ("--jitter", "nonneg"),
        ("--flaps", "count"), ("--kill-every", "nonneg"), ("--seed", "count"),
        ("--kill-router", "nonneg"), ("--kill-emulator", "nonneg"),
        ("--kill-recorder", "nonneg"))],
    *[("animate {run} --out {tmp}/a.gif", f, "positive")
      for f in ("--fps", "--speed", "--trail", "--dpi")],
    ("export {run} --mcap {tmp}/x.mcap", "--every", "count1"),
    *[("router", f, "endpoint") for f in ("--listen", "--connect")],
    (f"agent {CASE1}", "--robot", "count1"), (f"bridge {CASE1}", "--robot", "count1"),
    *[(f"bridge {CASE1} --robot 1", f, k) for f, k in (
        ("--rate", "positive"), ("--scale", "positive"), ("--max-speed", "positive"),
        ("--max-yaw-rate", "positive"), ("--stale-after", "positive"),
        ("--ready-timeout", "positive"), ("--geofence-margin", "nonneg"),
        ("--lookahead", "positive"), ("--lead", "nonneg"), ("--heading-gain", "nonneg"),
        ("--position-gain", "nonneg"))],
    *[(f"{c} {CASE1}", f, k) for c in ("emulator", "recorder --out {tmp}/rec", "agent --robot 1",
                                       "bridge --robot 1", "compose --out {tmp}/c.json")
      for f, k in (("--time-scale", "positive"), ("--period", "positive"),
                   ("--duration", "positive"), ("--connect", "endpoint"))],
    (f"bridge {CASE1} --robot 1 --geofence-circle 0 0", "", "real"),
    (f"compose {CASE1} --out {{tmp}}/c.json", "--publish", "port-or-none"),
    (f"compose {CASE1} --out {{tmp}}/c.json", "--run-dir", "outdir"),
    (f"agent {CASE1} --robot 1", "--checkpoint", "outdir"),
    (f"agent {CASE1} --robot 1", "--feedback-tau", "nonneg"),
    (f"agent {CASE1} --robot 1", "--feedback-heading-tau", "nonneg"),
    (f"agent {CASE1} --robot 1", "--feedback-leash", "positive"),
    # where the output goes: a file for a directory, a directory for a file, a wrong suffix
    *[(line, "--out", "outdir") for line in (
        f"run {CASE1}", f"reference {CASE1}", "paper", "compare {run}",
        f"secure init {CASE1}", f"soak {CASE1} --minutes 1", "recover {run}")],
    ("bench", "--json", "outfile"), ("scenario --robots 4 --graph ring", "--out", "outfile.toml"),
    (f"compose {CASE1}", "--out", "outfile"), ("animate {run}", "--out", "outfile.gif"),
    ("export {run}", "--mcap", "outfile.mcap"),
]


def _flag_name(before: str, flag: str) -> str:
    """The flag a FLAGS entry gives a value to (the last of ``before`` if ``flag`` is "")."""
    return flag or next(w for w in reversed(before.split()) if w.startswith("--"))


def test_every_typed_flag_has_a_kind() -> None:
    """A flag with a type (a range, an endpoint, a place to write) that FLAGS lacks is a flag
    no one tries bad values on here."""
    import argparse

    from nhfleet.cli import build_parser
    from nhfleet.commands import COMMANDS

    listed = {(before.split()[0], _flag_name(before, flag)) for before, flag, _ in FLAGS}
    missing = set()
    for cmd in COMMANDS:
        parser = build_parser([cmd.name])
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        for action in sub.choices[cmd.name]._actions:
            if action.type is not None and action.option_strings and action.choices is None:
                if (cmd.name, action.option_strings[-1]) not in listed:
                    missing.add((cmd.name, action.option_strings[-1]))
    assert missing == set(), "give these flags a kind in FLAGS"

_word = st.text(st.characters(codec="ascii", categories=["L", "P"], exclude_characters="-"),
                min_size=1, max_size=6)


def bad_flag_values(kind: str) -> st.SearchStrategy[str]:
    """Command-line words a flag of ``kind`` must refuse."""
    words = st.one_of(_word, st.sampled_from(["nan", "inf", "-inf", "", "1e999", "0x"]))
    negative = st.floats(max_value=-1e-300, allow_nan=False, allow_infinity=False).map(repr)
    if kind == "positive":
        return st.one_of(words, negative, st.sampled_from(["0", "0.0", "-0"]))
    if kind == "nonneg":
        return st.one_of(words, negative)
    if kind == "fraction":
        return st.one_of(words, negative, st.floats(min_value=1.001, max_value=1e9).map(repr))
    if kind in ("count", "count1", "robots"):
        lo = {"count": 0, "count1": 1, "robots": 2}[kind]
        return st.one_of(words, st.integers(max_value=lo - 1).map(str),
                         st.sampled_from(["1.5", "2.0", "1e3"]))
    if kind == "port":
        return st.one_of(words, st.integers(max_value=0).map(str),
                         st.integers(min_value=65536).map(str))
    if kind == "endpoint":
        return st.one_of(_word, st.integers(min_value=65536, max_value=10**7).map(
            lambda p: f"tcp/127.0.0.1:{p}"), st.sampled_from(["tcp/127.0.0.1", "tcp/:1",
                                                             "tcp/h:0", "bogus/h:1"]))
    if kind == "sizes":
        return st.one_of(_word, st.sampled_from(["", ",", "4,x", "1", "0,4", "-4"]))
    if kind == "real":
        return words
    if kind == "port-or-none":
        return st.one_of(_word.filter(lambda w: w != "none"), st.sampled_from(
            ["0", "65536", "127.0.0.1:0", "127.0.0.1:99999", ":7447", "x:"]))
    # places: {tmp} is a directory, {tmp}/a-file a file (formatted by the test)
    if kind == "outdir":
        return st.sampled_from(["{tmp}/a-file", "{tmp}/a-file/sub"])
    if kind.startswith("outfile"):
        suffix = kind[len("outfile"):]
        bad = ["{tmp}", "{tmp}/", "{tmp}/a-file/sub" + suffix]
        return st.sampled_from([*bad, "{tmp}/x.avi"] if suffix else bad)
    raise AssertionError(kind)


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_a_bad_value_of_any_flag_is_one_line_and_exit_2(
        data: st.DataObject, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before, flag, kind = data.draw(st.sampled_from(FLAGS), label="flag")
    value = data.draw(bad_flag_values(kind), label=flag)
    run = tmp_path / "run"  # a run the tools would go on with, were the flag let through
    if not run.is_dir():
        run.mkdir()
        np.savez(run / "trajectory.npz", t=np.arange(3.0), z=np.zeros((3, N, 5)),
                 q=np.zeros((3, N, 5)))
    (tmp_path / "a-file").write_text("x")
    if kind.startswith(("outdir", "outfile")):
        value = value.format(tmp=tmp_path)
    words = before.format(tmp=tmp_path, run=run).split()
    argv = [*words, f"{flag}={value}"] if flag else [*words, value]
    _refused(argv, capsys, " ".join(argv), _flag_name(before, flag))
