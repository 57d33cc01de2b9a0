"""A lockstep round as a block of floats on the emulator's and the recorder's side
(net/_rounds.c): a sender's ``states`` read in one pass (``state_rows``) and its deliveries
packed from the rows (``pack_deliveries``), against the general reading and packing; the
emulator's bundles and link statistics with the block path against the general one, round
by round; and the recorder's arrays and journal filed from the rows against the same
rounds read the general way.

Starts no fleet: the emulators run on a real Zenoh session without a router, fed the
agents' own payloads through their mailbox handler.
"""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
import zenoh
from config_helpers import load_toml
from hypothesis import given, settings
from hypothesis import strategies as st
from nhfleet.agents.errors import WireError
from nhfleet.net import wire
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.emulator import Emulator
from nhfleet.net.lifecycle import StopFlag
from nhfleet.net.session import Mail
from nhfleet.net.wire import (
    STATE_ROW,
    WIRE_VERSION,
    DeliveryPacker,
    States,
    encode,
    pack_deliveries,
    parse_samples,
    read_bundle,
    state_rows,
)
from runtime_helpers import unique_prefix

pytestmark = pytest.mark.skipif(not wire.ROUNDS_COMPILED,
                                reason="nhfleet.net._rounds is not built (pip install -e .)")

FLEET = 100_000  # robots: any robot number of the tests is one of the fleet's
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


def _vec(draw, n: int) -> list[float]:
    return [draw(finite) for _ in range(n)]


def _sample(robot: int, k: int, f: list[float], *, stale=(), chart=0, saturated=False,
            last=False, tw=1.7e9) -> dict:
    """A sample map in the agent's order (``Reporting._map_of``): 25 floats ``f``."""
    return {"robot": robot, "seq": k, "t": f[0], "z": f[1:6], "q": f[6:11],
            "zdot": f[11:16], "u": f[16:19], "nu": f[19:22], "margins": f[22:24],
            "margins_min": f[24:26], "saturated": saturated, "stale": list(stale),
            "chart": chart, "last": last, "tw": tw}


@st.composite
def batches(draw) -> tuple[int, bytes]:
    robot = draw(st.sampled_from([1, 5, 127, 128, 300, 70000]))
    k0 = draw(st.sampled_from([0, 1, 127, 255, 65535, 2**32 - 1, 2**40]))
    maps = [_sample(robot, k0 + p, _vec(draw, 26),
                    stale=draw(st.lists(st.integers(1, 2**33), max_size=18)),
                    chart=draw(st.integers(0, 1)), saturated=draw(st.booleans()),
                    last=draw(st.booleans()), tw=draw(finite))
            for p in range(draw(st.integers(1, 6)))]
    return robot, States(robot=robot, s=maps).to_wire()


def _same(payload: bytes, robot: int, rows: bytes) -> None:
    """``rows`` (state_rows) hold what the general reading gives of ``payload``."""
    samples = parse_samples(payload, robot, FLEET)
    assert not isinstance(samples, WireError), samples
    got = np.frombuffer(rows).reshape(-1, STATE_ROW).tolist()
    assert len(got) == len(samples)
    for row, s in zip(got, samples, strict=True):
        assert row == [s.seq, s.t, *s.z, *s.q, *s.zdot, *s.u, *s.nu, *s.margins,
                       *s.margins_min, float(s.saturated), float(s.chart), float(s.last),
                       s.tw]


@given(batches())
@settings(max_examples=300, deadline=None)
def test_an_agents_round_reads_as_the_general_way_reads_it(batch) -> None:
    robot, payload = batch
    rows = state_rows(payload, robot)
    assert rows is not None
    _same(payload, robot, rows)


@given(batches(), st.data())
@settings(max_examples=400, deadline=None)
def test_a_mutated_round_is_read_as_the_general_way_reads_it_or_left(batch, data) -> None:
    """One byte of a real round changed, or its end cut: taken only with the values the
    general reading gives (never what it refuses)."""
    robot, payload = batch
    b = bytearray(payload)
    if data.draw(st.booleans()):
        b[data.draw(st.integers(0, len(b) - 1))] = data.draw(st.integers(0, 255))
    else:
        b = b[:data.draw(st.integers(0, len(b)))]
    rows = state_rows(bytes(b), robot)
    if rows is not None:
        _same(bytes(b), robot, rows)


@given(st.binary(max_size=600))
@settings(max_examples=400, deadline=None)
def test_any_bytes_are_read_or_left_never_raising(junk) -> None:
    rows = state_rows(junk, 3)
    if rows is not None:
        _same(junk, 3, rows)


def _round(robot: int = 3, seqs=(4, 5), **change) -> bytes:
    maps = [_sample(robot, k, [0.02 * k, *np.linspace(0.1, 2.5, 25).tolist()]) for k in seqs]
    for m in maps:
        m.update(change.get("s", {}))
    top = {"v": WIRE_VERSION, "kind": "states", "robot": robot, "s": maps}
    top.update({k: v for k, v in change.items() if k != "s"})
    return msgpack.packb(top, use_bin_type=True)


def test_the_agents_layout_is_taken() -> None:
    payload = _round()
    assert payload == States(robot=3, s=msgpack.unpackb(payload)["s"]).to_wire()
    _same(payload, 3, state_rows(payload, 3))


@pytest.mark.parametrize("payload", [
    _round(s={"chart": 2}),  # a chart number the agent never sends
    _round(s={"t": 1}),  # an integer where the agent puts a float
    encode("state", **_sample(3, 4, [0.08, *[0.5] * 25])),  # one sample, not a round
    msgpack.packb({"kind": "states", "v": WIRE_VERSION, "robot": 3, "s": []}),
    _round(s={"extra": 1.0}),  # a field of a later minor version
], ids=["chart-2", "int-float", "state", "top-order", "extra"])
def test_another_valid_layout_is_left_to_the_general_reading(payload) -> None:
    assert state_rows(payload, 3) is None
    assert not isinstance(parse_samples(payload, 3, FLEET), WireError)


@pytest.mark.parametrize("payload", [
    _round(v=WIRE_VERSION - 1),
    _round(kind="bundle"),
    _round(robot=4),
    _round(s={"robot": 4}),
    _round(seqs=(4, 6)),
    _round(seqs=(5, 4)),
    _round(s={"z": [0.1, math.nan, 0.3, 0.4, 0.5]}),
    _round(s={"u": [math.inf, 0.0, 0.0]}),
    _round(s={"q": [0.0] * 4}),
    _round(s={"saturated": 1}),
    _round()[:-1],
    _round() + b"\x00",
    b"",
], ids=["version", "kind", "robot", "sample-robot", "gap", "backwards", "nan", "inf-u",
        "q4", "saturated-int", "truncated", "trailing", "empty"])
def test_what_the_schema_refuses_is_left_to_the_general_reading(payload) -> None:
    assert state_rows(payload, 3) is None
    assert isinstance(parse_samples(payload, 3, FLEET), WireError)


@pytest.mark.parametrize("sender", [1, 127, 128, 65536, 2**32 + 5])
@pytest.mark.parametrize("tau", [0.0, 0.02, 0.5, 2.5])
def test_deliveries_pack_as_the_emulators_packer(sender, tau) -> None:
    """Byte for byte ``DeliveryPacker.packed(t + tau)`` of each row due by the limit, from
    the start row on; rows past the limit stay."""
    rng = np.random.default_rng(sender + int(tau * 100))
    n, k0 = 12, int(rng.integers(0, 2**33))
    rows = rng.normal(size=(n, STATE_ROW)) * 10.0 ** rng.integers(-300, 300, (n, STATE_ROW))
    rows[:, 0] = np.arange(k0, k0 + n)
    rows[:, 1] = np.arange(k0, k0 + n) * 0.02
    blob = rows.tobytes()
    for start in (0, 3, n):
        for cut in (start - 1, start + 4, n + 2):
            limit = (k0 + cut) * 0.02 + tau
            packed, count = pack_deliveries(blob, start, sender, tau, limit)
            due = [r for r in rows[start:].tolist() if r[1] + tau <= limit]
            assert count == len(due)
            assert packed == b"".join(
                DeliveryPacker(sender, int(r[0]), r[1], r[2:7], r[12:17], r[7:12], r[30])
                .packed(r[1] + tau) for r in due)
    with pytest.raises(ValueError, match="rows of 31"):
        pack_deliveries(blob[:-8], 0, sender, tau, 1.0)


# ---------------------------------------------------------------- the emulator's bundles
def _emulator(session, tmp_path, name: str, blocks: bool, **change) -> Emulator:
    import tomli_w

    data = load_toml("paper-case2-eq31-tau0.5")
    for table, values in change.items():
        if table == "delay":
            data["delay"].pop("tau_s")
        data.setdefault(table, {}).update(values)
    path = tmp_path / f"{name}.toml"
    path.write_text(tomli_w.dumps(data))
    sc = load_scenario(path)
    rc = load_runtime(sc).with_overrides(prefix=unique_prefix("blocks"), clock="lockstep")
    em = Emulator(sc, rc, session, StopFlag())
    if not blocks:  # every round the general way: a heap entry per delivery
        em._block_routes = {}
        em._block_in = {i: [] for i in em._block_in}
    return em


def _drive(em: Emulator, rounds: int) -> list[tuple[int, float, bool, list]]:
    """``rounds`` grants of a fleet answering each with its round (the agents' layout),
    then the end; every bundle put, its deliveries in a canonical order."""
    put: list[tuple[int, float, bool, list]] = []
    bundle = em._bundle

    def capture(i, t, tick, items, count=None):
        payload = wire.Bundle.spliced(i, t, tick, items, count)
        got = read_bundle(payload, i)
        assert not isinstance(got, WireError), got
        _t, _tick, ds = got
        put.append((i, t, tick, sorted((d.sender, d.seq, d.td, d.t, tuple(d.z),
                                        tuple(d.zdot), d.hist) for d in ds)))
        bundle(i, t, tick, items, count)

    em._bundle = capture
    rng = np.random.default_rng(7)
    for i in range(1, em.n + 1):
        em._handle(Mail(em.keys.state(i), encode(
            "init", robot=i, seq=-1, t=0.0, z=[0.1 * i] * 5, q=[0.0] * 5, tw=1.0), 0.0))
    last = dict.fromkeys(range(1, em.n + 1), -1)
    for _ in range(rounds):
        top = 0 if not math.isfinite(em.grant) else \
            min(em.K, math.floor(em.grant / em.h + 1e-9) + 1)
        for i in range(1, em.n + 1):
            seqs = range(last[i] + 1, top + 1)
            if seqs:
                maps = [_sample(i, k, [k * em.h, *rng.normal(size=25).tolist()],
                                last=k == em.K) for k in seqs]
                em._handle(Mail(em.keys.state(i), encode("states", robot=i, s=maps), 0.0))
                last[i] = top
        em._update_grant()
    em._put_the_rest()
    return put


def _stats(em: Emulator) -> dict:
    out = {}
    for key, s in em.link_stats.items():
        out[key] = (s.sent, s.delivered, s.history, *(
            (r.count, r.total, r.low, r.high, r.values.tolist())
            for r in (s.delay_minus_configured, s.lateness)))
    return out


@pytest.fixture(scope="module")
def session():
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as s:
        yield s


@pytest.mark.parametrize("delay", [
    {"tau_s": 0.5},  # Case 2: rounds of 26 periods
    {"tau_ij_s": [[0, 0.5, 0.62, 0.9], [0.74, 0, 0.5, 0], [1.3, 0.55, 0, 0],
                  [0.81, 0, 0, 0]]},
], ids=["case2", "per-link"])
def test_the_block_path_puts_the_bundles_and_counts_of_the_general_one(
        session, tmp_path, delay) -> None:
    """Case 2 (and with a delay of its own on each link, rounds cut where each link's
    ``td`` passes the grant): the same deliveries in the same bundles, the same link
    statistics, through the end of the run; and no heap entry on the block path."""
    change = {"delay": delay, "scenario": {"duration_s": 4.0}}
    fast = _emulator(session, tmp_path, "fast", True, **change)
    slow = _emulator(session, tmp_path, "slow", False, **change)
    assert set(fast._block_routes) == set(range(1, fast.n + 1))
    a, b = _drive(fast, 40), _drive(slow, 40)
    assert fast.finished == slow.finished == set(range(1, fast.n + 1))
    assert not any(fast.pending.values())
    assert a == b and len(a) > 10
    assert _stats(fast) == _stats(slow)
    assert fast.last_seq == slow.last_seq and fast.latest_t == slow.latest_t
    assert [list(r) for r in fast.recent] == [list(r) for r in slow.recent]


def test_a_lossy_link_keeps_its_sender_on_the_general_path(session, tmp_path) -> None:
    em = _emulator(session, tmp_path, "lossy", True,
                   network={"loss_probability": 0.1})
    assert em._block_routes == {}


# ---------------------------------------------------------------- the recorder's filing
def test_the_recorder_files_rounds_as_rows_as_it_files_their_samples(tmp_path,
                                                                     monkeypatch) -> None:
    """Rounds in the agents' layout, relayed by the emulator (``record``) and on a robot's
    key, one overlapping what is filed (filed sample by sample, its duplicates counted):
    the arrays, the counters and the journal's rows are those of the general reading,
    bit for bit."""
    import sqlite3

    from nhfleet.net.config.runtime import with_duration
    from nhfleet.net.wire import Keys, Record

    from nhfleet.recorder import DB_NAME, Recording, collector

    sc = with_duration(_case2(), 1.0)
    rc = load_runtime(sc).with_overrides(prefix="nhtest/unit", clock="lockstep")
    keys = Keys("nhtest/unit")
    rng = np.random.default_rng(3)
    rounds = []
    for i in range(1, sc.n + 1):
        for k0, k1 in ((0, 0), (1, 26), (27, 40), (41, 50)):
            rounds.append((i, encode("states", robot=i, s=[
                _sample(i, k, [k * 0.02, *rng.normal(size=25).tolist()],
                        saturated=k % 7 == 0, last=k == 50) for k in range(k0, k1 + 1)])))
    again = (2, encode("states", robot=2, s=[_sample(2, k, [k * 0.02, *[0.5] * 25])
                                             for k in (49, 50)]))
    got, parsed = [], []
    general = collector.parse_samples

    def counted(*args, **kw):
        parsed[-1] += 1
        return general(*args, **kw)

    monkeypatch.setattr(collector, "parse_samples", counted)
    for name, rows in (("rows", True), ("general", False)):
        if not rows:
            monkeypatch.setattr(collector, "state_rows", lambda payload, robot: None)
        parsed.append(0)
        rec = Recording(sc, rc)
        (tmp_path / name).mkdir()
        rec.open_journal(tmp_path / name / DB_NAME)
        half = len(rounds) // 2
        rec.handle(keys, keys.emulator_record, Record(
            robots=[r for r, _ in rounds[:half]], p=[p for _, p in rounds[:half]]).to_wire())
        for robot, payload in [*rounds[half:], again]:
            rec.handle(keys, keys.state(robot), payload)
        rec.journal.flush()
        db = sqlite3.connect(tmp_path / name / DB_NAME)
        tables = {t: db.execute(f"SELECT * FROM {t} ORDER BY rowid").fetchall()
                  for t in ("samples", "rounds")}
        got.append((rec, tables))
    (a, ta), (b, tb) = got
    assert (a.messages, a.duplicates, a.out_of_range) == (b.messages, b.duplicates,
                                                          b.out_of_range)
    assert a.messages == sc.n * 51 and a.duplicates == 2
    for key in ("z", "q", "u", "nu", "tw", "received", "saturated"):
        assert getattr(a, key).tobytes() == getattr(b, key).tobytes(), key
    assert ta == tb and len(ta["rounds"]) == sc.n * 3
    # the rows took every round but each robot's lone sample 0 and the one filed already
    assert parsed == [sc.n + 1, len(rounds) + 1]


def _case2():
    from runtime_helpers import CONFIGS

    return load_scenario(CONFIGS / "paper-case2-eq31-tau0.5.toml")
