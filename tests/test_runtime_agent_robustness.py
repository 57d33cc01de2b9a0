"""What an agent (and the emulator) does when things go wrong, and that it never dies of it.

* one period's plant integration has an evaluation budget; running out of it is handled
  like the singular set (saturated fallback, flagged, counted), and a fallback that fails
  too holds the state;
* a fleet process dies with its launcher (``PR_SET_PDEATHSIG``) and ends promptly on
  SIGTERM even while it is busy computing;
* the first-order hold extrapolates a neighbour only up to a horizon: an outage on a robot's
  in-links no longer drives it much further off than the zero-order hold does, and the
  agent reports the stale neighbours;
* a realtime agent never uses a sample before its delivery time;
* a malformed grant, a non-finite state injected on a robot's key, and a non-finite
  neighbour value are counted and dropped or held, never fatal and never forwarded;
* a hand-run agent refuses a ``go`` that does not match its own configuration;
* a running agent reports its status about once a second, the realtime emulator its
  statistics.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from nhfleet.agents.chained import SingularStateError, Transform
from nhfleet.agents.plant_integrator import IntegrationBudgetError, PlantState, integrate_plant
from nhfleet.agents.sampled import NeighbourLink, Sample, SampledAgent
from nhfleet.net.wire import WIRE_VERSION
from runtime_helpers import (
    CONFIGS,
    NHFLEET,
    REPO,
    fleet_command,
    free_port,
    kill_all,
    lockstep_in_process,
    plain_client_config,
    run_fleet,
    unique_prefix,
    wait_for_port,
    write_config,
)

from nhfleet.runfiles import read_summary, read_trajectory

Q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])




def _client(port: int) -> zenoh.Session:
    conf = plain_client_config(port)
    return zenoh.open(conf)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return ") Z " not in f.read()
    except OSError:
        return False


# ---------------------------------------------------------------------- 1a: budgets
def test_the_integration_budget_cuts_a_collapsing_step_size_short():
    tf = Transform()

    def chattering(t, st):  # a switching input: DOP853 shrinks its step at every switch
        return np.array([[1.0, 50.0 * np.sign(np.sin(2e4 * t)), 0.0]])

    st = PlantState.from_q(Q0.reshape(1, 5))
    with pytest.raises(IntegrationBudgetError) as info:
        integrate_plant(st, 0.0, 0.02, chattering, tf, max_nfev=400)
    assert isinstance(info.value, SingularStateError)  # handled like the singular set
    assert info.value.nfev == 400 and 0.0 <= info.value.t < 0.02
    # a regular period is far below the default budget, and bit-identical with it
    smooth = lambda t, s: np.array([[1.0, 0.2, -0.1]])  # noqa: E731
    a, na = integrate_plant(st, 0.0, 0.02, smooth, tf)
    b, nb = integrate_plant(st, 0.0, 0.02, smooth, tf, max_nfev=None)
    assert na == nb < 400 and np.array_equal(a.x, b.x)


def test_an_agent_out_of_budget_saturates_and_if_that_fails_holds_its_state():
    tf = Transform()
    agent = SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, tf, Q0, period=0.02, max_nfev=5)
    agent.start()
    q_before = agent.q().copy()
    assert agent.step() is False  # flagged, not raised
    assert agent.saturated_periods == 1 and agent.budget_periods == 1
    # the saturated fallback needs more than 5 evaluations too: the state is held
    assert agent.held_periods == 1 and np.array_equal(agent.q(), q_before)
    assert "budget" in agent.last_error and agent.k == 1
    # with its budget, the same agent integrates the period normally
    ok = SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, tf, Q0, period=0.02)
    ok.start()
    assert ok.step() and ok.budget_periods == 0 and ok.nfev < 400
    assert 0 < ok.margins_min[0] <= ok.margins()[0] + 1e-12


# ---------------------------------------------------------------------- 1b: process death
def _spawn_under_parent(child_code: str) -> tuple[subprocess.Popen[str], int]:
    """A parent process that starts ``child_code`` as its launcher would; (parent, child pid)."""
    parent_code = textwrap.dedent(f"""
        import os, subprocess, sys, time
        env = dict(os.environ, NHFLEET_PARENT_PID=str(os.getpid()))
        child = subprocess.Popen([sys.executable, "-c", {child_code!r}], env=env,
                                 stdout=subprocess.PIPE, text=True, start_new_session=True)
        line = child.stdout.readline().strip()
        print(child.pid, line, flush=True)
        time.sleep(600)
    """)
    parent = subprocess.Popen([sys.executable, "-c", parent_code], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    pid, ready = parent.stdout.readline().split()
    assert ready == "ready", ready
    return parent, int(pid)


def test_a_busy_fleet_process_dies_with_its_launcher():
    child = textwrap.dedent("""
        from nhfleet.net.lifecycle import die_with_parent
        assert die_with_parent()
        print("ready", flush=True)
        while True:  # stuck in a computation: polls nothing
            sum(range(1000))
    """)
    parent, pid = _spawn_under_parent(child)
    try:
        assert _alive(pid)
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.time() + 2.0
        while _alive(pid) and time.time() < deadline:
            time.sleep(0.02)
        assert not _alive(pid), "the child outlived its launcher"
    finally:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_sigterm_ends_a_process_busy_computing():
    child = textwrap.dedent("""
        from nhfleet.net.lifecycle import StopFlag
        stop = StopFlag(exit_grace_s=0.5)
        print("ready", flush=True)
        while True:  # the main loop never looks at the flag
            sum(range(1000))
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        t0 = time.time()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 128 + signal.SIGTERM
        assert time.time() - t0 < 3.0
        assert "exiting now" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


# ---------------------------------------------------------------------- 2: foh horizon
def test_the_first_order_hold_stops_extrapolating_at_its_horizon():
    link = NeighbourLink(2, 1.0)
    link.add(Sample(td=1.0, t=0.5, z=(0.0,) * 5, zdot=(1.0,) * 5, seq=25))
    link.add(Sample(td=0.0, t=0.0, z=(3.0,) * 5, zdot=(0.0,) * 5, seq=-1))
    link.advance(0.0)
    assert not link.stale(0.9, 0.04)  # the constant history is exact until it is replaced
    link.advance(1.0)
    assert np.allclose(link.value(1.03, "foh", 0.04), 0.03)
    assert np.allclose(link.value(5.0, "foh", 0.04), 0.04)  # held at the horizon
    assert not link.stale(1.04, 0.04) and link.stale(1.05, 0.04)
    assert np.allclose(link.value(5.0, "zoh", 0.04), 0.0)


def _unperturbed(name: str, hold: str, duration: float, h: float = 0.02) -> np.ndarray:
    """z (K+1, N, 5) of the fleet in lockstep without loss, in-process."""
    return lockstep_in_process(name, hold, duration, h)


@pytest.mark.fleet
def test_an_outage_no_longer_drives_the_first_order_hold_off(tmp_path):
    # robot 2 hears nobody for 2.5 s (Case 2, tau = 0.5 s, law 31); measured: max |dz| from
    # the unperturbed run 1.82 (foh, unbounded extrapolation) vs 0.30 (zoh); now 0.31
    name, duration = "paper-case2-eq31-tau0.5", 4.0
    outages = [{"sender": j, "receiver": 2, "start_s": 0.5, "end_s": 3.0} for j in (1, 3)]
    cut = write_config(tmp_path, name, name="outage", network={"outages": outages})
    procs: dict[str, subprocess.CompletedProcess[str]] = {}

    def go(hold: str) -> None:
        procs[hold] = run_fleet(cut, tmp_path / hold, "--hold", hold, "--duration",
                                str(duration), tag=f"outage-{hold}")

    threads = [threading.Thread(target=go, args=(hold,)) for hold in ("foh", "zoh")]
    for t in threads:
        t.start()
    plain = {hold: _unperturbed(name, hold, duration) for hold in ("foh", "zoh")}
    for t in threads:
        t.join()
    for hold, p in procs.items():
        assert p.returncode == 0, hold + p.stdout + p.stderr
    dev = {hold: float(np.abs(read_trajectory(tmp_path / hold)["z"] - plain[hold]).max())
           for hold in ("foh", "zoh")}
    assert dev["foh"] < 1.25 * dev["zoh"], dev
    agents = read_summary(tmp_path / "foh")["agents"]
    # robot 2 had stale neighbours for most of the 125 periods of the outage, others none
    assert 100 <= agents["2"]["stale_periods"] <= 125, agents["2"]
    assert all(agents[r]["stale_periods"] == 0 for r in ("1", "3", "4")), agents
    assert agents["2"]["stale"] == []  # over by the end


# ---------------------------------------------------------------------- 3, 7: realtime
@pytest.mark.fleet
def test_realtime_is_causal_and_reports_while_it_runs(tmp_path):
    # a delay 2 ms past a period boundary: the sample may only be used from t_{k+1}; the
    # emulator bundles it for t_{k+1} (schema v2), never earlier
    cfg = write_config(tmp_path, "paper-case2-eq31-tau0.5", name="late",
                       delay={"tau_s": 0.502})
    port, prefix = free_port(), unique_prefix("rtcausal")
    cmd = fleet_command(cfg, tmp_path / "rt", port, prefix, "--clock", "realtime",
                        "--duration", "2.6", "--quiet")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    seen: list[tuple[str, dict]] = []
    session = sub = None
    try:
        wait_for_port(port)
        session = _client(port)

        def on(sample: zenoh.Sample) -> None:
            seen.append((str(sample.key_expr), msgpack.unpackb(sample.payload.to_bytes())))

        sub = session.declare_subscriber(f"{prefix}/**/status", on)
        sub2 = session.declare_subscriber(f"{prefix}/emulator/stats", on)
        output, _ = proc.communicate(timeout=90)
        assert proc.returncode == 0, output
        sub2.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
        if sub is not None:
            sub.undeclare()
        if session is not None:
            session.close()
        kill_all(prefix, f"127.0.0.1:{port}")
    agents = read_summary(tmp_path / "rt")["agents"]
    for r, st in agents.items():
        assert st["noncausal_periods"] == 0, (r, st)
        # no sample came before the bundle of its period: one waits in the agent only when
        # the agent, behind, took the next period's bundle with the one it integrated
        assert st["deferred_periods"] <= st["overruns"], (r, st)
    # a status about every second while running (2.6 s: at least two after the first)
    for i in range(1, 5):
        running = [m for k, m in seen if k == f"{prefix}/robot/{i}/status"
                   and m.get("state") == "running"]
        assert len(running) >= 3, (i, running)
    stats = [m for k, m in seen if k.endswith("/emulator/stats") and not m.get("final")]
    assert len(stats) >= 2, len(stats)


# ---------------------------------------------------------------------- 4, 5: bad input
@pytest.mark.fleet
def test_malformed_bundles_and_non_finite_states_are_dropped(tmp_path):
    port, prefix = free_port(), unique_prefix("badgrant")
    out = tmp_path / "run"
    cmd = fleet_command(CONFIGS / "paper-case1-eq22.toml", out, port, prefix,
                        "--duration", "2", "--quiet")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    clean: list[subprocess.CompletedProcess[str]] = []
    baseline = threading.Thread(target=lambda: clean.append(run_fleet(
        CONFIGS / "paper-case1-eq22.toml", tmp_path / "clean", "--duration", "2",
        tag="cleangrant")))
    baseline.start()
    inf = float("inf")
    inbox = f"{prefix}/robot/3/inbox"

    def bundle(**delivery):
        d = {"robot": 1, "seq": 5, "t": 0.1, "td": 0.1, "z": [0.0] * 5, "zdot": [0.0] * 5,
             "hist": False, **delivery}
        return {"kind": "bundle", "robot": 3, "t": 1e6, "tick": True, "d": [d]}

    junk = [  # each would have crashed robot 3, or advanced its grant without its samples
        (inbox, bundle(td=inf)),
        (inbox, bundle(zdot=[0.0, inf, 0.0, 0.0, 0.0])),
        (inbox, bundle(robot=9)),  # no such robot
        (inbox, bundle(robot=3)),  # not an in-neighbour of robot 3 (itself)
        (inbox, {**bundle(), "robot": 2}),  # robot 2's bundle on robot 3's key
        (inbox, {**bundle(), "d": "none"}),
        # a state the emulator must not forward
        (f"{prefix}/robot/1/state", {"kind": "state", "robot": 1, "seq": 10**6, "t": 0.0,
                                     "z": [inf] * 5, "q": [0.0] * 5, "zdot": [0.0] * 5,
                                     "u": [0.0] * 3, "nu": [0.0] * 3}),
    ]
    try:
        wait_for_port(port)
        with _client(port) as session:
            while proc.poll() is None:
                for key, msg in junk:
                    session.put(key, msgpack.packb({"v": WIRE_VERSION, **msg}))
                time.sleep(0.02)
        output = proc.stdout.read()
        assert proc.returncode == 0, output
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    s = read_summary(out)
    rec = s["recording"]
    assert rec["complete"] and rec["missing_samples"] == 0
    assert s["agents"]["3"]["malformed"] > 0 and s["agents"]["3"]["state"] == "done"
    assert s["network"]["malformed"] > 0 and "1" not in s["network"]["sequence_gaps"]
    tr = read_trajectory(out)
    assert np.all(np.isfinite(tr["z"]))
    baseline.join()
    assert clean[0].returncode == 0, clean[0].stdout + clean[0].stderr
    # robot 3 never integrated ahead of what its real grants allowed: bit for bit the same
    assert np.array_equal(tr["z"], read_trajectory(tmp_path / "clean")["z"])


def test_a_non_finite_neighbour_value_is_never_passed_on():
    tf = Transform()
    agent = SampledAgent(1, np.array([0.0, 1.0]), 0.0, 0.0, 0.0, tf, Q0, period=0.02)
    agent.deliver(2, Sample(0.0, 0.0, (1.0,) * 5, (0.0,) * 5, -1))
    agent.start()
    agent.deliver(2, Sample(0.0, 0.0, (np.inf,) * 5, (0.0,) * 5, 0))
    agent.advance_links(0.0)
    with np.errstate(all="ignore"):
        ok = agent.step()
    assert ok is False and agent.nonfinite_periods >= 1
    for v in (agent.q(), agent.z(), agent.u, agent.zdot):
        assert np.all(np.isfinite(v)), v


# ---------------------------------------------------------------------- 6: go mismatch
@pytest.mark.fleet
def test_a_hand_run_agent_refuses_a_mismatched_go(tmp_path):
    port, prefix = free_port(), unique_prefix("mismatch")
    cfg = str(CONFIGS / "paper-case1-eq22.toml")
    common = ["--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--duration", "1"]
    procs: dict[str, subprocess.Popen[str]] = {}

    def start(name: str, *argv: str) -> None:
        procs[name] = subprocess.Popen([*NHFLEET, *argv], cwd=REPO, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True)

    try:
        start("router", "router", "--listen", f"tcp/127.0.0.1:{port}")
        wait_for_port(port)
        start("emulator", "emulator", cfg, *common)
        start("recorder", "recorder", cfg, *common, "--out", str(tmp_path / "run"))
        for i in (1, 2, 3):
            start(f"agent{i}", "agent", cfg, *common, "--robot", str(i))
        start("agent4", "agent", cfg, *common, "--robot", "4", "--period", "0.04")
        out4, _ = procs["agent4"].communicate(timeout=90)
        assert procs["agent4"].returncode == 1, out4
        assert "period = 0.02" in out4 and "period = 0.04" in out4, out4
        procs["recorder"].wait(timeout=60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    st = read_summary(tmp_path / "run")["agents"]["4"]
    assert st["state"] == "error" and "period" in st["detail"], st
