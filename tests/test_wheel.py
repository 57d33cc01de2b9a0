"""The package as a new user gets it: a wheel built from the checkout, installed into a fresh
venv, run from an empty folder outside the checkout.

``pip wheel . --no-deps``, then ``pip install`` of that wheel (its dependencies from pip's
usual sources and cache) into a new virtual environment; from an empty folder, with no
``PYTHONPATH``: ``nhfleet paper`` (the paper's scenarios are package data), ``nhfleet check``
and ``nhfleet reference`` of ``configs/paper-case1-eq22.toml`` (a path naming no file there:
the shipped scenario), and a short ``nhfleet run`` of it. The wheel claims one top-level name,
``nhfleet``: no ``agents``, ``net`` or ``bridge`` lands in site-packages, and every module of
the checkout's folders is in it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from nhfleet.agents import cstep
from runtime_helpers import REPO, free_port, kill_all, unique_prefix

pytestmark = pytest.mark.fleet  # builds a wheel, makes a venv, runs a fleet from it

#: The checkout's folders and the names they are installed under (pyproject.toml).
FOLDERS = {"nhfleet": "nhfleet", "agents": "nhfleet/agents", "net": "nhfleet/net",
           "bridge": "nhfleet/bridge", "configs": "nhfleet/configs"}


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 300
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _checkout_files() -> set[str]:
    """Where each module and shipped scenario of the checkout lands in the wheel."""
    out = set()
    for folder, installed in FOLDERS.items():
        for path in (REPO / folder).rglob("*"):
            if path.suffix in (".py", ".toml") and "__pycache__" not in path.parts:
                if folder == "nhfleet" and path.relative_to(REPO / folder).parts[0] in FOLDERS:
                    continue
                out.add(f"{installed}/{path.relative_to(REPO / folder).as_posix()}")
    return out


def test_the_wheel_installs_cleanly_and_runs_from_an_empty_folder(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME", "NHFLEET_STEP")}
    wheels, venv, empty = tmp_path / "wheels", tmp_path / "venv", tmp_path / "empty"
    empty.mkdir()
    # from a clean copy of the working tree, as from a fresh clone: a stale build/ of the
    # checkout (a module since moved away) must not ride along
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", "*.so", ".*_cache",
        ".hypothesis", "runs"))
    built = _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q",
                  "-w", str(wheels)], tmp_path, env)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = wheels.glob("nhfleet-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    tops = {n.split("/", 1)[0] for n in names}
    assert tops == {"nhfleet", "-".join(wheel.name.split("-")[:2]) + ".dist-info"}, tops
    if cstep.available():  # built here: the wheel carries the compiled step too
        assert any(n.startswith("nhfleet/agents/_cstep") and n.endswith(".so") for n in names)
    expected = _checkout_files()
    missing = expected - names
    assert not missing, f"not in the wheel (pyproject.toml packages?): {sorted(missing)}"
    extra = {n for n in names if n.endswith((".py", ".toml"))} - expected
    assert not extra, f"in the wheel but not in the checkout: {sorted(extra)}"

    made = _run([sys.executable, "-m", "venv", str(venv)], tmp_path, env)
    assert made.returncode == 0, made.stderr
    installed = _run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q",
                      str(wheel)], tmp_path, env, timeout=900)
    assert installed.returncode == 0, installed.stderr[-2000:]
    (site,) = (venv / "lib").glob("python3*/site-packages")
    for generic in ("agents", "net", "bridge", "configs"):
        assert not (site / generic).exists() and not (site / f"{generic}.py").exists(), generic
    assert (site / "nhfleet" / "agents" / "law.py").is_file()

    nhfleet = str(venv / "bin" / "nhfleet")
    where = _run([str(venv / "bin" / "python"), "-c",
                  "import nhfleet, nhfleet.agents.law as law; print(nhfleet.__file__, "
                  "law.__file__)"], empty, env)
    assert where.returncode == 0 and str(REPO) not in where.stdout, where
    assert all(p.startswith(str(site)) for p in where.stdout.split()), where.stdout

    paper = _run([nhfleet, "paper", "--out", "paper"], empty, env, timeout=600)
    assert paper.returncode == 0, paper.stdout[-1000:] + paper.stderr[-2000:]
    assert (empty / "paper" / "README.md").is_file()
    assert (empty / "paper" / "runs" / "paper-case1-eq17" / "summary.json").is_file()

    case = "configs/paper-case1-eq22.toml"  # no such file here: the shipped scenario
    checked = _run([nhfleet, "check", case], empty, env)
    assert checked.returncode == 0, checked.stderr
    ref = _run([nhfleet, "reference", case, "--out", "ref"], empty, env)
    assert ref.returncode == 0, ref.stderr
    assert (empty / "ref" / "trajectory.npz").is_file()

    port, prefix = free_port(), unique_prefix("wheel")
    try:
        run = _run([nhfleet, "run", case, "--duration", "2", "--out", "run", "--quiet",
                    "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix], empty, env,
                   timeout=240)
    finally:
        kill_all(prefix, f"127.0.0.1:{port}")
    assert run.returncode == 0, run.stdout[-1000:] + run.stderr[-2000:]
    assert (empty / "run" / "summary.json").is_file()
    # nothing was written outside the empty folder's own outputs
    assert sorted(p.name for p in empty.iterdir()) == ["paper", "ref", "run"]
