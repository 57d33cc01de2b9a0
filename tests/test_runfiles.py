"""``nhfleet.runfiles.load_run``: one loaded run (:class:`RunData`) for every tool."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from nhfleet.agents.chained import singular_margins

from nhfleet.runfiles import RunData, load_run

__all__: list[str] = []

T, N = 6, 3


def _arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    q = rng.uniform(-1.0, 1.0, (T, N, 5))
    return {
        "t": np.linspace(0.0, 0.5, T), "z": rng.normal(size=(T, N, 5)), "q": q,
        "nu": rng.normal(size=(T, N, 3)), "u": rng.normal(size=(T, N, 3)),
        "margin": np.stack(singular_margins(q), axis=-1), "robots": np.arange(1, N + 1),
    }


def _write(d: Path, arrays: dict[str, np.ndarray], summary: object = None) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    np.savez(d / "trajectory.npz", **arrays)
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    return d


@pytest.fixture
def arrays() -> dict[str, np.ndarray]:
    return _arrays(np.random.default_rng(7))


def test_loads_every_array_and_the_summary(tmp_path: Path, arrays: dict) -> None:
    extra = {"received": np.ones((T, N), bool), "saturated": np.zeros((T, N), bool),
             "publish_wall_s": np.full((T, N), 2.5), "hops": np.zeros(4)}
    run = load_run(_write(tmp_path, {**arrays, **extra}, {"scenario": "s"}))
    assert isinstance(run, RunData) and run.path == tmp_path
    for key in ("t", "z", "q", "nu", "u", "margin", "robots", "received", "saturated",
                "publish_wall_s"):
        np.testing.assert_array_equal(getattr(run, key), {**arrays, **extra}[key])
    assert run.t.dtype == np.float64 and run.received.dtype == np.bool_
    assert set(run.extra) == {"hops"}
    assert run.summary == {"scenario": "s"} and run.notes == ()
    assert run.n == N and run.robot_numbers == [1, 2, 3]
    assert not run.barred and run.offsets is None
    assert run.nonfinite_notes() == []
    with pytest.raises(AttributeError):
        run.z = None  # type: ignore[misc]  # frozen


def test_optional_arrays_are_none_and_margins_come_from_q(tmp_path: Path, arrays: dict
                                                          ) -> None:
    stored = arrays.pop("margin")
    del arrays["robots"], arrays["u"]
    run = load_run(_write(tmp_path, arrays))
    assert run.margin is None and run.u is None and run.robots is None
    assert run.received is None and run.publish_wall_s is None
    np.testing.assert_allclose(run.margins, stored)
    assert run.robot_numbers == [1, 2, 3]
    del arrays["q"]
    assert load_run(_write(tmp_path / "noq", arrays)).margins is None


def test_robot_numbers_are_checked_against_the_data(tmp_path: Path, arrays: dict) -> None:
    assert load_run(_write(tmp_path / "a", {**arrays, "robots": np.array([4, 5, 6])})
                    ).robot_numbers == [4, 5, 6]
    assert load_run(_write(tmp_path / "b", {**arrays, "robots": np.array([4, 5])})
                    ).robot_numbers == [1, 2, 3]
    only_t = load_run(_write(tmp_path / "c", {"t": arrays["t"], "robots": np.arange(1, 5)}))
    assert only_t.n == 4 and only_t.z is None


def test_formation_is_barred_with_offsets(tmp_path: Path, arrays: dict) -> None:
    offsets = [[0.0, 0.0], [3.0, 0.0], [3.0, 3.0]]
    run = load_run(_write(tmp_path / "a", arrays, {"formation": {"offsets_m": offsets}}))
    assert run.barred
    np.testing.assert_array_equal(run.offsets, offsets)
    from_config = load_run(_write(tmp_path / "b", arrays,
                                  {"config": {"formation": {"offsets_m": offsets}}}))
    assert from_config.barred and from_config.offsets is not None
    odd = load_run(_write(tmp_path / "c", arrays, {"formation": {"offsets_m": [1, 2, 3]}}))
    assert odd.barred and odd.offsets is None
    assert run.get("formation", "offsets_m") == offsets and run.get("nope", "x") is None


def test_nonfinite_samples_are_counted_with_the_first(tmp_path: Path, arrays: dict) -> None:
    arrays["nu"][2:4, 1, 0] = np.nan
    arrays["nu"][5, 0, 2] = np.inf
    arrays["z"][3, 2, 4] = np.nan
    run = load_run(_write(tmp_path, {**arrays, "robots": np.array([7, 8, 9])}))
    notes = run.nonfinite_notes()
    assert len(notes) == 2
    assert notes[0].startswith("`z` has 1 non-finite sample (first at t = 0.3 s, robot 9)")
    assert notes[1].startswith("`nu` has 3 non-finite samples (first at t = 0.2 s, robot 8)")
    assert run.nonfinite_notes(("q",)) == []


@pytest.mark.parametrize("text, note", [
    (None, "`summary.json` is missing"),
    ("{not json", "`summary.json` is not valid JSON"),
    ("[1, 2]", "`summary.json` is not a JSON object"),
])
def test_a_bad_summary_is_a_note(tmp_path: Path, arrays: dict, text: str | None,
                                 note: str) -> None:
    _write(tmp_path, arrays)
    if text is not None:
        (tmp_path / "summary.json").write_text(text)
    run = load_run(tmp_path)
    assert run.summary == {}
    assert len(run.notes) == 1 and run.notes[0].startswith(note)


def test_not_a_run_directory(tmp_path: Path, arrays: dict) -> None:
    with pytest.raises(FileNotFoundError, match=r"trajectory\.npz: no trajectory; is .* a run"):
        load_run(tmp_path)
    del arrays["t"]
    with pytest.raises(ValueError, match="has no time array 't'"):
        load_run(_write(tmp_path / "not", arrays))


@pytest.mark.parametrize("content", [b"", b"not an archive", b"PK\x03\x04truncated"])
def test_a_malformed_trajectory_names_the_file(tmp_path: Path, content: bytes) -> None:
    (tmp_path / "trajectory.npz").write_bytes(content)
    with pytest.raises(ValueError, match=r"trajectory\.npz: not a readable \.npz archive"):
        load_run(tmp_path)


def test_a_bare_npy_is_not_an_archive(tmp_path: Path) -> None:
    with (tmp_path / "trajectory.npz").open("wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(ValueError, match=r"not a readable \.npz archive"):
        load_run(tmp_path)


def test_arrays_must_match_the_time_grid(tmp_path: Path, arrays: dict) -> None:
    with pytest.raises(ValueError, match=r"array 'nu' has shape \(5, 3, 3\)"):
        load_run(_write(tmp_path / "a", {**arrays, "nu": arrays["nu"][:-1]}))
    with pytest.raises(ValueError, match="time array 't' has shape"):
        load_run(_write(tmp_path / "b", {**arrays, "t": np.zeros((T, 2))}))
    with pytest.raises(ValueError, match="array 'z' is not numeric"):
        load_run(_write(tmp_path / "c", {**arrays, "z": np.full((T, N, 5), "x")}))
