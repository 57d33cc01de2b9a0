"""The soak's report on stdout: the kills and their gaps, the recording, CPU and memory per
kind of process and per process, the memory judged, and the verdict."""

from __future__ import annotations

from typing import Any

__all__ = ["print_report"]


def _f(x: Any, fmt: str = ".0f") -> str:
    return "-" if x is None else format(x, fmt)


def print_report(r: dict[str, Any]) -> None:
    """Print the report ``r`` of :func:`nhfleet.soak.judge`."""
    g = r["gaps"]
    print(f"soak: {r['robots']} robots, {r['minutes']:g} min, wall {r['wall_s']:.0f} s; "
          f"{r['kills_made']} kills, {r['restarts_seen']} restarts, {r['back_in_fleet']} back "
          f"in the fleet, {len(r['lost_robots'])} lost; {r['missing_samples']} of "
          f"{r['samples_expected']} samples missing, {g['unexplained']} outside the stated "
          f"gaps; late periods {r['late_periods']}")
    print(f"{'kill':10s} {'planned':>8s} {'at':>7s} {'restart':>8s} {'back':>7s} "
          f"{'gap':>6s} {'unexpl.':>7s}  explained by")
    for k in r["kills"]:
        gap = k.get("gap") or {}
        print(f"{(k['what'] if k['robot'] is None else 'robot ' + str(k['robot'])):10s} "
              f"{k['planned_s']:8.1f} {_f(k['at_s'], '.1f'):>7s} "
              f"{_f(k['restart_s'], '.1f'):>8s} {_f(k['back_s'], '.1f'):>7s} "
              f"{_f(gap.get('missing_samples'), 'd'):>6s} {_f(gap.get('unexplained'), 'd'):>7s}"
              f"  {gap.get('by') or k.get('skipped') or '-'}")
    print(f"{'kind':10s} {'procs':>5s} {'CPU %':>6s} {'RSS MB start/end':>17s} "
          f"{'PSS MB start/end':>17s}")
    for k in r["kinds"]:
        print(f"{k['kind']:10s} {k['processes']:5d} {_f(k['cpu_percent'], '.1f'):>6s} "
              f"{k['rss_mb_start']:8.0f}/{k['rss_mb_end']:<8.0f} "
              f"{k['pss_mb_start']:8.0f}/{k['pss_mb_end']:<8.0f}")
    print(f"{'memory':16s} {'over s':>9s} {'RSS MB':>11s} {'MB/min':>7s} {'growth':>7s} "
          f"{'allowed':>7s}")
    for m in r["memory"]:
        print(f"{m['role'][:16]:16s} {m['from_s']:4.0f}-{m['to_s']:<4.0f} "
              f"{m['rss_mb_from']:5.0f}->{m['rss_mb_to']:<5.0f} {m['slope_mb_per_min']:7.2f} "
              f"{m['growth_mb']:7.1f} {m['allowed_mb']:7.1f}{'' if m['flat'] else '  GROWS'}")
    v = r["verdict"]
    print("soak verdict: " + ("ok" if v["ok"] else "FAILED"))
    for f in v["failures"]:
        print(f"  - {f}")
