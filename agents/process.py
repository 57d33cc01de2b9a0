"""One robot agent as its own OS process: ``python -m agents.process CONFIG --robot I``.

The agent simulates robot ``I``'s plant (2) and runs its distributed law
(:class:`agents.sampled.SampledAgent`). It hears its neighbours only through the network
emulator (``<prefix>/robot/<I>/inbox/*``) and takes its clock from
``<prefix>/robot/<I>/clock``; it publishes its state on ``<prefix>/robot/<I>/state`` once per
control period (reliable, blocking congestion control) and its status on
``<prefix>/robot/<I>/status``. See :mod:`net.wire` and ``docs/wire.md``.

Life cycle: subscribe, declare the liveliness token ``<prefix>/robot/<I>/alive``, wait for
``start``, publish the ``init`` sample (the constant history of the delayed law), wait for
the history of every in-neighbour and ``go``, then for ``k = 0..K``: publish sample ``k``,
wait until the period may be integrated, integrate it. Lockstep: a period starting at
``t_k`` is integrated once a ``grant >= t_k`` has come and the deliveries it announces are
in. Realtime: at wall time ``t0 + t_k / time_scale`` (after a receive window of a quarter
period), with whatever has arrived.

A malformed or foreign message is counted and dropped (so is any message whose handling
fails: no handler exception ends the agent); a state on the singular set, or a period that
spends its evaluation budget, is integrated with saturated wheel inputs and flagged; a
non-finite state is never published (the last finite one is held and flagged); none of
these stops the agent. A ``go`` whose ``clock``, ``period``, ``steps`` or ``time_scale``
differ from the agent's own configuration (a hand-run fleet started with different
options) is refused: status ``error`` naming the field and both values, exit code 1.
The agent reports its status every :data:`STATUS_INTERVAL_S` wall seconds while it runs,
so a crashed agent's last counters are known.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np
import zenoh

from agents.sampled import Sample, SampledAgent
from net.session import (
    MessageQueue,
    StopFlag,
    process_main,
    put_options,
    state_publisher_options,
    yield_cpu,
    zenoh_config,
)
from net.wire import Keys, WireError, decode, encode, parse_robot_key
from nhfleet.runtime_config import RuntimeConfig, add_run_arguments, resolve_run
from nhfleet.scenario import ConfigError, Scenario

__all__ = ["Agent", "STATUS_INTERVAL_S", "add_arguments", "run", "main"]

_EPS = 1e-9
#: Wall seconds between two status reports of a running agent.
STATUS_INTERVAL_S = 1.0


class _StopRequestedError(Exception):
    pass


class _MismatchError(Exception):
    """The emulator's ``go`` disagrees with this agent's configuration."""


def _floats(a: Any) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).reshape(-1)]


class Agent:
    """The agent process of robot ``robot``; :meth:`run` is its main loop."""

    def __init__(self, scenario: Scenario, rc: RuntimeConfig, robot: int,
                 session: zenoh.Session, stop: StopFlag) -> None:
        n = scenario.n
        if not 1 <= robot <= n:
            raise ConfigError(f"--robot must be a robot number 1..{n}, got {robot}")
        self.sc, self.rc, self.robot, self.session, self.stop = scenario, rc, robot, session, stop
        self.keys = Keys(rc.prefix)
        i = robot - 1
        law = scenario.law
        self.core = SampledAgent(
            robot, law.adjacency[i], law.p[i], law.q[i], law.k[i], scenario.transform,
            scenario.q0[i], None if scenario.offsets is None else scenario.offsets[i],
            hold=rc.hold, period=rc.period_s, nu_limit=scenario.nu_limit, rtol=rc.rtol,
            atol=rc.atol,
            # a sample is normally superseded within two periods, or four jitters later
            foh_horizon=2.0 * rc.period_s + 2.0 * rc.network.jitter_s,
        )
        self.K = rc.steps(scenario.duration)
        self.q = MessageQueue()
        self.grant = -np.inf
        self.expect: dict[int, int] = {}
        self.started = False
        self.go: dict[str, Any] | None = None
        self.stopped_by: str | None = None
        self.malformed = 0
        self.malformed_examples: list[str] = []
        self.foreign_links = 0
        self.overruns = 0
        self.singular_events = 0
        self.state_pub = session.declare_publisher(self.keys.state(robot),
                                                   **state_publisher_options())
        self.wait_s = 0.0
        self.compute_s = 0.0
        self.next_status = 0.0
        self.running = False  # between the first and the final status: periodic reports
        self.handler_errors = 0
        self.unpublishable = 0  # samples whose state was not finite: last finite one sent
        self._last_finite: tuple[list[float], list[float]] | None = None

    # ---------------------------------------------------------------- messages
    def _bad(self, what: str) -> None:
        self.malformed += 1
        if len(self.malformed_examples) < 10:
            self.malformed_examples.append(what)

    def _handle(self, key: str, payload: bytes) -> None:
        """Act on one message; a message whose handling fails is counted as malformed."""
        try:
            self._handle_one(key, payload)
        except Exception as exc:  # no message may end the agent
            self.handler_errors += 1
            self._bad(f"{key}: handling failed: {type(exc).__name__}: {exc}"[:200])

    def _parse_expect(self, raw: Any) -> dict[int, int] | None:
        """The ``expect`` map of a grant, checked whole: in-neighbour -> count >= 0."""
        if not isinstance(raw, dict):
            return None
        out: dict[int, int] = {}
        for j, c in raw.items():
            if isinstance(j, bool) or not isinstance(j, str | int):
                return None
            try:
                jj = int(j)
            except ValueError:
                return None
            if jj not in self.core.links or isinstance(c, bool) or not isinstance(c, int) \
                    or c < 0:
                return None
            out[jj] = c
        return out

    def _handle_one(self, key: str, payload: bytes) -> None:
        parsed = parse_robot_key(self.rc.prefix, key)
        if parsed is None or parsed[0] != self.robot:
            self._bad(f"{key}: not one of this robot's keys")
            return
        _, what, sender = parsed
        if what == "inbox":
            msg = decode(payload, ("delivery",))
            if isinstance(msg, WireError):
                self._bad(f"{key}: {msg}")
                return
            if msg["robot"] != sender or msg["to"] != self.robot:
                self._bad(f"{key}: delivery of robot {msg['robot']} to {msg['to']} on this key")
                return
            sample = Sample(float(msg["td"]), float(msg["t"]), tuple(msg["z"]),
                            tuple(msg["zdot"]), int(msg["seq"]))
            if not self.core.deliver(sender, sample):
                self.foreign_links += 1
                self._bad(f"{key}: robot {sender} is not an in-neighbour (a_ij = 0)")
        elif what == "clock":
            msg = decode(payload, ("start", "go", "grant", "stop"))
            if isinstance(msg, WireError) or msg.get("robot", self.robot) != self.robot:
                self._bad(f"{key}: {msg if isinstance(msg, WireError) else 'wrong robot'}")
                return
            kind = msg["kind"]
            if kind == "start":
                self.started = True
            elif kind == "go":
                self.go = msg
            elif kind == "grant":
                # validate first, then take grant and expect together: a half-applied
                # grant would let the agent integrate before the deliveries it announces
                expect = self._parse_expect(msg["expect"])
                if expect is None:
                    self._bad(f"{key}: grant with a malformed expect map "
                              f"{msg['expect']!r:.80}")
                    return
                t = float(msg["t"])
                if t > self.grant:
                    self.grant, self.expect = t, expect
            else:
                self.stopped_by = str(msg.get("reason", "stop"))
        else:
            self._bad(f"{key}: unexpected key")

    def _pump(self, timeout: float) -> None:
        item = self.q.get(timeout=timeout)
        if item is not None:
            self._handle(item[0], item[1])
            for more in self.q.drain():
                self._handle(more[0], more[1])

    def _wait(self, cond, timeout: float, what: str) -> None:
        deadline = time.time() + timeout
        while not cond():
            if self.stop.is_set():
                raise _StopRequestedError(self.stop.reason)
            if self.stopped_by is not None:
                raise _StopRequestedError(f"stop from the emulator: {self.stopped_by}")
            if time.time() > deadline:
                raise TimeoutError(f"robot {self.robot}: timed out after {timeout:.0f} s "
                                   f"waiting for {what}")
            if self.running and time.time() >= self.next_status:
                self._status("running", detail=f"waiting for {what}")
            self._pump(0.05)

    def _granted(self, t: float) -> bool:
        if self.grant < t - _EPS:
            return False
        return all(self.core.links[j].received >= c for j, c in self.expect.items()
                   if j in self.core.links)

    # ---------------------------------------------------------------- publishing
    def _publish_state(self, final: bool) -> None:
        core = self.core
        with np.errstate(all="ignore"):
            z, q = _floats(core.z()), _floats(core.q())
            m1, m2 = core.margins()
            nu = core.nu()
        held = False
        if all(np.isfinite(z)) and all(np.isfinite(q)):
            self._last_finite = (z, q)
        elif self._last_finite is not None:
            # the core never keeps a non-finite state; this is the last line of defence:
            # a neighbour must never receive inf/nan
            self.unpublishable += 1
            z, q = self._last_finite
            held = True
        zdot = _floats(core.zdot) if not held else [0.0] * 5

        def fin(v: Any) -> list[float]:
            return [float(x) if np.isfinite(x) else 0.0 for x in np.asarray(v).reshape(-1)]

        mm = core.margins_min
        msg = encode(
            "state", robot=self.robot, seq=core.k, t=core.t, z=z, q=q, zdot=fin(zdot),
            u=fin(core.u), nu=fin(nu), margins=fin([m1, m2]), margins_min=fin(mm),
            saturated=bool(self._saturated_last) or held, chart=int(core.state.chart[0]),
            stale=[int(j) for j in core.stale], last=final, tw=time.time(),
        )
        self.state_pub.put(msg)

    def _status(self, state: str, detail: str = "") -> None:
        core = self.core
        self.session.put(self.keys.status(self.robot), encode(
            "status", robot=self.robot, state=state, detail=detail, t=core.t, seq=core.k,
            hold=self.rc.hold, clock=self.rc.clock, saturated_periods=core.saturated_periods,
            last_error=core.last_error, malformed=self.malformed,
            malformed_examples=self.malformed_examples, overruns=self.overruns,
            nfev=core.nfev, wait_s=self.wait_s, compute_s=self.compute_s,
            budget_periods=core.budget_periods, held_periods=core.held_periods,
            nonfinite_periods=core.nonfinite_periods + self.unpublishable,
            stale_periods=core.stale_periods, stale=[int(j) for j in core.stale],
            handler_errors=self.handler_errors, deferred_periods=core.deferred_periods,
            noncausal_periods=core.noncausal_periods,
        ), **put_options())
        self.next_status = time.time() + STATUS_INTERVAL_S

    def _check_go(self, go: dict[str, Any]) -> None:
        """Refuse a ``go`` that does not match this agent's configuration."""
        mine = {"clock": self.rc.clock, "period": self.rc.period_s, "steps": self.K,
                "time_scale": self.rc.time_scale}
        for name, want in mine.items():
            if name not in go:
                continue
            got = go[name]
            if isinstance(want, float):
                same = isinstance(got, int | float) and not isinstance(got, bool) and \
                    abs(float(got) - want) <= 1e-12 * max(1.0, abs(want))
            else:
                same = type(got) is type(want) and got == want
            if not same:
                raise _MismatchError(
                    f"robot {self.robot}: the emulator's go has {name} = {got!r}, this "
                    f"agent's configuration has {name} = {want!r}: every process of a fleet "
                    "must be started with the same config and options")

    # ---------------------------------------------------------------- main loop
    def run(self) -> int:
        ks = self.keys
        subs = [self.session.declare_subscriber(ks.inbox_all(self.robot), self.q),
                self.session.declare_subscriber(ks.clock(self.robot), self.q)]
        token = self.session.liveliness().declare_token(ks.alive(self.robot))
        self._saturated_last = False
        code = 0
        try:
            t_out = self.rc.start_timeout_s
            self._wait(lambda: self.started, t_out, "start from the emulator")
            core = self.core
            self.state_pub.put(encode("init", robot=self.robot, seq=-1, t=0.0,
                                      z=_floats(core.z()), q=_floats(core.q()), tw=time.time()))
            self._wait(lambda: self.go is not None, t_out, "go from the emulator")
            assert self.go is not None
            self._check_go(self.go)
            self._wait(lambda: all(ln.received > 0 for ln in core.links.values()),
                       t_out, "the history of every in-neighbour")
            core.advance_links(0.0)
            core.start()
            self._status("running")
            self.running = True
            if self.rc.clock == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
            self.running = False
            self._status("done", detail=f"{self.K} periods")
            try:  # hold the session (and the last puts) until the emulator ends the run
                self._wait(lambda: False, 30.0, "stop")
            except TimeoutError:
                pass
        except _StopRequestedError as exc:
            if self.core.k < self.K:
                self._status("stopped", detail=str(exc))
        except (TimeoutError, _MismatchError) as exc:
            print(str(exc), file=sys.stderr, flush=True)
            self._status("error", detail=str(exc))
            code = 1
        time.sleep(0.1)
        token.undeclare()
        for s in subs:
            s.undeclare()
        return code

    def _step(self) -> None:
        t0 = time.perf_counter()
        ok = self.core.step()
        self.compute_s += time.perf_counter() - t0
        self._saturated_last = not ok
        if not ok:
            self.singular_events += 1
            if self.singular_events == 1:
                self._status("running", detail=f"singular set reached, saturating: "
                             f"{self.core.last_error}")
        if self.running and time.time() >= self.next_status:
            self._status("running")

    def _run_lockstep(self) -> None:
        core = self.core
        for k in range(self.K + 1):
            self._publish_state(final=k == self.K)
            if k == self.K:
                return
            t_k = core.t
            t0 = time.perf_counter()
            if not self._granted(t_k):
                self._wait(lambda t=t_k: self._granted(t), self.rc.start_timeout_s,
                           f"the grant of t = {t_k:.4f} s")
            else:
                for item in self.q.drain():
                    self._handle(item[0], item[1])
            self.wait_s += time.perf_counter() - t0
            core.advance_links(t_k)
            self._step()

    def _run_realtime(self) -> None:
        core = self.core
        assert self.go is not None
        t0_wall = float(self.go["t0_wall"])
        scale = self.rc.time_scale
        window = 0.25 * self.rc.period_s / scale
        for k in range(self.K + 1):
            due = t0_wall + core.t / scale
            while (now := time.time()) < due:
                if self.stop.is_set() or self.stopped_by is not None:
                    raise _StopRequestedError(self.stop.reason or str(self.stopped_by))
                self._pump(min(due - now, 0.05))
            if now > due + self.rc.period_s / scale:
                self.overruns += 1
            self._publish_state(final=k == self.K)
            if k == self.K:
                return
            end = time.time() + window
            while (now := time.time()) < end:
                self._pump(end - now)
            for item in self.q.drain():
                self._handle(item[0], item[1])
            if self.stop.is_set() or self.stopped_by is not None:
                raise _StopRequestedError(self.stop.reason or str(self.stopped_by))
            # causal: a sample usable only after t_k (an agent running late, or a delay
            # landing just past the boundary) waits, pending, for the period it belongs to
            core.advance_links(core.t)
            self._step()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nhfleet agent`` / ``python -m agents.process``."""
    add_run_arguments(parser)
    parser.add_argument("--robot", type=int, required=True, help="robot number, 1..N")


def run(args: argparse.Namespace) -> int:
    """Run robot ``args.robot`` until its last sample or a stop."""
    # an agent holds nothing that must be flushed: after SIGTERM or its launcher's death it
    # ends within 2 s even if it is inside a long integration
    stop = StopFlag(exit_grace_s=2.0)
    scenario, rc = resolve_run(args)
    if rc.clock == "realtime":
        yield_cpu()
    conf = zenoh_config("client", rc.connect, config_file=rc.zenoh_config)
    with zenoh.open(conf) as session:
        return Agent(scenario, rc, args.robot, session, stop).run()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m agents.process``."""
    return process_main("python -m agents.process", "One robot agent of a networked fleet.",
                        add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
