"""A restarted agent: rejoining a realtime run, or a lockstep one from its checkpoint.

:class:`Rejoining` is a mixin of :class:`nhfleet.agents.process.Agent` (its state lives
there). Realtime: the plant is held over the periods the process was gone. Lockstep under
``[faults] on_robot_lost = "wait"``: the state of the last round's checkpoint
(:mod:`nhfleet.agents.checkpoint`), so the run goes on bit for bit.
"""

from __future__ import annotations

import math
import pickle
import time

from nhfleet.agents.checkpoint import CheckpointFile, read_checkpoint

__all__ = ["Rejoining"]


class _MismatchError(Exception):
    """The emulator's ``go`` disagrees with this agent's configuration."""


class Rejoining:
    """The agent's restart paths, and the checkpoint they resume from."""

    def _rejoin(self) -> None:
        """A restarted process: take the clock and the last state, skip to the present.

        The plant is held at its last published state over the periods the process was
        gone (they are gaps in the recording); it continues at the first period that has
        not begun yet on the fleet's wall clock.
        """
        t_out = self.rc.start_timeout_s
        self._wait(lambda: self.go is not None and self.resumed is not None, t_out,
                   "go and resume from the emulator")
        assert self.go is not None and self.resumed is not None
        self._check_go(self.go)
        self._wait(lambda: all(ln.received > 0 for ln in self.core.links.values()), t_out,
                   "the newest sample of every in-neighbour")
        h, scale = self.rc.period_s, self.rc.time_scale
        # the first period whose bundle has not gone out yet on the fleet's wall clock
        now_k = math.ceil((time.time() - float(self.go.t0_wall)) * scale / h)
        k = min(max(self.resumed.seq + 1, now_k), self.K)
        self.core.resume(self.resumed.q, k)
        self.gate.t = -math.inf  # bundles of the periods gone by no longer clock it

    def _save_checkpoint(self, states: bytes) -> None:
        """Lockstep, "wait": the state after a round and that round's ``states`` message,
        saved before the message goes out (a process killed at any point leaves the
        previous round's or this one's, whole: :mod:`nhfleet.agents.checkpoint`)."""
        assert self.checkpoint is not None
        if self._ckpt_file is None:
            self._ckpt_file = CheckpointFile(self.checkpoint)
        self._ckpt_file.save(pickle.dumps(
            {"core": self.core.snapshot(), "grant": self.gate.t, "states": states},
            protocol=pickle.HIGHEST_PROTOCOL))

    def _rejoin_checkpoint(self) -> bytes:
        """A restarted lockstep agent ("wait"): the emulator's ``go``, then the state of
        the checkpoint; returns the ``states`` message of that round, to put again (the
        emulator and the recorder ignore what they already have).

        The checkpoint is taken before any message is handled: the grant the emulator puts
        again may come with the ``go``, and must land in the restored links."""
        blob = None if self.checkpoint is None else read_checkpoint(self.checkpoint)
        if blob is None:
            raise _MismatchError(f"robot {self.robot}: no checkpoint to resume from "
                                 f"({self.checkpoint or 'no --checkpoint given'}): a lockstep "
                                 "agent resumes only under [faults] on_robot_lost = \"wait\", "
                                 "after its first round")
        saved = pickle.loads(blob)
        self.core.restore(saved["core"])
        self.gate.grant(float(saved["grant"]))
        self._wait(lambda: self.go is not None, self.rc.start_timeout_s,
                   "go from the emulator")
        assert self.go is not None
        self._check_go(self.go)
        return bytes(saved["states"])
