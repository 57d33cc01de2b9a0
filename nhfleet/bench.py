"""``nhfleet bench``: every performance figure of the project, measured side by side.

Sections (each with its goal or baseline beside it; ``--json FILE`` writes them all):

``step``
    CPU per robot-period of one agent's period (the compiled step against the scipy
    path), in-process, and their largest difference in ``z``.
``realtime``
    N robot processes (ring with chords, degree 4, law 22, 50 Hz, foh, no configured loss)
    on the realtime clock: publish lag p99 (goal <= 10 % of the period), missing samples and
    lost messages (goal 0), emulator delivery error p99 (goal <= 1 ms): the capacity goal,
    ``passed``; CPU per robot-period (goal <= 0.2 ms) and agent PSS (goal <= 40 MB): the
    per-robot goal, ``per_robot_passed``; start-up time. The sweep goes on while the fleet
    keeps up with the wall clock and names the largest N meeting the capacity goal.
``lockstep``
    The paper's Case 1 (no delay) and Case 2 (tau = 0.5 s, lookahead), and an N-robot fleet,
    on the lockstep clock: simulated seconds per wall second from ``go`` to the last
    sample, and the whole command; beside them the Zenoh round trip measured in the same
    run, the floor of a barrier per period.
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

Timings on a shared machine are noisy: read the ratios within one run, not the absolute
figures across runs. ``--quick`` runs a reduced version of every section (< 2 minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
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
SECTIONS = ("step", "floor", "realtime", "lockstep", "emulator", "reference", "plant")
#: Realtime capacity goals (issue: 100 robot processes at 50 Hz on 2 cores).
PERIOD_S = 0.02
GOAL_LAG_P99_MS = 0.1 * PERIOD_S * 1e3
GOAL_CPU_MS = 0.2
GOAL_PSS_MB = 40.0
GOAL_DELIVERY_P99_MS = 1.0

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
    # degree 4, or N - 1 where a directed ring with chords cannot have 4 (N = 4)
    path.write_text(generate(robots=robots, graph="ring-chords", degree=min(4, robots - 1),
                             law=22, duration=duration, seed=1, **kw))
    return path


#: A realtime run whose samples are more than a period late this often is overloaded: the
#: sweep goes no further (a larger fleet on the same cores only falls further behind).
OVERLOADED_LATE_FRACTION = 0.1


def realtime_section(sizes: Sequence[int], duration: float, tmp: Path,
                     say: Any = print) -> list[dict[str, Any]]:
    """Realtime runs of ``sizes`` robots, until one is overloaded.

    Each row says whether it meets the capacity goal (``passed``: lag p99, nothing
    missing or lost, delivery error p99) and, apart, the per-robot goal
    (``per_robot_passed``: CPU per robot-period, agent PSS); the sweep goes on past a
    failed goal while the fleet keeps up with the wall clock (at most
    :data:`OVERLOADED_LATE_FRACTION` of its samples a period late), so the table shows
    how the figures grow with N up to where the machine runs out.
    """
    from nhfleet.bench_fleet import fleet_run

    rows = []
    say(f"realtime: ring with chords, degree 4, law 22, {1 / PERIOD_S:.0f} Hz, foh, "
        f"{duration:g} s; capacity goal: lag p99 <= {GOAL_LAG_P99_MS:g} ms, nothing missing "
        f"or lost, delivery p99 <= {GOAL_DELIVERY_P99_MS:g} ms; per robot: CPU <= "
        f"{GOAL_CPU_MS} ms per robot-period, PSS <= {GOAL_PSS_MB:g} MB")
    say(f"{'N':>5s} {'lag p99 ms':>10s} {'late':>6s} {'missing':>8s} {'lost':>5s} "
        f"{'CPU ms':>7s} {'PSS MB':>7s} {'deliv p99 ms':>12s} {'start s':>7s} "
        f"{'passed':>6s} {'per robot':>9s}")
    for n in sizes:
        cfg = _fleet_config(tmp, n, duration)
        r = fleet_run(cfg, tmp / f"rt-{n}", "--clock", "realtime",
                      timeout=120 + 3 * duration + n)
        passed = (r.get("returncode") == 0 and r.get("missing") == 0 and r.get("lost") == 0
                  and _le(r.get("publish_lag_p99_ms"), GOAL_LAG_P99_MS)
                  and _le(r.get("delivery_error_p99_ms"), GOAL_DELIVERY_P99_MS))
        per_robot = (_le(r.get("cpu_ms_per_robot_period"), GOAL_CPU_MS)
                     and _le(r.get("agent_pss_mb"), GOAL_PSS_MB))
        row = {"n": n, "duration_s": duration, **{k: r.get(k) for k in (
            "publish_lag_p99_ms", "max_publish_lag_ms", "late_periods", "missing", "lost",
            "cpu_ms_per_robot_period", "agent_pss_mb", "agent_rss_mb",
            "delivery_error_p99_ms", "startup_s", "command_wall_s")}, "passed": bool(passed),
            "per_robot_passed": bool(per_robot)}
        rows.append(row)
        say(f"{n:5d} {_f(row['publish_lag_p99_ms'], 10, 2)} {_f(row['late_periods'], 6, 0)} "
            f"{_f(row['missing'], 8, 0)} {_f(row['lost'], 5, 0)} "
            f"{_f(row['cpu_ms_per_robot_period'], 7, 3)} {_f(row['agent_pss_mb'], 7, 1)} "
            f"{_f(row['delivery_error_p99_ms'], 12, 2)} {_f(row['startup_s'], 7, 1)} "
            f"{row['passed']!s:>6s} {row['per_robot_passed']!s:>9s}")
        samples = n * (round(duration / PERIOD_S) + 1)
        late = row["late_periods"]
        if r.get("returncode") != 0 or not isinstance(late, int) or \
                late > OVERLOADED_LATE_FRACTION * samples:
            break
    passing = [row["n"] for row in rows if row["passed"]]
    say(f"  largest N meeting the capacity goal: {max(passing) if passing else 'none'}; "
        f"the sweep ends at the first fleet more than {OVERLOADED_LATE_FRACTION:.0%} late")
    return rows


def lockstep_section(tmp: Path, quick: bool, big: int, say: Any = print
                     ) -> dict[str, Any]:
    """Lockstep speed on the paper's cases and an N-robot fleet, beside the Zenoh floor."""
    from nhfleet.bench_fleet import fleet_run, zenoh_round_trip

    floor = zenoh_round_trip(500 if quick else 2000)
    rtt = floor.get("rtt_p50_ms")
    runs = []
    cases = [("paper-case1-eq22", 30.0, 30.0), ("paper-case2-eq31-tau0.5", 30.0, 100.0)]
    for name, duration, goal in cases:
        cfg = shipped_config(f"{name}.toml")
        args = ["--duration", "10"] if quick else []
        r = fleet_run(cfg, tmp / f"ls-{name}", *args)
        sim = 10.0 if quick else duration
        floor_x = None if not rtt else sim / (sim / PERIOD_S * rtt * 1e-3)
        runs.append({"case": name, "n": 4, "duration_s": sim, "speedup": r.get("speedup"),
                     "goal_speedup": goal, "floor_speedup": floor_x,
                     "command_wall_s": r.get("command_wall_s"),
                     "passed": _ge(r.get("speedup"), goal) and r.get("returncode") == 0})
    cfg = _fleet_config(tmp, big, 2.0 if quick else 10.0)
    r = fleet_run(cfg, tmp / f"ls-{big}", timeout=600)
    runs.append({"case": f"ring-chords-{big}", "n": big, "duration_s": 2.0 if quick else 10.0,
                 "speedup": r.get("speedup"), "goal_speedup": 5.0 if big >= 100 else None,
                 "command_wall_s": r.get("command_wall_s"),
                 "passed": r.get("returncode") == 0 and (big < 100 or _ge(r.get("speedup"),
                                                                         5.0))})
    say(f"lockstep: Zenoh round trip p50 {_f(rtt, 0, 3).strip()} ms, p99 "
        f"{_f(floor.get('rtt_p99_ms'), 0, 3).strip()} ms (a barrier per period costs one)")
    say(f"{'case':28s} {'N':>4s} {'x real time':>11s} {'goal':>5s} {'floor':>6s} "
        f"{'command s':>9s}")
    for x in runs:
        say(f"{x['case']:28s} {x['n']:4d} {_f(x['speedup'], 11, 1)} "
            f"{_f(x.get('goal_speedup'), 5, 0)} {_f(x.get('floor_speedup'), 6, 0)} "
            f"{_f(x['command_wall_s'], 9, 1)}")
    return {"zenoh_rtt": floor, "runs": runs}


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
        sz = sizes or ((4, 16) if quick else (4, 16, 32, 64, 100, 128, 200))
        out["realtime"] = realtime_section(sz, duration or (5.0 if quick else 60.0), tmp, say)
    if "lockstep" in sections:
        out["lockstep"] = lockstep_section(tmp, quick, lockstep_n or (16 if quick else 100),
                                           say)
    if "emulator" in sections:
        out["emulator"] = emulator_section(quick, say)
    if "reference" in sections:
        out["reference"] = reference_section(quick, say)
    if "plant" in sections:
        configs = DEFAULT_CONFIGS[:2] if quick else DEFAULT_CONFIGS
        out["plant"] = run_bench([shipped_config(Path(c).name) for c in configs])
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
