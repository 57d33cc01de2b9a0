"""``nhfleet bench``: every performance figure of the project, measured side by side.

Sections (each with its goal or baseline beside it; ``--json FILE`` writes them all):

``step``
    CPU per robot-period of one agent's period (the compiled step against the scipy
    path), in-process, and their largest difference in ``z``.
``realtime``
    N robot processes (ring with chords, degree 4, law 22, 50 Hz, foh, no configured loss)
    on the realtime clock, each N beside the bare floor of the same pattern
    (:mod:`nhfleet.bench_floor`: one process sends every client one bundle per period, each
    client wakes on it and puts one state). Issue 16's capacity criterion for both
    (``passed``: no sample more than a period late, publish lag p99 <= half a period,
    nothing missing or lost); goal 1 (``goals.realtime_capacity``): the fleet's largest
    passing N >= 0.8 x the floor's, agent CPU per robot-period <= 1.3 x the floor's; and
    N = 100 at 20 Hz passes (``realtime_20hz``). The per-robot goal (CPU <= 0.2 ms, PSS <=
    40 MB) is ``per_robot_passed``.
``lockstep``
    Goal 2: the paper's Case 1 (no delay, >= 20x, command <= 4 s) and Case 2 (tau = 0.5 s,
    rounds of 26 periods, >= 100x), and ring-chords fleets of N robots without delay
    (>= 1x) and with tau = 0.5 s (>= 10x): simulated seconds per wall second from ``go`` to
    the last sample, and the whole command; beside them the floor from the Zenoh round
    trip measured in the same run (a round's simulated time per round trip).
``floor``
    CPU per period of a bare 50 Hz loop doing what an agent does besides its law (sleep to
    the period, take 1 or 4 messages, put one), without and with a Zenoh session: the
    least a robot process of this stack costs, beside the 0.2 ms goal, and the fleet size
    it allows on this machine's cores.
``emulator``
    Deliveries per second at saturation against raw publish/subscribe of the same payload
    through the same router.
``reference``
    The reference solver on sparse random graphs, N = 10 .. 10,000.
``plant``
    ``--model z`` against ``--model plant`` on the paper's cases, and a plant integration
    that never leaves the ``beta`` chart (what a plain adaptive solver achieves).
``scale``
    1,000 robot processes forked from one parent, lockstep (ring with chords, law 31, tau
    0.5 s, 10 s): start-up to every ``init``, x real time, agent PSS, the router's and the
    emulator's memory (:mod:`nhfleet.bench_scale`).

Timings on a shared machine are noisy: read the ratios within one run, not the absolute
figures across runs. ``--quick`` runs a reduced version of every section (< 2 minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import math
import os
import platform
import tempfile
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nhfleet.net.config import flags
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.lockstep import simulate_lockstep
from nhfleet.reference import solve_reference

__all__ = ["run_bench", "run_all", "step_cost", "add_arguments", "run", "SECTIONS"]

#: The sections of ``nhfleet bench``, in the order they run.
SECTIONS = ("step", "floor", "realtime", "lockstep", "emulator", "reference", "plant", "scale")
#: The realtime sweep's period, and the per-robot goals (issue 7).
PERIOD_S = 0.02
GOAL_CPU_MS = 0.2
GOAL_PSS_MB = 40.0

def shipped_config(name: str) -> Path:
    """The paper's scenario ``name`` as shipped (``nhfleet.configs``: a checkout's configs/,
    or the installed package data), whatever the current folder."""
    from importlib import resources

    return Path(str(resources.files("nhfleet.configs") / name))


DEFAULT_CONFIGS = (
    "configs/paper-case1-eq17.toml",
    "configs/paper-case1-eq22.toml",
    "configs/paper-case2-eq31-tau0.5.toml",
    "configs/paper-case2-eq31-tau2.5.toml",
    "configs/case2-eq27-tau0.5.toml",
)


def _timed(fn):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    try:
        out = fn()
    except Exception as exc:  # a failing variant is a measurement, not a crash
        return None, time.perf_counter() - t0, f"{type(exc).__name__}: {str(exc)[:60]}"
    return out, time.perf_counter() - t0, ""


def run_bench(configs: Sequence[str | Path]) -> list[dict[str, object]]:
    """Measure every scenario; return one row per scenario (also printed)."""
    rows = []
    header = (f"{'scenario':28s} {'z [s]':>7s} {'plant [s]':>9s} {'ratio':>6s} "
              f"{'|dz| plant':>11s} {'|dz| beta-only':>15s}")
    print(header)
    print("-" * len(header))
    for path in configs:
        sc = load_scenario(path)
        ref, tz, _ = _timed(lambda sc=sc: solve_reference(sc, "z"))
        plant, tp, _ = _timed(lambda sc=sc: solve_reference(sc, "plant"))
        # chart_delta = 0: the integrator never leaves the beta chart.
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # the failure is the finding
            naive, _, err = _timed(lambda sc=sc: solve_reference(sc, "plant", chart_delta=0.0))
        dz = float(np.abs(plant.z - ref.z).max()) if plant is not None else float("nan")
        dn = f"{np.abs(naive.z - ref.z).max():.2e}" if naive is not None else "failed"
        row = {"scenario": sc.name, "z_s": tz, "plant_s": tp, "dz_plant": dz,
               "dz_beta_only": dn, "beta_only_error": err}
        rows.append(row)
        print(f"{sc.name:28s} {tz:7.2f} {tp:9.2f} {tp / tz:6.1f} {dz:11.2e} {dn:>15s}")
    return rows


def step_cost(config: str | Path, *, hold: str = "foh", duration: float = 2.0,
              period: float = 0.02, steps: Sequence[str] = ("c", "python")) -> dict[str, Any]:
    """CPU time per robot-period of each step implementation on a scenario, in-process.

    The fleet runs under the lockstep rules without a network
    (:func:`nhfleet.net.lockstep.simulate_lockstep`); only :meth:`SampledAgent.step` is
    timed, with :func:`time.process_time`.

    Parameters
    ----------
    config : str or Path
        Scenario file.
    hold : {"foh", "zoh"}
    duration : float
        Simulated seconds per implementation.
    steps : sequence of {"c", "python"}
        Which implementations to measure (an unbuilt ``"c"`` is reported as unavailable).

    Returns
    -------
    dict
        Per implementation: ``median_ms``, ``mean_ms``, ``p90_ms`` (CPU per robot-period),
        ``nfev_per_period``, ``periods``; and ``max_abs_dz`` between the first two
        trajectories.
    """
    from nhfleet.agents.cstep import _IMPORT_ERROR, available

    sc = load_scenario(Path(config))
    sc = dataclasses.replace(sc, duration=duration)
    rc = dataclasses.replace(load_runtime(sc), hold=hold, period_s=period)
    result: dict[str, Any] = {"config": str(config), "hold": hold, "period_s": period}
    trajectories = []
    for name in steps:
        if name == "c" and not available():
            result[name] = {"available": False, "why": _IMPORT_ERROR}
            continue
        # the lockstep rules of the networked fleet, in one process (nhfleet.net.lockstep)
        run = simulate_lockstep(sc, rc, step=name)
        ms = 1e3 * np.asarray(run.step_cpu_s)
        result[name] = {"available": True, "median_ms": float(np.median(ms)),
                        "mean_ms": float(ms.mean()), "p90_ms": float(np.percentile(ms, 90)),
                        "nfev_per_period": run.nfev / max(ms.size, 1), "periods": int(ms.size)}
        trajectories.append(run.z)
    if len(trajectories) >= 2:
        result["max_abs_dz"] = float(np.abs(trajectories[0] - trajectories[1]).max())
    return result


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:  # the module has no __version__; the distribution says which Zenoh ran
        zv = importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:
        zv = ""
    return {"cpus": os.cpu_count(), "cpu_model": model, "python": platform.python_version(),
            "platform": platform.platform(), "zenoh": zv,
            "memory_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
                               / 2**30, 1) if hasattr(os, "sysconf") else None}


def _fleet_config(tmp: Path, robots: int, duration: float, **kw: Any) -> Path:
    from nhfleet.generate import generate

    path = tmp / f"ring-chords-{robots}.toml"
    law = kw.pop("law", 22)
    if law == 31 and robots < 6:  # a bidirectional ring with chords needs N >= 6
        graph = {"graph": "ring"}
    else:  # degree 4, or N - 1 where a directed ring with chords cannot have 4 (N = 4)
        graph = {"graph": "ring-chords", "degree": min(4, robots - 1)}
    path.write_text(generate(robots=robots, **graph, law=law, duration=duration, seed=1,
                             **kw))
    return path


#: A realtime run whose samples are more than a period late this often is overloaded: the
#: sweep goes no further (a larger fleet on the same cores only falls further behind).
OVERLOADED_LATE_FRACTION = 0.1
#: Issue 16, goal 1: the fleet's largest passing N against the floor's, and its CPU.
GOAL_CAPACITY_RATIO = 0.8
GOAL_CPU_RATIO = 1.3


def _fleet_row(n: int, duration: float, period: float, tmp: Path) -> dict[str, Any]:
    """One realtime fleet run of ``n`` robots at ``period`` and its issue-16 verdict."""
    from nhfleet.bench_fleet import fleet_run
    from nhfleet.bench_floor import floor_passes

    cfg = _fleet_config(tmp, n, duration)
    r = fleet_run(cfg, tmp / f"rt-{n}-{period:g}", "--clock", "realtime", "--period",
                  str(period), timeout=120 + 3 * duration + n)
    row = {"n": n, "period_s": period, "duration_s": duration, **{k: r.get(k) for k in (
        "publish_lag_p99_ms", "max_publish_lag_ms", "late_periods", "missing", "lost",
        "cpu_ms_per_robot_period", "agent_pss_mb", "agent_rss_mb",
        "delivery_error_p99_ms", "startup_s", "command_wall_s", "returncode",
        "cpu_ms_per_robot_period_by_role", "machine_busy_share",
        "agent_cpu_us_per_period_by_phase")}}
    row["passed"] = bool(r.get("returncode") == 0 and floor_passes(row, period))
    row["per_robot_passed"] = bool(_le(r.get("cpu_ms_per_robot_period"), GOAL_CPU_MS)
                                   and _le(r.get("agent_pss_mb"), GOAL_PSS_MB))
    return row


def _overloaded(row: dict[str, Any], period: float) -> bool:
    samples = row["n"] * (round(row["duration_s"] / period) + 1)
    late = row.get("late_periods")
    return not isinstance(late, int) or late > OVERLOADED_LATE_FRACTION * samples


def realtime_section(sizes: Sequence[int], duration: float, tmp: Path,
                     say: Any = print, period: float = PERIOD_S) -> list[dict[str, Any]]:
    """Realtime fleets of ``sizes`` robots, each beside the bare floor of the same N.

    The floor (:func:`nhfleet.bench_floor.bundle_floor`) is the fleet's message pattern
    without the fleet: one process sends every client a bundle before each period boundary,
    each client wakes on it and puts one state. Both are judged by issue 16's capacity
    criterion (``passed``: no sample more than a period late, publish lag p99 <= half a
    period, nothing missing or lost); the per-robot goal (CPU, PSS) apart. The sweep goes on
    while either keeps up with the wall clock (at most :data:`OVERLOADED_LATE_FRACTION` of
    its samples a period late); :func:`capacity_goal` compares the largest passing N.
    """
    from nhfleet.bench_floor import bundle_floor, floor_passes

    rows = []
    say(f"realtime: ring with chords, degree 4, law 22, {1 / period:.0f} Hz, foh, "
        f"{duration:g} s, each fleet beside the bare floor of the same N (one bundle in, "
        f"one state out); passes: none a period late, lag p99 <= {500 * period:g} ms, "
        "nothing missing or lost")
    say(f"{'N':>5s} | {'fleet: lag p99':>14s} {'late':>6s} {'miss':>6s} {'lost':>5s} "
        f"{'CPU ms':>7s} {'PSS MB':>6s} {'pass':>5s} | {'floor: lag p99':>14s} {'late':>6s} "
        f"{'miss':>6s} {'CPU ms':>7s} {'pass':>5s} | {'CPU x floor':>11s}")
    fleet_over = floor_over = False
    for n in sizes:
        fl = bundle_floor(n, duration, period, tmp=Path(tempfile.mkdtemp(dir=tmp)))
        fl["passed"] = fl.get("returncode") == 0 and floor_passes(fl, period)
        row = _fleet_row(n, duration, period, tmp) if not fleet_over else {
            "n": n, "period_s": period, "duration_s": duration, "skipped": "overloaded",
            "passed": False, "per_robot_passed": False}
        row["floor"] = fl
        cpu, fcpu = row.get("cpu_ms_per_robot_period"), fl.get("cpu_ms_per_robot_period")
        row["cpu_vs_floor"] = cpu / fcpu if _ge(cpu, 0) and _ge(fcpu, 1e-9) else None
        rows.append(row)
        say(f"{n:5d} | {_f(row.get('publish_lag_p99_ms'), 14, 2)} "
            f"{_f(row.get('late_periods'), 6, 0)} {_f(row.get('missing'), 6, 0)} "
            f"{_f(row.get('lost'), 5, 0)} {_f(cpu, 7, 3)} {_f(row.get('agent_pss_mb'), 6, 1)} "
            f"{row['passed']!s:>5s} | {_f(fl.get('publish_lag_p99_ms'), 14, 2)} "
            f"{_f(fl.get('late_periods'), 6, 0)} {_f(fl.get('missing'), 6, 0)} "
            f"{_f(fcpu, 7, 3)} {fl['passed']!s:>5s} | {_f(row['cpu_vs_floor'], 11, 2)}")
        if "skipped" not in row:
            say(f"      | where the CPU went, us per robot-period: {cpu_split(row)}")
        fleet_over = fleet_over or "skipped" in row or _overloaded(row, period)
        floor_over = floor_over or _overloaded(fl, period)
        if fleet_over and floor_over:
            break
    return rows


def capacity_goal(rows: Sequence[dict[str, Any]], say: Any = print) -> dict[str, Any]:
    """Goal 1 of issue 16 from a sweep: the fleet's largest passing N >= 0.8 x the floor's,
    and the agents' CPU per robot-period within 1.3 x the floor clients' (at the largest N
    both ran)."""
    fleet = [r["n"] for r in rows if r.get("passed")]
    floor = [r["n"] for r in rows if r.get("floor", {}).get("passed")]
    nf, nb = (max(fleet) if fleet else 0), (max(floor) if floor else 0)
    ratios = [r["cpu_vs_floor"] for r in rows if isinstance(r.get("cpu_vs_floor"), float)]
    cpu_ratio = ratios[-1] if ratios else None
    out = {"largest_n_fleet": nf, "largest_n_floor": nb,
           "ratio": nf / nb if nb else None, "goal_ratio": GOAL_CAPACITY_RATIO,
           "cpu_vs_floor": cpu_ratio, "goal_cpu_vs_floor": GOAL_CPU_RATIO,
           "sizes": [r["n"] for r in rows]}
    out["passed"] = bool(nb and nf >= GOAL_CAPACITY_RATIO * nb
                         and _le(cpu_ratio, GOAL_CPU_RATIO))
    say(f"  largest N passing: fleet {nf}, floor {nb} (ratio "
        f"{_f(out['ratio'], 0, 2).strip()}, goal >= {GOAL_CAPACITY_RATIO}); agent CPU per "
        f"robot-period {_f(cpu_ratio, 0, 2).strip()} x the floor's (goal <= "
        f"{GOAL_CPU_RATIO}); passed: {out['passed']}")
    return out


def cpu_split(row: dict[str, Any]) -> str:
    """A run's CPU per robot-period by process role, as one line of text."""
    by = row.get("cpu_ms_per_robot_period_by_role")
    if not by:
        return "not measured"
    roles = ["agent", "emulator", "recorder", "router"]
    parts = [f"{r} {1e3 * by[r]:.1f}" for r in roles if r in by]
    rest = sum(v for r, v in by.items() if r not in roles)
    busy = row.get("machine_busy_share")
    phases = row.get("agent_cpu_us_per_period_by_phase")
    agent = "" if not phases else ("; an agent's: " + ", ".join(
        f"{k} {v:.1f}" for k, v in phases.items()))
    return (", ".join(parts) + f", rest {1e3 * rest:.1f}; total "
            f"{1e3 * sum(by.values()):.1f} us; machine "
            + ("?" if busy is None else f"{100 * busy:.0f} % busy") + agent)


def lockstep_section(tmp: Path, quick: bool, big: int, say: Any = print
                     ) -> dict[str, Any]:
    """Lockstep speed (issue 16, goal 2) beside the Zenoh round trip of the same run.

    The floors of each case, ``L h`` simulated seconds per grant (``L`` periods a round: 1
    without delay, ``floor(D / h) + 1`` with a lookahead ``D``): per Zenoh round trip
    (``floor_speedup``), and per grant of ``N`` bare robot processes in the same pattern
    (``hub_floor_speedup``, :func:`nhfleet.bench_fleet.lockstep_floor`: what the machine
    allows that many processes, before any law or bookkeeping).
    Paper Case 1 (no delay) >= 20x with the whole command <= 4 s, Case 2 (tau = 0.5 s)
    >= 100x, ring-chords N = ``big`` zero delay >= 1x and tau = 0.5 s >= 10x.
    """
    from nhfleet.bench_fleet import fleet_run, lockstep_floor, zenoh_round_trip

    floor = zenoh_round_trip(500 if quick else 2000)
    rtt = floor.get("rtt_p50_ms")
    # the pattern itself with bare robot processes, at each size: one grant's wall time
    hubs = {n: lockstep_floor(n, grants=60 if quick else (300 if n <= 8 else 100))
            for n in sorted({4, big})}
    paper = [("paper-case1-eq22", shipped_config("paper-case1-eq22.toml"), 4, 30.0, 0.0,
              20.0, 4.0),
             ("paper-case2-eq31-tau0.5", shipped_config("paper-case2-eq31-tau0.5.toml"), 4,
              30.0, 0.5, 100.0, None)]
    dur = 2.0 if quick else 10.0
    fleets = [(f"ring-chords-{big}", None, big, dur, 0.0, 1.0, None),
              (f"ring-chords-{big}-tau0.5", None, big, dur, 0.5, 10.0, None)]
    runs = []
    for name, cfg, n, duration, tau, goal, command_goal in [*paper, *fleets]:
        sim = 10.0 if quick and cfg is not None else duration
        if cfg is None:
            cfg = _fleet_config(tmp, n, duration, **({"law": 31, "delay": tau} if tau else {}))
        args = ["--duration", "10"] if quick and n == 4 else []
        r = fleet_run(cfg, tmp / f"ls-{name}", *args, timeout=900)
        per_round = (math.floor(tau / PERIOD_S + 1e-9) + 1) * PERIOD_S
        floor_x = None if not rtt else per_round / (rtt * 1e-3)
        grant_wall = hubs[n].get("grant_wall_s")
        hub_x = per_round / grant_wall if grant_wall else None
        ok = r.get("returncode") == 0 and _ge(r.get("speedup"), goal) and (
            command_goal is None or _le(r.get("command_wall_s"), command_goal))
        runs.append({"case": name, "n": n, "duration_s": sim, "tau_s": tau,
                     "speedup": r.get("speedup"), "goal_speedup": goal,
                     "floor_speedup": floor_x, "hub_floor_speedup": hub_x,
                     "command_wall_s": r.get("command_wall_s"),
                     "goal_command_s": command_goal, "passed": bool(ok),
                     "cpu_ms_per_robot_period_by_role":
                         r.get("cpu_ms_per_robot_period_by_role"),
                     "machine_busy_share": r.get("machine_busy_share"),
                     "agent_cpu_us_per_period_by_phase":
                         r.get("agent_cpu_us_per_period_by_phase")})
    say(f"lockstep: Zenoh round trip p50 {_f(rtt, 0, 3).strip()} ms, p99 "
        f"{_f(floor.get('rtt_p99_ms'), 0, 3).strip()} ms (a grant costs at least one; the "
        "floor: a round's simulated time per round trip)")
    say("lockstep: bare robot processes in the same pattern (one bundle in, one reply "
        "out, through the router; no law, emulator or recorder): "
        + ", ".join(f"N = {n}: {_f(h.get('grant_wall_s'), 0, 4).strip()} s a grant"
                    for n, h in hubs.items())
        + " (hub floor: a round's simulated time per grant)")
    say(f"{'case':28s} {'N':>4s} {'x real time':>11s} {'goal':>5s} {'floor':>6s} "
        f"{'hub floor':>9s} {'command s':>9s} {'passed':>6s}")
    for x in runs:
        say(f"{x['case']:28s} {x['n']:4d} {_f(x['speedup'], 11, 1)} "
            f"{_f(x.get('goal_speedup'), 5, 0)} {_f(x.get('floor_speedup'), 6, 0)} "
            f"{_f(x.get('hub_floor_speedup'), 9, 1)} "
            f"{_f(x['command_wall_s'], 9, 1)} {x['passed']!s:>6s}")
    say("lockstep: where the CPU went from go to the last sample, us per robot-period "
        "(every robot's agent, the emulator, the recorder, the router), the share of "
        "the machine busy (any process), and an agent's own split (its main thread taking "
        "the bundles, integrating, putting the samples; the rest of its CPU):")
    for x in runs:
        say(f"  {x['case']:28s} {cpu_split(x)}")
    return {"zenoh_rtt": floor, "hub_floor": {str(n): h for n, h in hubs.items()},
            "runs": runs}


def floor_section(quick: bool, say: Any = print) -> dict[str, Any]:
    """The messaging floor of one robot process (see :func:`messaging_floor`)."""
    from nhfleet.bench_fleet import messaging_floor

    r = messaging_floor(seconds=2.0 if quick else 15.0)
    cores = os.cpu_count() or 1
    say("floor: CPU per 20 ms period of a bare robot-like process (no law); goal of a "
        "whole agent <= 0.2 ms")
    for name in ("sleep_only", "fan_in_1", "fan_in_4"):
        x = r.get(name, {})
        say(f"  {name:12s} {_f(x.get('cpu_ms_per_period'), 7, 3)} ms "
            f"({x.get('received', 0)} messages taken)")
    floor = r.get("fan_in_4", {}).get("cpu_ms_per_period")
    if isinstance(floor, float) and floor > 0:
        # robots whose floors alone fill every core (no law, emulator, router, recorder)
        r["robots_per_machine_at_floor"] = int(cores * r["period_s"] * 1e3 / floor)
        say(f"  at this floor, {cores} cores carry at most "
            f"{r['robots_per_machine_at_floor']} robot processes at 50 Hz, before the law, "
            "the emulator, the router and the recorder")
    r["goal_ms"] = 0.2
    r["passed"] = _le(floor, 0.2)
    return r


def emulator_section(quick: bool, say: Any = print) -> dict[str, Any]:
    """The emulator's saturation throughput beside raw pub/sub (same router, payload)."""
    from nhfleet.bench_fleet import emulator_saturation

    r = emulator_saturation(robots=16, seconds=2.0 if quick else 5.0)
    ratio = r.get("ratio")
    r["goal_ratio"] = 0.5
    r["passed"] = _ge(ratio, 0.5)
    say(f"emulator: {_f(r.get('emulator_deliveries_per_s'), 0, 0).strip()} deliveries/s at "
        f"saturation; raw pub/sub {_f(r.get('raw_msgs_per_s'), 0, 0).strip()} msg/s; ratio "
        f"{_f(ratio, 0, 2).strip()} (goal >= 0.5)")
    return r


def reference_section(quick: bool, say: Any = print) -> list[dict[str, Any]]:
    """The reference solver at scale (sparse graphs): N = 10 .. 10,000, laws 22 and 31."""
    from nhfleet.bench_reference import bench_reference

    say("reference: random graphs of mean degree 4, 30 s simulated (quick: shorter), "
        "model z; goal <= 30 s wall each")
    return bench_reference(quick=quick, echo=say is not None)


def run_all(quick: bool = False, sections: Sequence[str] = SECTIONS,
            sizes: Sequence[int] | None = None, duration: float | None = None,
            lockstep_n: int | None = None, say: Any = print) -> dict[str, Any]:
    """Run the chosen sections; return the JSON document of ``nhfleet bench --json``."""
    out: dict[str, Any] = {"machine": machine(), "quick": quick}
    tmp = Path(tempfile.mkdtemp(prefix="nhfleet-bench-"))
    if "step" in sections:
        out["step"] = []
        say("step: CPU per robot-period of SampledAgent.step (compiled vs scipy path)")
        for name in ("paper-case1-eq22", "paper-case2-eq31-tau0.5"):
            r = step_cost(shipped_config(f"{name}.toml"),
                          duration=1.0 if quick else 4.0)
            out["step"].append(r)
            c, p = r.get("c", {}), r.get("python", {})
            say(f"  {name:28s} compiled {_f(c.get('median_ms'), 7, 4)} ms, scipy "
                f"{_f(p.get('median_ms'), 7, 3)} ms, |dz| {r.get('max_abs_dz', float('nan')):.1e}")
    if "floor" in sections:
        out["floor"] = floor_section(quick, say)
    if "realtime" in sections:
        sz = sizes or ((4, 16) if quick else (8, 16, 24, 32, 40, 48, 64))
        dur = duration or (5.0 if quick else 60.0)
        out["realtime"] = realtime_section(sz, dur, tmp, say)
        goals = out.setdefault("goals", {})
        goals["realtime_capacity"] = capacity_goal(out["realtime"], say)
        # N = 100 at 20 Hz must pass too (beside its floor)
        n20 = min(sz) if quick else 100
        row = realtime_section([n20], dur, tmp, say, period=0.05)[0]
        out["realtime_20hz"] = row
        goals["realtime_100_at_20hz"] = {"n": n20, "passed": row["passed"],
                                         "floor_passed": row["floor"]["passed"]}
    if "lockstep" in sections:
        out["lockstep"] = lockstep_section(tmp, quick, lockstep_n or (16 if quick else 100),
                                           say)
        out.setdefault("goals", {})["lockstep"] = {
            r["case"]: {k: r[k] for k in ("speedup", "goal_speedup", "floor_speedup",
                                          "command_wall_s", "goal_command_s", "passed")}
            for r in out["lockstep"]["runs"]}
    if "emulator" in sections:
        out["emulator"] = emulator_section(quick, say)
    if "reference" in sections:
        out["reference"] = reference_section(quick, say)
    if "plant" in sections:
        configs = DEFAULT_CONFIGS[:2] if quick else DEFAULT_CONFIGS
        out["plant"] = run_bench([shipped_config(Path(c).name) for c in configs])
    if "scale" in sections:
        from nhfleet.bench_scale import scale_section

        out["scale"] = scale_section(quick, say=say)
    return out


def _le(x: Any, bound: float) -> bool:
    return isinstance(x, int | float) and x <= bound


def _ge(x: Any, bound: float) -> bool:
    return isinstance(x, int | float) and x >= bound


def _f(x: Any, width: int, digits: int) -> str:
    if not isinstance(x, int | float):
        return f"{'-':>{width}s}"
    return f"{x:{width}.{digits}f}"




def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI arguments of ``nhfleet bench``."""
    p.add_argument("configs", nargs="*", default=None,
                   help="only the plant section, on these scenario files")
    p.add_argument("--quick", action="store_true", help="a reduced run of every section")
    p.add_argument("--json", default=None, metavar="FILE", type=flags.out_file(),
                   help="write every figure as JSON")
    p.add_argument("--sections", default=",".join(SECTIONS),
                   help=f"comma-separated subset of {','.join(SECTIONS)}")
    p.add_argument("--sizes", default=None, type=flags.int_list(2),
                   help="realtime sweep, e.g. 4,16,100")
    p.add_argument("--duration", type=flags.positive, default=None,
                   help="simulated seconds of each realtime run (default 60, quick 5)")
    p.add_argument("--lockstep-n", type=flags.integer(2), default=None,
                   help="robots of the large lockstep fleet (default 100, quick 16)")


def run(args: argparse.Namespace) -> int:
    """Run ``nhfleet bench``."""
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise SystemExit(f"nhfleet bench: unknown --sections {unknown}; known: {SECTIONS}")
    if args.configs:
        run_bench(args.configs)
        return 0
    doc = run_all(args.quick, sections, args.sizes, args.duration, args.lockstep_n)
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
