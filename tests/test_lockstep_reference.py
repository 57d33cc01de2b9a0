"""Networked lockstep fleets compute today what they computed before the wire changed.

The arrays under ``tests/data/lockstep-*.npz`` were recorded with ``nhfleet run --clock
lockstep`` on the code of main before schema v2 (one bundle per robot and period; rounds
of periods under lookahead, issue 16). The transport changes, not what a robot computes:
every recorded array must be identical, bit for bit (``np.array_equal``).

Regenerate (only ever from code known to compute the reference):
``python tests/test_lockstep_reference.py --record``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from runtime_helpers import CONFIGS, run_fleet

from nhfleet.generate import generate
from nhfleet.runfiles import read_summary, read_trajectory

pytestmark = pytest.mark.fleet

DATA = Path(__file__).resolve().parent / "data"
#: The arrays compared (what the robots computed, not when it was put).
KEYS = ("t", "z", "q", "u", "nu")
#: The lossy network of the ring case: loss, bursts, jitter (so a lookahead below tau).
LOSSY = {"loss_probability": 0.1, "jitter_s": 0.01,
         "gilbert_elliott": {"p_good_to_bad": 0.05, "p_bad_to_good": 0.3}}


def _config(tmp: Path, case: str) -> tuple[Path, list[str]]:
    """The scenario file and extra ``nhfleet run`` options of one recorded case."""
    if case == "case1-eq22":
        return CONFIGS / "paper-case1-eq22.toml", ["--duration", "4"]
    if case == "case2-eq31-tau0.5":
        return CONFIGS / "paper-case2-eq31-tau0.5.toml", ["--duration", "4"]
    if case == "ring8-lossy":
        base = tmp / "ring8.toml"
        base.write_text(generate(robots=8, graph="ring-chords", degree=4, law=31, delay=0.1,
                                 duration=2.0, seed=3, name="ring8-lossy"))
        text = base.read_text() + "\n[network]\n" + "".join(
            f"{k} = {v}\n" for k, v in LOSSY.items() if not isinstance(v, dict))
        text += "gilbert_elliott = { p_good_to_bad = 0.05, p_bad_to_good = 0.3 }\n"
        base.write_text(text)
        return base, []
    raise KeyError(case)


CASES = ("case1-eq22", "case2-eq31-tau0.5", "ring8-lossy")


def _run(tmp: Path, case: str) -> dict[str, np.ndarray]:
    cfg, extra = _config(tmp, case)
    out = tmp / f"run-{case}"
    proc = run_fleet(cfg, out, "--clock", "lockstep", "--hold", "foh", "--period", "0.02",
                     *extra, tag=f"ref-{case}")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rec = read_summary(out)["recording"]
    assert rec["complete"] and rec["missing_samples"] == 0, rec
    tr = read_trajectory(out)
    return {k: tr[k] for k in KEYS}


#: Where this machine's floating point differs from the recording machine's: how far a run
#: may be from the recording (``np.allclose``; the wheel inputs ``nu`` divide by the
#: singular margins and carry a last-bit difference furthest: 5e-7 in the lossy ring).
OTHER_ARITHMETIC_RTOL, OTHER_ARITHMETIC_ATOL = 1e-6, 1e-9


def _simulated(tmp: Path, case: str) -> dict[str, np.ndarray]:
    """z and q of the case in one process on this machine, under the networked run's
    rules (:func:`nhfleet.net.lockstep.simulate_lockstep`: the same agent core, no
    transport)."""
    import dataclasses

    from nhfleet.net.config.runtime import load_runtime
    from nhfleet.net.config.scenario import load_scenario
    from nhfleet.net.lockstep import simulate_lockstep

    cfg, extra = _config(tmp, case)
    sc = load_scenario(cfg)
    if extra:
        sc = dataclasses.replace(sc, duration=float(extra[extra.index("--duration") + 1]))
    rc = dataclasses.replace(load_runtime(sc), clock="lockstep", hold="foh", period_s=0.02)
    run = simulate_lockstep(sc, rc)
    return {"z": run.z, "q": run.q}


@pytest.mark.parametrize("case", CASES)
def test_lockstep_trajectories_equal_the_recorded_arrays(tmp_path, case):
    """Bit for bit, where this machine computes what the recording machine computed.

    A machine's C library can round differently from the recording machine's (numpy's
    SIMD arctan2 did on an AMD EPYC with AVX-512, one ulp in a robot's initial angle, before
    the angles came from the C library: agents/libm.py): then no code can give the
    recorded bits, and the test asserts instead that the networked run equals the same core
    run in one process on this machine bit for bit (the transport changes nothing) and the
    recording within :data:`OTHER_ARITHMETIC_RTOL` and :data:`OTHER_ARITHMETIC_ATOL`.
    """
    with np.load(DATA / f"lockstep-{case}.npz") as data:
        want = {k: data[k] for k in KEYS}
    got = _run(tmp_path, case)
    sim = _simulated(tmp_path, case)
    for k in KEYS:
        assert got[k].shape == want[k].shape, (case, k)
    same_arithmetic = all(np.array_equal(sim[k], want[k]) for k in sim)
    if not same_arithmetic:
        import warnings

        warnings.warn(f"{case}: this machine's floating point does not reproduce the "
                      "recording: compared within a tolerance", stacklevel=1)
    for k in KEYS:
        if same_arithmetic:
            assert np.array_equal(got[k], want[k]), \
                f"{case}: {k} differs, max {np.nanmax(np.abs(got[k] - want[k])):.3g}"
        else:
            assert np.allclose(got[k], want[k], rtol=OTHER_ARITHMETIC_RTOL,
                               atol=OTHER_ARITHMETIC_ATOL, equal_nan=True), \
                f"{case}: {k} differs, max {np.nanmax(np.abs(got[k] - want[k])):.3g}"
    for k in sim:
        assert np.array_equal(got[k], sim[k]), \
            f"{case}: {k} differs from the in-process run of the same core, max " \
            f"{np.nanmax(np.abs(got[k] - sim[k])):.3g}"


def _record() -> None:  # pragma: no cover - run by hand
    import tempfile

    DATA.mkdir(exist_ok=True)
    for case in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            arrays = _run(Path(tmp), case)
        np.savez_compressed(DATA / f"lockstep-{case}.npz", **arrays)
        print(case, {k: v.shape for k, v in arrays.items()})


if __name__ == "__main__":
    if "--record" in sys.argv:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        _record()
