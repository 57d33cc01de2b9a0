"""``nhfleet soak CONFIG --minutes M``: a long realtime run under faults, with a report.

The fleet of ``CONFIG`` runs on the realtime clock for ``M`` minutes under loss, jitter and
link flaps (outages of random links, on and off), with ``--restart``; every ``--kill-every``
seconds a random robot process is killed (``kill -9``) and the launcher restarts it. The
soak samples every fleet process's CPU time and memory (RSS, PSS) from ``/proc`` at the
start and at the end and reports them beside the run's messages, drops, restarts, lost
robots and malformed counts (``DIR/soak.json``, and a table on stdout).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
import tomllib
import uuid
from pathlib import Path
from typing import Any

import tomli_w

from nhfleet.bench_fleet import _free_port
from nhfleet.net.config import flags

__all__ = ["add_arguments", "run", "soak_config", "process_table", "WARMUP_S"]

#: Seconds after the launch at which a process's first CPU and memory figures are taken.
WARMUP_S = 10.0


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


def _fleet_pids(*markers: str) -> dict[int, str]:
    """Live processes whose command line (or process title) names one of ``markers``."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if any(m in cmd for m in markers):
            out[int(entry.name)] = cmd.strip()
    return out


def _sample(pid: int) -> dict[str, float] | None:
    """CPU seconds, RSS and PSS (MB) of a process, or None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tick = os.sysconf("SC_CLK_TCK")
        cpu = (int(fields[11]) + int(fields[12])) / tick
        mem = {}
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            key = line.split(":", 1)[0]
            if key in ("Rss", "Pss"):
                mem[key] = int(line.split()[1]) / 1024.0
        return {"cpu_s": cpu, "rss_mb": mem.get("Rss", -1.0), "pss_mb": mem.get("Pss", -1.0)}
    except (OSError, IndexError, ValueError):
        return None


def _role(cmd: str) -> str:
    words = cmd.split()
    if "nhfleet" in words:
        i = words.index("nhfleet")
        rest = words[i + 1:i + 3]
        return " ".join(rest) if rest and rest[0] == "agent" else (rest[0] if rest else cmd)
    return words[0] if words else "?"


def process_table(start: dict[int, tuple[str, dict[str, float]]],
                  end: dict[int, tuple[str, dict[str, float]]], wall: float
                  ) -> list[dict[str, Any]]:
    """Per process: role, CPU share over ``wall`` s, memory at the start and at the end."""
    rows = []
    for pid, (role, first) in sorted(start.items(), key=lambda kv: kv[1][0]):
        last = end.get(pid, (role, None))[1]
        rows.append({"pid": pid, "role": role, "alive_at_end": last is not None,
                     "cpu_percent": None if last is None else
                     100.0 * (last["cpu_s"] - first["cpu_s"]) / max(wall, 1e-9),
                     "rss_mb_start": first["rss_mb"], "rss_mb_end": None if last is None
                     else last["rss_mb"], "pss_mb_start": first["pss_mb"],
                     "pss_mb_end": None if last is None else last["pss_mb"]})
    return rows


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
                        help="kill -9 a random robot process every S seconds (0: never)")
    parser.add_argument("--seed", type=flags.integer(0), default=1)


def run(args: argparse.Namespace) -> int:
    """Run the soak; return 0 if the fleet ran to the end with every restart taken."""
    from nhfleet.net.config.preflight import check_run
    from nhfleet.net.config.runtime import load_runtime
    from nhfleet.net.config.scenario import load_scenario, resolve_scenario_path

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
    check_run(written, load_runtime(written))
    port, prefix = _free_port(), f"nhsoak/{uuid.uuid4().hex[:8]}"
    cmd = [sys.executable, "-m", "nhfleet", "run", str(cfg), "--out", str(out / "run"),
           "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--restart", "--force",
           "--progress-interval", "30"]
    rng = random.Random(args.seed)
    t0 = time.time()
    proc = subprocess.Popen(cmd)
    start: dict[int, tuple[str, dict[str, float]]] = {}
    kills: list[dict[str, Any]] = []
    next_kill = t0 + WARMUP_S + args.kill_every
    end: dict[int, tuple[str, dict[str, float]]] = {}
    # "end" is the end of the run, not of each process: a recorder writing trajectory.npz
    # and the summary holds its arrays more than once for a moment (a 32-robot, 2-minute
    # soak: 104-110 MB RSS all run long, 152 MB while writing), which is no growth
    running_until = t0 + args.minutes * 60.0
    try:
        while proc.poll() is None:
            time.sleep(0.5)
            # only processes that carry their title (started, imports done), and the first
            # figures after a warm-up: the start of the soak, not of the interpreter
            pids = {p: c for p, c in _fleet_pids(prefix, f"127.0.0.1:{port}").items()
                    if c.startswith("nhfleet ")}
            warm = time.time() - t0 >= WARMUP_S
            for pid, c in pids.items():
                if warm and pid not in start and (s := _sample(pid)) is not None:
                    start[pid] = (_role(c), s)
            for pid in pids:
                if pid in start and time.time() < running_until and \
                        (s := _sample(pid)) is not None:
                    end[pid] = (start[pid][0], s)
            if args.kill_every > 0 and time.time() >= next_kill:
                agents = [p for p, c in pids.items() if " --robot " in c or " agent " in c]
                if agents:
                    victim = rng.choice(agents)
                    kills.append({"wall_s": time.time() - t0, "role": _role(pids[victim])})
                    os.kill(victim, signal.SIGKILL)
                next_kill = time.time() + args.kill_every
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        proc.wait()
    wall = time.time() - t0
    summary = json.loads((out / "run" / "summary.json").read_text()) \
        if (out / "run" / "summary.json").exists() else {}
    net, rec = summary.get("network") or {}, summary.get("recording") or {}
    report = {
        "minutes": args.minutes, "wall_s": wall, "returncode": proc.returncode,
        "kills": kills, "restarts": net.get("restarts", []),
        "lost_robots": net.get("lost_robots", []), "totals": net.get("totals"),
        "malformed": {"emulator": net.get("malformed"), "recorder": rec.get("malformed")},
        "missing_samples": rec.get("missing_samples"),
        "late_periods": rec.get("late_periods"),
        "processes": process_table(start, end, max(1.0, min(wall, args.minutes * 60.0)
                                                         - WARMUP_S)),
    }
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"soak: {wall:.0f} s, {len(kills)} kills, {len(report['restarts'])} restarts, "
          f"{len(report['lost_robots'])} lost, missing samples {report['missing_samples']}, "
          f"late periods {report['late_periods']}")
    print(f"{'process':16s} {'CPU %':>6s} {'RSS MB start/end':>17s} {'PSS MB start/end':>17s}")
    for r in report["processes"]:
        end_rss = "-" if r["rss_mb_end"] is None else f"{r['rss_mb_end']:.0f}"
        end_pss = "-" if r["pss_mb_end"] is None else f"{r['pss_mb_end']:.0f}"
        cpu = "-" if r["cpu_percent"] is None else f"{r['cpu_percent']:.1f}"
        print(f"{r['role'][:16]:16s} {cpu:>6s} {r['rss_mb_start']:8.0f}/{end_rss:<8s} "
              f"{r['pss_mb_start']:8.0f}/{end_pss:<8s}")
    print(f"wrote {out / 'soak.json'}")
    ok = proc.returncode in (0, 1) and len(report["restarts"]) == len(kills)
    return 0 if ok else 1
