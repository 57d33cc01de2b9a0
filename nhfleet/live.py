"""What ``nhfleet run`` shows while a fleet runs: a live terminal view, a Foxglove stream.

:class:`FleetMonitor` is the launcher's ear on the fleet (its own Zenoh subscriptions): every
robot's latest state and status, the emulator's statistics and status, the recorder's
progress. :class:`LiveView` draws it with ``rich`` (simulated time and real-time factor;
per robot its consensus error, singular margin, saturation and health; per link its
delivered / dropped counts and lateness; the slowest processes). :class:`Display` is what
the launcher holds: the view when stdout is a terminal and ``--quiet`` is not given (else
the launcher prints its plain progress lines, as before), and the Foxglove WebSocket
server of ``--foxglove [PORT]`` (:mod:`nhfleet.foxglove.server`), both fed by one monitor.

Consensus error of robot ``i``: ``max_c |z_ic - target_c|`` where the target is the fleet
mean for the consensus components ``z1, z4, z5`` of laws (17) and (27), and zero for every
other component and for the laws (22) and (31), which drive ``z`` to zero.
"""

from __future__ import annotations

import atexit
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nhfleet.agents.law import consensus_components
from nhfleet.net.session import Mailbox
from nhfleet.net.wire import Keys, WireError, decode, parse_robot_key

__all__ = ["RobotView", "FleetMonitor", "LiveView", "Display", "open_display",
           "consensus_errors", "MAX_STATE_ROBOTS"]

#: Above this many robots the monitor does not subscribe to every state (each message costs
#: the launcher ~0.1 ms of CPU): the view then shows statuses and link counts only.
MAX_STATE_ROBOTS = 64
#: Wall seconds without a state after which a running robot is shown as silent.
SILENT_S = 2.0


@dataclass
class RobotView:
    """The latest of one robot, as heard."""

    robot: int
    t: float = math.nan
    z: np.ndarray | None = None
    margin: float = math.nan
    saturated: bool = False
    saturated_count: int = 0
    stale: list[int] = field(default_factory=list)
    heard_wall: float = math.nan
    status: dict[str, Any] = field(default_factory=dict)


def consensus_errors(z: np.ndarray, equation: int | None) -> np.ndarray:
    """Consensus error of each robot (see the module): ``z`` (N, 5) -> (N,); NaN rows stay NaN.
    """
    target = np.zeros_like(z)
    if equation in (17, 27):
        comps = list(consensus_components)
        target[:, comps] = np.nanmean(z[:, comps], axis=0)
    return np.max(np.abs(z - target), axis=1)


class FleetMonitor:
    """The fleet as heard through the launcher's Zenoh session.

    Parameters
    ----------
    keys : Keys
        The fleet's keys.
    robots : int
        N.
    equation : int
        The law (for the consensus error).
    states : bool
        Subscribe to every robot's state (needed for the per-robot values and Foxglove).
    """

    def __init__(self, keys: Keys, robots: int, equation: int | None, states: bool = True
                 ) -> None:
        self.keys = keys
        self.n = robots
        self.equation = equation
        self.want_states = states
        self.mail = Mailbox()
        self.robots = {i: RobotView(i) for i in range(1, robots + 1)}
        self.netstats: dict[str, Any] = {}
        self.emulator: dict[str, Any] = {}
        self.recorder: dict[str, Any] = {}
        self.malformed = 0
        self.errors_seen = 0  # exceptions while taking in a message (a bug, not the fleet)
        self.last_error = ""
        self.listeners: list[Callable[[dict[str, Any]], None]] = []
        self.netstats_listeners: list[Callable[[dict[str, Any]], None]] = []
        self._progress: deque[tuple[float, float]] = deque(maxlen=64)  # (wall, sim t)
        #: the same from the states heard (the slowest robot's time), every 0.1 s at most
        self._state_progress: deque[tuple[float, float]] = deque(maxlen=64)

    def subscribe(self, session: Any) -> list[Any]:
        """Declare the subscriptions on ``session``; return them (to undeclare)."""
        k = self.keys
        keys = [k.all_status, k.emulator_stats, k.emulator_status, k.recorder_status]
        if self.want_states:
            keys.append(k.all_states)
        return [session.declare_subscriber(key, self.mail) for key in keys]

    def pump(self) -> None:
        """Take in everything heard since the last call."""
        k = self.keys
        for item in self.mail.drain():
            try:
                self._take(k, item.key, item.payload, item.arrival)
            except Exception as exc:  # a view is not worth the run, but it says why
                self.errors_seen += 1
                self.last_error = f"{type(exc).__name__}: {exc}"

    def _take(self, k: Keys, key: str, payload: bytes, wall: float) -> None:
        if key == k.emulator_stats:
            msg = decode(payload, ("netstats",))
            if not isinstance(msg, WireError):
                self.netstats = msg
                for fn in self.netstats_listeners:
                    fn(msg)
            return
        if key in (k.emulator_status, k.recorder_status):
            msg = decode(payload, ("status",))
            if isinstance(msg, WireError):
                self.malformed += 1
            elif key == k.emulator_status:
                self.emulator = msg
            else:
                self.recorder = msg
                t = msg.get("t")
                if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
                    self._progress.append((wall, float(t)))
            return
        parsed = parse_robot_key(k.prefix, key)
        if parsed is None or parsed[0] not in self.robots:
            self.malformed += 1
            return
        robot, what = parsed[0], parsed[1]
        view = self.robots[robot]
        if what == "status":
            msg = decode(payload, ("status",))
            if isinstance(msg, WireError):
                self.malformed += 1
            else:
                view.status = msg
        elif what == "state":
            msg = decode(payload, ("state", "states"))
            if isinstance(msg, WireError) or msg["robot"] != robot:
                self.malformed += 1
                return
            if msg["kind"] == "states":  # a lockstep round: the view shows its newest
                if not msg["s"]:
                    return
                msg = msg["s"][-1]
            view.t = float(msg["t"])
            view.z = np.asarray(msg["z"], dtype=float)
            m = msg.get("margins_min") or msg.get("margins")
            view.margin = float(min(m)) if m else math.nan
            view.saturated = bool(msg.get("saturated"))
            view.saturated_count += int(view.saturated)
            view.stale = list(msg.get("stale") or [])
            view.heard_wall = wall
            self._note_progress(wall)
            for fn in self.listeners:
                fn(msg)

    def _note_progress(self, wall: float) -> None:
        """A progress point from the states heard (the slowest robot's time), at most
        every 0.1 s: the recorder reports twice a second, too seldom for the real-time
        factor of a run that lasts a second or two (a lockstep paper case)."""
        pts = self._state_progress
        if pts and wall - pts[-1][0] < 0.1:
            return
        ts = [v.t for v in self.robots.values()]
        if all(math.isfinite(t) for t in ts):
            pts.append((wall, min(ts)))

    # --- derived figures ---------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated time reached (recorder's report, else the robots' latest)."""
        ts = [v.t for v in self.robots.values() if math.isfinite(v.t)]
        if self._progress:
            ts.append(self._progress[-1][1])
        return max(ts) if ts else 0.0

    def real_time_factor(self, window_s: float = 3.0) -> float:
        """Simulated seconds per wall second over the last ``window_s`` wall seconds.

        From the states heard while every robot's latest is within a second of the others'
        (finer than the recorder's two reports a second), else from the recorder's reports
        (a robot gone or restarting freezes the slowest robot's time).
        """
        walls = [v.heard_wall for v in self.robots.values()]
        fresh = all(math.isfinite(w) for w in walls) and max(walls) - min(walls) <= 1.0
        pts = list(self._state_progress if fresh and len(self._state_progress) >= 2
                   else self._progress)
        if len(pts) < 2:
            return math.nan
        last = pts[-1]
        first = next((p for p in pts if last[0] - p[0] <= window_s), pts[0])
        if first is last:
            first = pts[-2]
        dw = last[0] - first[0]
        return (last[1] - first[1]) / dw if dw > 0 else math.nan

    def errors(self) -> dict[int, float]:
        """Consensus error per robot (NaN where no state was heard)."""
        rows = [v.z if v.z is not None else np.full(5, np.nan) for v in self.robots.values()]
        err = consensus_errors(np.array(rows), self.equation)
        return dict(zip(self.robots, err.tolist(), strict=True))

    def health(self, view: RobotView, now: float) -> str:
        """One word (and a detail) on a robot's process."""
        state = str(view.status.get("state", "starting"))
        if state == "running" and math.isfinite(view.heard_wall) and \
                now - view.heard_wall > SILENT_S and self.want_states:
            return f"silent {now - view.heard_wall:.0f} s"
        if view.stale:
            return f"{state}, stale {','.join(map(str, view.stale))}"
        return state

    def slowest(self, count: int = 3) -> list[tuple[str, float, float]]:
        """The agents furthest behind, then costliest: ``(name, lag s, CPU ms/period)``."""
        t_max = max((v.t for v in self.robots.values() if math.isfinite(v.t)), default=0.0)
        rows = []
        for v in self.robots.values():
            st = v.status
            periods = st.get("periods") or 0
            cpu = st.get("cpu_s")
            per = 1e3 * cpu / periods if isinstance(cpu, int | float) and periods else math.nan
            lag = t_max - v.t if math.isfinite(v.t) else math.inf
            rows.append((f"agent-{v.robot}", lag, per))
        rows.sort(key=lambda r: (-r[1], -(r[2] if math.isfinite(r[2]) else -1.0)))
        return rows[:count]


def _num(v: Any, spec: str = ".3g", none: str = "—") -> str:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return none
    return format(v, spec)


class LiveView:
    """The rich live view of a :class:`FleetMonitor` (see the module).

    Parameters
    ----------
    monitor : FleetMonitor
    duration : float
        The scenario's simulated duration, s.
    title : str
        Shown at the top (scenario, clock).
    console : rich.console.Console, optional
        Where to draw (default: stdout).
    max_rows : int
        At most this many robots and links are listed (the worst first).
    """

    def __init__(self, monitor: FleetMonitor, duration: float, title: str,
                 console: Any = None, max_rows: int = 12) -> None:
        from rich.console import Console
        from rich.live import Live

        self.monitor = monitor
        self.duration = duration
        self.title = title
        self.max_rows = max_rows
        self.console = console or Console()
        self.wall0 = time.time()
        self.live = Live(self.render(), console=self.console, refresh_per_second=4,
                         transient=False, redirect_stdout=True, redirect_stderr=False)
        self.live.start()

    def render(self) -> Any:
        """The whole view as one rich renderable."""
        from rich.console import Group
        from rich.markup import escape
        from rich.table import Table
        from rich.text import Text

        m = self.monitor
        now = time.time()
        t, rtf = m.t, m.real_time_factor()
        rec = m.recorder
        head = Text.assemble(
            (f"{self.title}  ", "bold"),
            f"sim time {t:7.2f} / {self.duration:.2f} s   real-time factor ",
            (_num(rtf, ".2f") + "x", "bold cyan"),
            f"   wall {now - self.wall0:6.1f} s   samples {rec.get('samples', 0)}   "
            f"missing {rec.get('missing', 0)}")
        robots = Table(title="robots", title_justify="left", expand=False, box=None,
                       header_style="bold")
        for col in ("robot", "t [s]", "consensus error", "singular margin", "saturated",
                    "health"):
            robots.add_column(escape(col), justify="right" if col != "health" else "left",
                              no_wrap=True)
        errors = m.errors()
        order = sorted(m.robots.values(), key=lambda v: -(errors[v.robot]
                                                        if math.isfinite(errors[v.robot])
                                                        else -1.0))
        for v in order[:self.max_rows]:
            health = m.health(v, now)
            style = "red" if health.startswith(("silent", "error", "stopped")) else (
                "yellow" if "stale" in health else "")
            sat = "yes" if v.saturated else "no"
            robots.add_row(str(v.robot), _num(v.t, ".2f"), _num(errors[v.robot], ".3e"),
                           _num(v.margin, ".3e"),
                           f"{sat} ({v.saturated_count})" if v.saturated_count else sat,
                           Text(health, style=style))
        if len(order) > self.max_rows:
            robots.caption = f"{len(order) - self.max_rows} more robots (the worst are shown)"
        links = Table(title="links j → i", title_justify="left", box=None,
                      header_style="bold")
        for col in ("link", "sent", "delivered", "dropped", "late p99 [ms]"):
            links.add_column(escape(col), justify="right", no_wrap=True)
        raw = m.netstats.get("links") or []
        rows = [ln for ln in raw if isinstance(ln, Mapping)]
        rows.sort(key=lambda ln: -(ln.get("dropped") or 0))
        for ln in rows[:self.max_rows]:
            late = ln.get("lateness_s") if isinstance(ln.get("lateness_s"), Mapping) else {}
            p99 = late.get("p99")
            links.add_row(f"{ln.get('sender')} → {ln.get('receiver')}", str(ln.get("sent")),
                          str(ln.get("delivered")), str(ln.get("dropped")),
                          _num(1e3 * p99 if isinstance(p99, int | float) else None, ".3g"))
        if not rows:
            links.add_row("—", "—", "—", "—", "—")
        slow = Table(title="slowest processes", title_justify="left", box=None,
                     header_style="bold")
        for col in ("process", "behind [s]", "CPU [ms/period]"):
            slow.add_column(escape(col), justify="right", no_wrap=True)
        for name, lag, cpu in m.slowest():
            slow.add_row(name, _num(lag, ".3f", "no state"), _num(cpu, ".3g"))
        t_max = max((v.t for v in m.robots.values() if math.isfinite(v.t)), default=0.0)
        for name, st in (("emulator", m.emulator), ("recorder", m.recorder)):
            if st:
                t_st = st.get("t")
                lag = t_max - t_st if isinstance(t_st, int | float) else None
                slow.add_row(f"{name} ({st.get('state', '?')})", _num(lag, ".3f"), "—")
        return Group(head, robots, links, slow)

    def refresh(self) -> None:
        """Redraw now."""
        self.live.update(self.render(), refresh=True)

    def stop(self) -> None:
        """Leave the last view on the terminal."""
        self.refresh()
        self.live.stop()


class Display:
    """What the launcher shows while the fleet runs (see the module).

    Use :func:`open_display`. :meth:`pump` after each wait of the launcher's loop; when
    :meth:`shows_progress` is true the launcher's plain progress lines are not printed.
    """

    def __init__(self, monitor: FleetMonitor | None, view: LiveView | None,
                 server: Any = None) -> None:
        self.monitor, self.view, self.server = monitor, view, server
        self.subs: list[Any] = []
        self._next = 0.0
        self._closed = False

    def shows_progress(self) -> bool:
        """Whether the live view replaces the plain progress lines."""
        return self.view is not None

    def pump(self) -> None:
        """Take in what was heard; redraw the view at most 4 times a second."""
        if self.monitor is None:
            return
        self.monitor.pump()
        if self.server is not None:
            self.server.tick()
        if self.view is not None and time.time() >= self._next:
            self.view.refresh()
            self._next = time.time() + 0.25

    def close(self) -> None:
        """Stop the view (its last frame stays) and the server; undeclare. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.monitor is not None:
            self.monitor.pump()
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if self.view is not None:
            self.view.stop()
        if self.server is not None:
            self.server.close()


def open_display(args: Any, scenario: Any, rc: Any, session: Any,
                 say: Callable[[str], None] = print) -> Display:
    """The display of ``nhfleet run``: a live view if stdout is a terminal and not
    ``--quiet``; a Foxglove server if ``--foxglove``; else nothing (plain lines)."""
    quiet = bool(getattr(args, "quiet", False))
    port = getattr(args, "foxglove", None)
    tty = sys.stdout.isatty() and not quiet
    if not tty and port is None:
        return Display(None, None)
    keys = Keys(rc.prefix)
    many = scenario.n > MAX_STATE_ROBOTS
    monitor = FleetMonitor(keys, scenario.n, scenario.law.equation,
                           states=port is not None or not many)
    server = None
    if port is not None:
        from nhfleet.foxglove.server import LiveFoxglove

        server = LiveFoxglove(monitor, scenario, port=int(port))
        say(f"nhfleet run: Foxglove WebSocket on ws://127.0.0.1:{server.port} (open "
            "connection in Foxglove, layout: nhfleet export's *.layout.json)")
    view = None
    if tty:
        view = LiveView(monitor, scenario.duration,
                        f"{scenario.name} · {scenario.n} robots · {rc.clock}")
    display = Display(monitor, view, server)
    display.subs = monitor.subscribe(session)
    # a run cut short by a signal or an error leaves the launcher's loop without closing:
    # the terminal must still get its cursor back and the server its port
    atexit.register(display.close)
    return display
