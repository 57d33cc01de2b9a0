"""Ctrl-C in the first moments of a command, while its modules are still being imported
(numpy, scipy, matplotlib, Zenoh: up to a quarter of a second): exit 130, no traceback.

Each case starts ``python -m nhfleet ...`` and sends SIGINT as soon as the process has
mapped a library the command's imports load (read from ``/proc/<pid>/maps``), that is in
the middle of its imports; and once more at fixed delays across the first half second (a
Ctrl-C before Python has run any code of a package, in its own start-up, is Python's).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from config_helpers import CONFIGS

CASE1 = str(CONFIGS / "paper-case1-eq22.toml")

pytestmark = pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")


def _interrupted(argv: list[str], *, when_mapped: str | None = None,
                 delay: float = 0.0) -> subprocess.CompletedProcess[str]:
    proc = subprocess.Popen([sys.executable, "-m", "nhfleet", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20.0
    if when_mapped is not None:
        # after the exec (before it, the forked child's maps are this test's, numpy and all)
        proc_dir = Path(f"/proc/{proc.pid}")
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                if b"nhfleet" in (proc_dir / "cmdline").read_bytes() and \
                        when_mapped in (proc_dir / "maps").read_text():
                    break
            except OSError:
                pass
            time.sleep(0.0005)
    else:
        time.sleep(delay)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


#: The frames of a Ctrl-C before the handler is in place: ``python -m nhfleet``'s first
#: statement loading the module that installs it (nothing of a command has run yet).
_BEFORE_HANDLER = ('nhfleet/__main__.py", line 5,', 'nhfleet/interrupt.py"')


def _python_starting(stderr: str) -> bool:
    """A traceback of Python's own start (site, runpy), before any code of a package ran,
    or of the handler's own module still loading: a Ctrl-C there is the interpreter's to
    report, not nhfleet's."""
    if "init_import_site" in stderr:  # site.py and the .pth files it runs
        return True
    frames = [line for line in stderr.splitlines() if line.strip().startswith("File ")]
    return bool(frames) and all('"<frozen ' in f or any(b in f for b in _BEFORE_HANDLER)
                                for f in frames)


def test_the_handler_is_the_first_thing_python_m_nhfleet_loads() -> None:
    """What :data:`_BEFORE_HANDLER` forgives is only that first line."""
    main = (Path(__file__).resolve().parents[1] / "nhfleet" / "__main__.py").read_text()
    code = [line for line in main.splitlines()
            if line.strip() and not line.startswith(("#", '"""'))]
    assert code[:2] == ["from nhfleet.interrupt import quiet_imports", "quiet_imports()"]
    assert main.splitlines()[4] == code[0]  # line 5


def _quiet(res: subprocess.CompletedProcess[str], *, startup_ok: bool = False) -> None:
    if startup_ok and _python_starting(res.stderr):
        return
    assert "Traceback" not in res.stderr and "KeyboardInterrupt" not in res.stderr, res.stderr
    # 130: our own exit; -2: the signal came before Python had its handler; 0: too late
    assert res.returncode in (130, -signal.SIGINT, 0), (res.returncode, res.stderr)


@pytest.mark.parametrize(("argv", "library"), [
    (["check", CASE1], "_multiarray_umath"),
    (["reference", CASE1, "--out", "{tmp}/ref"], "_multiarray_umath"),
    (["animate", "{tmp}/none"], "_multiarray_umath"),
    (["run", CASE1, "--out", "{tmp}/run", "--quiet"], "zenoh"),
])
def test_ctrl_c_while_importing(tmp_path: Path, argv: list[str], library: str) -> None:
    res = _interrupted([a.format(tmp=tmp_path) for a in argv], when_mapped=library)
    _quiet(res)
    assert res.returncode in (130, -signal.SIGINT)  # it was interrupted, not finished


@pytest.mark.parametrize("delay", [0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5])
def test_ctrl_c_at_any_moment_of_the_start(tmp_path: Path, delay: float) -> None:
    _quiet(_interrupted(["reference", CASE1, "--out", str(tmp_path / "ref")], delay=delay),
           startup_ok=True)


_IMPORT_CUT = """
import os, signal, sys
from nhfleet.interrupt import quiet_imports
quiet_imports()
sys.path.insert(0, sys.argv[1])
try:
    import cut_module
    print("imported", cut_module.DONE)
    import time
    time.sleep(5)
    print("not interrupted")
except KeyboardInterrupt:
    print("interrupted after the import")
"""

#: A module that gets a Ctrl-C in the middle of its own code while threading cannot be
#: imported: as when the signal fell inside ``_weakrefset``, which threading imports
#: (CI, 2026-12-25: the handler's own ``import threading`` failed and the Ctrl-C came out
#: as a traceback from inside the import).
_CUT_MODULE = """
import os, signal, sys
saved = sys.modules.get("threading")
sys.modules["threading"] = None
os.kill(os.getpid(), signal.SIGINT)
sum(range(100000))  # the handler runs here, inside this import
if saved is None:
    del sys.modules["threading"]
else:
    sys.modules["threading"] = saved
DONE = True
"""


def test_ctrl_c_in_an_import_that_threading_needs_is_delivered_after_it(tmp_path: Path) -> None:
    """The handler imports nothing, so a Ctrl-C inside any import waits for its end."""
    (tmp_path / "cut_module.py").write_text(_CUT_MODULE)
    res = subprocess.run([sys.executable, "-c", _IMPORT_CUT, str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.stdout.split("\n")[:2] == ["imported True", "interrupted after the import"], \
        (res.stdout, res.stderr)
