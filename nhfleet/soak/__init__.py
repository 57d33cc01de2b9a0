"""``nhfleet soak CONFIG --minutes M``: a long realtime run under faults, with a report and
a verdict.

The fleet of ``CONFIG`` runs on the realtime clock for ``M`` minutes under loss, jitter and
link flaps (outages of random links, on and off), with ``--restart``. Every ``--kill-every``
seconds a robot process is killed (``kill -9``), and the router, the emulator and the
recorder once each (``--kill-router``, ``--kill-emulator``, ``--kill-recorder``: seconds into
the soak, by default at a quarter, a half and three quarters of it; 0: never); the launcher
restarts each (:mod:`nhfleet.soak.kills`). The soak samples every fleet process's CPU time
and memory (RSS, PSS) from ``/proc`` every few seconds.

Its report (``DIR/soak.json``, and tables on stdout) lists each kill with its time, the
restart, the gap it left in the recording; the run's messages, drops, lost robots,
malformed counts; CPU and memory per process and per kind of process; and a verdict
(:mod:`nhfleet.soak.verdict`): exit 0 only if every kill was taken, no sample is missing
outside the gaps the kills and the router's outage explain, every robot's last sample is
in, no error was logged, no process was left behind and no process's memory grew.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import sys
import tomllib
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from nhfleet.bench_fleet import _free_port
from nhfleet.net.config import flags
from nhfleet.procfs import kind_table, process_table
from nhfleet.soak import verdict
from nhfleet.soak.kills import SERVICES, WARMUP_S, Kill, plan_kills, service_times
from nhfleet.soak.report import print_report
from nhfleet.soak.runner import Watch

__all__ = ["add_arguments", "run", "soak_config", "process_table", "WARMUP_S",
           "recorder_bytes_per_sample", "judge"]


def soak_config(data: dict[str, Any], minutes: float, loss: float, jitter_s: float,
                flaps: int, seed: int) -> dict[str, Any]:
    """The scenario with the soak's duration, realtime clock, loss, jitter and link flaps."""
    from nhfleet.net.config.runtime import link_arrays
    from nhfleet.net.config.scenario import parse_scenario

    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    duration = round(minutes * 60.0 / 0.02) * 0.02
    out.setdefault("scenario", {})["duration_s"] = duration
    out.setdefault("runtime", {})["clock"] = "realtime"
    out.setdefault("faults", {}).setdefault("lost_timeout_s", 8.0)
    net = out.setdefault("network", {})
    net["loss_probability"] = loss
    net["jitter_s"] = jitter_s
    sc = parse_scenario(out, allow_unproven=True)
    li, lj, _ = link_arrays(sc.law)
    rng = random.Random(seed)
    outages = []
    for _ in range(flaps):
        k = rng.randrange(li.size)
        start = rng.uniform(1.0, max(1.5, duration - 2.0))
        outages.append({"sender": int(lj[k]) + 1, "receiver": int(li[k]) + 1,
                        "start_s": round(start, 3),
                        "end_s": round(min(duration, start + rng.uniform(0.2, 2.0)), 3)})
    net["outages"] = outages
    return out



def recorder_bytes_per_sample(scenario: Any, rc: Any) -> float:
    """Bytes the recorder's arrays hold per sample (one robot, one period): the bound on
    what it may grow by per sample filed (:mod:`nhfleet.soak.verdict`). Measured on a
    recording of one period of the same fleet, so that it follows the recorder's layout."""
    from nhfleet.recorder.collector import Recording

    rec = Recording(dataclasses.replace(scenario, duration=rc.period_s), rc)
    shape = (rec.K + 1, rec.n)
    arrays = [a for a in vars(rec).values() if isinstance(a, np.ndarray) and a.shape[:2] == shape]
    return sum(a.nbytes for a in arrays) / (shape[0] * shape[1])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet soak``."""
    parser.add_argument("config", help="scenario TOML file")
    parser.add_argument("--minutes", type=flags.positive, required=True,
                        help="how long to run")
    parser.add_argument("--out", default=None, metavar="DIR", type=flags.out_dir,
                        help="run directory (default runs/soak-<name>)")
    parser.add_argument("--loss", type=flags.fraction, default=0.2,
                        help="loss probability (0.2)")
    parser.add_argument("--jitter", type=flags.nonneg, default=0.002, metavar="S",
                        help="delay jitter, s (0.002)")
    parser.add_argument("--flaps", type=flags.integer(0), default=20,
                        help="random link outages (20)")
    parser.add_argument("--kill-every", type=flags.nonneg, default=30.0, metavar="S",
                        help="kill -9 a robot process every S seconds after a 10 s warm-up "
                             "(30; 0: never)")
    group = parser.add_argument_group(
        "service kills", "The router, the emulator and the recorder are each killed once "
        "(kill -9; the launcher restarts them), at least 5 s apart, after the 10 s warm-up "
        "and at least 10 s before the end; each kill, a robot's too, waits until the fleet "
        "took the one before (the process back in it).")
    for name in SERVICES:
        share = {"router": "1/4", "emulator": "1/2", "recorder": "3/4"}[name]
        group.add_argument(f"--kill-{name}", type=flags.nonneg, default=None, metavar="S",
                           help=f"kill the {name} S seconds into the soak (default {share} of "
                                "it; 0: never)")
    parser.add_argument("--seed", type=flags.integer(0), default=1,
                        help="seed of the link flaps and of the robots killed (1)")


def run(args: argparse.Namespace) -> int:
    """Run the soak; return 0 if its verdict holds, 1 if not."""
    from nhfleet.net.config.preflight import check_run
    from nhfleet.net.config.runtime import load_runtime
    from nhfleet.net.config.scenario import load_scenario, resolve_scenario_path

    soak_s = args.minutes * 60.0
    services = service_times(soak_s, {s: getattr(args, f"kill_{s}") for s in SERVICES})
    base = load_scenario(args.config)
    check_run(base, load_runtime(base))  # the file as given: its own fields named in it
    data = tomllib.loads(resolve_scenario_path(args.config).read_text())
    out = Path(args.out or f"runs/soak-{base.name}")
    out.mkdir(parents=True, exist_ok=True)
    cfg = out / "soak.toml"
    cfg.write_text(tomli_w.dumps(soak_config(data, args.minutes, args.loss, args.jitter,
                                             args.flaps, args.seed)))
    # what was written must pass what `nhfleet run` checks, before anything starts
    written = load_scenario(cfg)
    rc = load_runtime(written)
    check_run(written, rc)
    port, prefix = _free_port(), f"nhsoak/{uuid.uuid4().hex[:8]}"
    cmd = [sys.executable, "-m", "nhfleet", "run", str(cfg), "--out", str(out / "run"),
           "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--restart", "--force",
           "--progress-interval", "30"]
    plan = plan_kills(soak_s, args.kill_every, services)
    watch = Watch(cmd, (prefix, f"127.0.0.1:{port}"), written.n, out / "run" / "logs", plan,
                  soak_s, args.seed)
    code = watch.run()
    summary_path = out / "run" / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    report = judge(summary, watch, code, args.minutes, written.n,
                   recorder_bytes_per_sample(written, rc),
                   written.n * rc.time_scale / rc.period_s)
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    print_report(report)
    print(f"wrote {out / 'soak.json'}")
    return 0 if report["verdict"]["ok"] else 1


def _run_failures(code: int, summary: dict[str, Any], output: list[str]) -> list[str]:
    """Why the run itself did not end as a soak's run should, if it did not.

    Exit 1 with every robot's last sample in is the launcher's answer to samples missing
    (the kills' gaps: it cannot tell them from others); the soak judges those itself.
    """
    rec = summary.get("recording") or {}
    net = summary.get("network") or {}
    out = []
    if not summary:
        return [f"the run wrote no summary (exit {code})"]
    stopped = [ln for ln in output if "stopping the fleet" in ln or "interrupted" in ln]
    if stopped:
        out.append(f"the run was stopped early: {stopped[0]}")
    if code not in (0, 1) or (code == 1 and not rec.get("missing_samples")):
        out.append(f"nhfleet run exited with code {code}")
    if rec.get("t_last_complete_s") != rec.get("t_scheduled_end_s"):
        out.append(f"not every robot's last sample is in (last complete t = "
                   f"{rec.get('t_last_complete_s')} s of {rec.get('t_scheduled_end_s')} s)")
    if net.get("final") is not True:
        out.append("no final network statistics from the emulator")
    if net.get("lost_robots"):
        out.append(f"robots lost: {[r.get('robot') for r in net['lost_robots']]}")
    return out


def judge(summary: dict[str, Any], watch: Watch, code: int, minutes: float, n: int,
          bytes_per_sample: float, samples_per_s: float) -> dict[str, Any]:
    """The soak's report and verdict (:mod:`nhfleet.soak.verdict` says how it judges)."""
    net, rec = summary.get("network") or {}, summary.get("recording") or {}
    output = watch.output()
    kills: list[Kill] = watch.plan
    gaps = verdict.gaps(summary, kills, watch.t0, n)
    series = list(watch.series.values())
    memory = verdict.memory(series, bytes_per_sample, samples_per_s)
    errors = verdict.errors(output, watch.recovery.logs)
    malformed = {"emulator": net.get("malformed"), "recorder": rec.get("malformed")}
    failures = _run_failures(code, summary, output)
    for k in kills:
        if k.skipped is not None:
            failures.append(f"{k.name} kill planned at {k.planned_s:g} s not made: {k.skipped}")
        elif k.restart_s is None:
            failures.append(f"{k.name} killed at {k.at_s:.1f} s: not restarted")
        elif k.back_s is None:
            failures.append(f"{k.name} killed at {k.at_s:.1f} s: restarted, never back")
    if gaps["unexplained"]:
        failures.append(f"{gaps['unexplained']} samples missing outside the stated gaps "
                        f"(by robot: {gaps['unexplained_by_robot']})")
    failures += [f"error: {e}" for e in errors[:20]]
    failures += [f"{who}: {m} malformed messages" for who, m in malformed.items() if m]
    failures += [f"left behind: {p}" for p in watch.left_behind]
    failures += [f"{m['role']} (pid {m['pid']}): RSS grew {m['growth_mb']:.1f} MB over "
                 f"{m['from_s']:.0f}-{m['to_s']:.0f} s (allowed {m['allowed_mb']:.1f} MB)"
                 for m in memory if not m["flat"]]
    return {
        "minutes": minutes, "robots": n, "wall_s": watch.wall,
        "prefix": watch.markers[0], "endpoint": f"tcp/{watch.markers[1]}",
        "returncode": code,
        "kills": [k.to_json() for k in kills],
        "kills_made": sum(k.at_s is not None for k in kills),
        "restarts_seen": sum(k.restart_s is not None for k in kills),
        "back_in_fleet": sum(k.back_s is not None for k in kills),
        "emulator_rejoins": net.get("restarts", []),  # since the emulator's last start
        "recorder_restarts": rec.get("restarts", []),
        "router_outages": rec.get("router_outages", []),
        "lost_robots": net.get("lost_robots", []), "totals": net.get("totals"),
        "malformed": malformed,
        "samples_expected": rec.get("samples_expected"),
        "missing_samples": rec.get("missing_samples"), "gaps": gaps,
        "late_periods": rec.get("late_periods"),
        "publish_lag_p99_s": rec.get("publish_lag_p99_s"),
        "final_spread": summary.get("final_spread"),
        "errors": errors, "left_behind": watch.left_behind,
        "recorder_bytes_per_sample": bytes_per_sample,
        "memory": memory,
        "kinds": kind_table(series) if series else [],
        "processes": process_table(series),
        # every figure taken, to judge again or plot: seconds into the soak, CPU s, RSS MB,
        # PSS MB
        "series": {str(s.pid): {"role": s.role, "points": [
            [round(t, 1), round(c, 2), round(r, 2), round(p, 2)] for t, c, r, p in s.points]}
            for s in series},
        "verdict": {"ok": not failures, "failures": failures},
    }
