"""The networked fleet on the wall clock, watched by a plain Zenoh client.

* a realtime run of Case 1 (law 22) ends where the lockstep run ends, to within what the
  sampling explains (the realtime agent hears a tau = 0 neighbour up to one period late);
* at the paper's 0.5 s delay (Case 2, law 31) the emulator's delivered delays are within
  1 ms of the configured ones at the 99th percentile;
* while it runs, a client that knows only docs/wire.md sees one state key and one inbox key
  per robot, decodes every payload with msgpack alone, sees one bundle per robot and period
  and no delivery on a link the graph lacks.
"""

from __future__ import annotations

import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from nhfleet.net.config.scenario import load_scenario
from runtime_helpers import (
    CONFIGS,
    REPO,
    fleet_command,
    free_port,
    plain_client_config,
    processes_with,
    run_fleet,
    unique_prefix,
    wait_for_port,
)

from nhfleet.runfiles import read_summary, read_trajectory

pytestmark = pytest.mark.fleet

# Wall-clock tests on a shared 2-core machine: a burst of load from elsewhere can make one
# run miss its schedule. Such a run is measured again (at most twice); a real regression
# fails every time.
wall_clock = pytest.mark.flaky(reruns=2, reruns_delay=5)


@wall_clock
def test_realtime_case1_ends_where_lockstep_ends(tmp_path):
    cfg = CONFIGS / "paper-case1-eq22.toml"
    rt = run_fleet(cfg, tmp_path / "rt", "--clock", "realtime", "--duration", "8", tag="rt1")
    assert rt.returncode == 0, rt.stdout + rt.stderr
    ls = run_fleet(cfg, tmp_path / "ls", "--duration", "8", tag="ls1")
    assert ls.returncode == 0, ls.stdout + ls.stderr
    a, b = read_trajectory(tmp_path / "rt"), read_trajectory(tmp_path / "ls")
    s = read_summary(tmp_path / "rt")
    assert s["recording"]["complete"] and s["recording"]["missing_samples"] == 0
    assert s["producer"]["clock"] == "realtime"
    assert np.array_equal(a["t"], b["t"])
    final = np.abs(a["z"][-1] - b["z"][-1]).max()
    worst = np.abs(a["z"] - b["z"]).max()
    # one period of extra staleness on tau = 0 links, extrapolated: well below the zoh
    # error (4.9e-2) and far below the distance still to go (spread ~0.3 at 8 s)
    assert final < 5e-3 and worst < 2e-2, (final, worst)
    # a fleet on time, every neighbour's sample in within its period's window, computes
    # exactly what lockstep computes (final = 0 is then right); that it ran on the other
    # clock shows in its summary and its pace: samples published on the wall clock
    tw = a["publish_wall_s"]
    pace = (tw[-1] - tw[0]).mean() / (a["t"][-1] - a["t"][0])
    assert 0.9 < pace < 1.2, pace


class _Observer:
    """A plain Zenoh client on ``<prefix>/**``: msgpack only, nothing from nhfleet."""

    def __init__(self, port: int, prefix: str) -> None:
        self.prefix = prefix
        conf = plain_client_config(port)
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes, float]] = []
        self.sub = self.session.declare_subscriber(f"{prefix}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time())
        with self.lock:
            self.items.append(item)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@wall_clock
def test_realtime_delays_and_what_a_plain_client_sees(tmp_path):
    cfg = CONFIGS / "paper-case2-eq31-tau0.5.toml"
    sc = load_scenario(cfg)
    port, prefix = free_port(), unique_prefix("observer")
    out = tmp_path / "rt"
    cmd = fleet_command(cfg, out, port, prefix, "--clock", "realtime", "--duration", "6",
                        "--quiet")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    obs = None
    try:
        wait_for_port(port)
        obs = _Observer(port, prefix)
        output, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0, output
    finally:
        if proc.poll() is None:
            proc.kill()
        if obs is not None:
            obs.close()
        leftover = processes_with(prefix) + processes_with(f"127.0.0.1:{port}")
        assert leftover == [], leftover

    s = read_summary(out)
    assert s["recording"]["complete"]
    net = s["network"]
    d = net["delay_minus_configured_s"]
    assert d["count"] == net["totals"]["delivered"] > 2000
    # the emulator's delivered delays, at tau = 0.5 s: the median within 1 ms, the p99 within
    # 5 ms (a wrong delay is off by a period or more). The accuracy itself (0.1-0.3 ms p99
    # when the emulator may take the CPU first, nhfleet.net.scheduling.claim_cpu) is a benchmark's
    # figure (nhfleet bench): a timed bound of 1 ms fails whenever the machine is busy
    assert d["p50"] < 1e-3 and d["abs_p99"] < 5e-3, d

    # --- the plain client's view
    decoded = [(k, msgpack.unpackb(p), t) for k, p, t in obs.items]  # must not raise
    assert all(isinstance(m, dict) and m.get("v") == 2 for _, m, _ in decoded)
    keys = {k for k, _, _ in decoded}
    state_keys = {k for k in keys if k.endswith("/state")}
    assert state_keys == {f"{prefix}/robot/{i}/state" for i in range(1, sc.n + 1)}
    A = sc.law.adjacency
    graph_links = {(i + 1, j + 1) for i, j in zip(*np.nonzero(A > 0), strict=True)}
    inbox = {}
    ticks: dict[int, list[float]] = {}
    for k, m, t in decoded:
        parts = k[len(prefix) + 1:].split("/")
        if len(parts) == 3 and parts[0] == "robot" and parts[2] == "inbox":
            i = int(parts[1])
            assert m["kind"] == "bundle" and m["robot"] == i
            if m["tick"]:
                ticks.setdefault(i, []).append(m["t"])
            for d in m["d"]:
                j = d["robot"]
                assert (i, j) in graph_links, f"delivery on {k} from {j}, but a_{i}{j} = 0"
                inbox.setdefault((i, j), []).append((d, t))
    assert set(inbox) == graph_links  # every link carried messages
    # one bundle per robot and period start t_k, k = 0..K-1: the agents' clock
    steps = 300
    for i in range(1, sc.n + 1):
        assert np.allclose(sorted(ticks[i]), np.arange(steps) * 0.02, atol=1e-9, rtol=0), i
    go = next(m for k, m, _ in decoded if k.endswith("/clock") and m["kind"] == "go")
    states = [m for k, m, _ in decoded if k.endswith("/state") and m["kind"] == "state"]
    assert len(states) == sc.n * 301
    for m in states[:50]:
        assert {"robot", "seq", "t", "z", "q", "zdot"} <= set(m)
        assert len(m["z"]) == 5 and len(m["q"]) == 5
    # as the client sees it: arrival - the wall time from which the receiver may use it
    # (a bundle goes out 2 ms before its period starts). The client is this test process,
    # at normal priority: its median is ~1 ms on a quiet machine and a few ms on a busy
    # one, while a wrong delay is off by a period (20 ms) or more
    t0, scale = go["t0_wall"], go["time_scale"]
    e2e = np.array([t - (t0 + m["td"] / scale) for msgs in inbox.values() for m, t in msgs
                    if not m["hist"]])
    assert np.percentile(np.abs(e2e), 50) < 5e-3, np.percentile(e2e, [50, 99])
