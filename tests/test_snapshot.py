"""SampledAgent.snapshot / restore: the stepper's state as data, restored bit for bit.

What ``[faults] on_robot_lost = "wait"`` rests on: a lockstep agent restarted from its
checkpoint continues exactly as the one that died (tests/test_restart_lockstep.py runs it
with real processes).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from nhfleet.agents import cstep
from nhfleet.net.config.runtime import load_runtime
from nhfleet.net.config.scenario import load_scenario
from nhfleet.net.lockstep import simulate_lockstep
from runtime_helpers import write_config

STEPS = ["python"] + (["c"] if cstep.available() else [])


def _scenario(tmp_path, name: str, duration: float):
    cfg = write_config(tmp_path, name, scenario={"duration_s": duration})
    sc = load_scenario(cfg)
    return sc, load_runtime(sc)


@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("name,duration,at", [("paper-case1-eq22", 1.0, 17),
                                               ("paper-case2-eq31-tau0.5", 1.2, 31)])
def test_restored_fleet_runs_on_bit_for_bit(tmp_path, name: str, duration: float, at: int,
                                            step: str) -> None:
    """Every agent replaced mid-run by a fresh one restored from a pickled snapshot: the
    whole trajectory and every counter equal the undisturbed run's."""
    sc, rc = _scenario(tmp_path, name, duration)
    plain = simulate_lockstep(sc, rc, step=step)
    counters: list[tuple] = []

    def swap(k: int, agents: list) -> None:
        if k != at:
            return
        from nhfleet.agents.sampled import SampledAgent
        for n, a in enumerate(agents):
            blob = pickle.dumps(a.snapshot())
            fresh = SampledAgent(a.robot, sc.law.adjacency[n], sc.law.p[n], sc.law.q[n],
                                 sc.law.k[n], sc.transform, sc.q0[n],
                                 None if sc.offsets is None else sc.offsets[n],
                                 hold=rc.hold, period=rc.period_s, nu_limit=sc.nu_limit,
                                 rtol=rc.rtol, atol=rc.atol, foh_horizon=a.horizon, step=step)
            fresh.restore(pickle.loads(blob))
            assert np.array_equal(fresh.z(), a.z()) and np.array_equal(fresh.nu(), a.nu())
            agents[n] = fresh

    def count(k: int, agents: list) -> None:
        swap(k, agents)
        counters.append(tuple((a.nfev, a.stale_periods, a.deferred_periods) for a in agents))

    restored = simulate_lockstep(sc, rc, step=step, on_period=count)
    assert np.array_equal(plain.z, restored.z)
    assert np.array_equal(plain.q, restored.q)
    assert plain.nfev == restored.nfev
    assert plain.delivered == restored.delivered


def test_snapshot_is_a_copy_and_refuses_another_robot(tmp_path) -> None:
    """A later step leaves a snapshot unchanged; a snapshot of robot 2 is refused by 1."""
    sc, rc = _scenario(tmp_path, "paper-case1-eq22", 0.2)
    agents: list = []
    simulate_lockstep(sc, rc, on_period=lambda k, a: agents.append(a) if k == 3 else None)
    a1, a2 = agents[0][0], agents[0][1]
    snap = a1.snapshot()
    before = pickle.dumps(snap)
    a1.step()
    assert pickle.dumps(snap) == before
    with pytest.raises(ValueError, match="robot 2"):
        a1.restore(a2.snapshot())


def test_checkpoint_file_keeps_the_newest_whole_record(tmp_path) -> None:
    """Two slots, a counter and a CRC: a record torn by a kill mid-write leaves the one
    before it; a reopened file (a restarted agent) never overwrites the newest record."""
    from nhfleet.agents.checkpoint import SLOT_BYTES, CheckpointFile, read_checkpoint

    path = tmp_path / "robot-1.ckpt"
    assert read_checkpoint(path) is None
    ck = CheckpointFile(path)
    for r in range(5):
        ck.save(b"round %d" % r * (r + 1))
    assert read_checkpoint(path) == b"round 4" * 5
    ck.close()
    again = CheckpointFile(path)  # a restart: the next record goes to the other slot
    again.save(b"round 5")
    assert read_checkpoint(path) == b"round 5"
    # tear the newest record (its payload half written): the one before it is the checkpoint
    slot = again.counter % 2
    with open(path, "r+b") as fh:
        fh.seek(slot * SLOT_BYTES + 24 + 3)
        fh.write(b"\xff")
    assert read_checkpoint(path) == b"round 4" * 5
    again.close()
