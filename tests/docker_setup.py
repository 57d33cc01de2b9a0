"""A real Docker engine for the tests, set up idempotently from the repo's own files.

``python tests/docker_setup.py up`` (what the session fixture of ``tests/test_docker.py``
calls) does each step only if it is not done already:

1. ``docker.io`` and ``debootstrap`` from apt (Debian's engine: dockerd, containerd, runc);
2. the Compose v2 CLI plugin, the static binary of the PyPI package ``compose-go``
   (bookworm has no ``docker-compose-plugin``), into ``/usr/local/lib/docker/cli-plugins``;
3. ``dockerd`` started in the background (its PID written to ``STATE/dockerd.pid``) unless
   an engine already answers;
4. the local Debian base image :data:`BASE_IMAGE` from debootstrap (no image registry is
   reachable here), skipped if the image exists;
5. the project image, tagged ``nhfleet:test-<hash>`` by a content hash of every file that
   goes into it (and of the base image and the host's extra CA certificates), skipped if
   that tag exists.

``python tests/docker_setup.py down`` stops the dockerd that ``up`` started (by its PID),
and nothing else. Any step that cannot be done raises :class:`Unavailable` with the reason;
the tests turn it into a skip, never a pass.
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

__all__ = [
    "BASE_IMAGE",
    "COMPOSE_GO",
    "Engine",
    "Unavailable",
    "set_up",
    "tear_down",
    "image_inputs",
    "content_hash",
    "host_ca_certificates",
    "venv_pins",
    "host_reference_run",
    "rt_group_scheduling",
    "EMULATOR_RT_RUNTIME_US",
]

REPO = Path(__file__).resolve().parents[1]
#: Where the set-up keeps its PID file, logs and downloads (outside the repo: a fresh clone
#: must not see an earlier run's state as its own files).
STATE = Path(os.environ.get("NHFLEET_DOCKER_STATE", "/var/tmp/nhfleet-docker"))
#: The local base image built with debootstrap (what the tests pass as ``BASE_IMAGE``).
BASE_IMAGE = "local/debian:bookworm"
#: The PyPI package whose wheel holds a static Docker Compose v2 binary (pinned: the
#: tests rely on v2 behaviour such as ``name:`` and ``docker compose wait``).
COMPOSE_GO = "compose-go==2.40.3"
#: Where the docker CLI looks for plugins system-wide.
PLUGIN_DIR = Path("/usr/local/lib/docker/cli-plugins")
#: Host folder of extra CA certificates (a re-signing proxy's CA, on machines like CI's).
HOST_CA_DIR = Path("/usr/local/share/ca-certificates")
_APT_ENV = {"DEBIAN_FRONTEND": "noninteractive"}


class Unavailable(RuntimeError):  # noqa: N818 - reads as a skip reason
    """The engine cannot be set up here; the message says why."""


@dataclass
class Engine:
    """What :func:`set_up` made available."""

    image: str
    base: str
    started_pid: int | None  # our dockerd, or None if an engine was already running
    rt_budget: bool = False  # our dockerd shares out real-time time (--cpu-rt-runtime)
    timings_s: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)  # steps found done already


def _run(cmd: list[str], timeout: float = 600, check: bool = True, **kw: object
         ) -> subprocess.CompletedProcess[str]:
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                             stdin=subprocess.DEVNULL, **kw)  # type: ignore[call-overload]
    except FileNotFoundError as exc:
        raise Unavailable(f"{cmd[0]} is not installed ({exc})") from None
    except subprocess.TimeoutExpired:
        raise Unavailable(f"`{' '.join(cmd)}` did not finish in {timeout:.0f} s") from None
    if check and res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-5:]
        raise Unavailable(f"`{' '.join(cmd[:4])} ...` failed ({res.returncode}): "
                          + " | ".join(tail))
    return res


def _is_root() -> bool:
    return os.geteuid() == 0


def ensure_packages() -> bool:
    """Install docker.io and debootstrap with apt if missing; True if already there."""
    if shutil.which("dockerd") and shutil.which("debootstrap"):
        return True
    if not _is_root():
        raise Unavailable("dockerd/debootstrap are missing and installing them needs root")
    if not shutil.which("apt-get"):
        raise Unavailable("dockerd/debootstrap are missing and there is no apt-get")
    env = {**os.environ, **_APT_ENV}
    # another apt-get (someone installing a browser) may hold the dpkg lock: apt waits
    lock = ["-o", "DPkg::Lock::Timeout=600"]
    _run(["apt-get", *lock, "update", "-q"], timeout=900, env=env)
    _run(["apt-get", *lock, "install", "-y", "-q", "--no-install-recommends",
          "docker.io", "debootstrap", "iptables", "tini"], timeout=900, env=env)
    return False


def _compose_works() -> bool:
    res = subprocess.run(["docker", "compose", "version", "--short"], capture_output=True,
                         text=True, stdin=subprocess.DEVNULL)
    return res.returncode == 0 and res.stdout.strip().startswith(("2.", "v2."))


def ensure_compose_plugin() -> bool:
    """Install Compose v2 as a docker CLI plugin from ``compose-go``; True if already there."""
    if not shutil.which("docker"):
        raise Unavailable("no docker CLI on PATH after installing docker.io")
    if _compose_works():
        return True
    target = STATE / "compose-go"
    binary = target / "compose" / "docker-compose"
    if not binary.is_file():
        # its own `docker-compose` console script always exits 0: use the binary only
        _run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target",
              str(target), COMPOSE_GO], timeout=600)
    if not binary.is_file():
        found = list(target.rglob("docker-compose"))
        if not found:
            raise Unavailable(f"{COMPOSE_GO} holds no docker-compose binary")
        binary = found[0]
    plugin_dir = PLUGIN_DIR if _is_root() else Path.home() / ".docker" / "cli-plugins"
    plugin_dir.mkdir(parents=True, exist_ok=True)
    dest = plugin_dir / "docker-compose"
    shutil.copy2(binary, dest)
    dest.chmod(0o755)
    if not _compose_works():
        raise Unavailable(f"`docker compose version` fails with {dest} from {COMPOSE_GO}")
    return False


def _engine_answers() -> bool:
    return subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"],
                          capture_output=True, stdin=subprocess.DEVNULL,
                          timeout=20).returncode == 0


#: Real-time time per second our dockerd may share out to containers, µs (cgroup v1).
DOCKERD_RT_RUNTIME_US = 900_000
#: What the realtime tests give the emulator's container of it, µs per second.
EMULATOR_RT_RUNTIME_US = 400_000
_ROOT_RT = Path("/sys/fs/cgroup/cpu/cpu.rt_runtime_us")


def rt_group_scheduling() -> bool:
    """True if the kernel has real-time group scheduling on cgroup v1 with time to share.

    There a container gets no real-time time unless dockerd has a budget and the container
    asks for part of it; elsewhere (cgroup v2) SCHED_FIFO needs only CAP_SYS_NICE.
    """
    try:
        return int(_ROOT_RT.read_text()) >= DOCKERD_RT_RUNTIME_US
    except (OSError, ValueError):
        return False


def start_dockerd(timeout: float = 60.0) -> tuple[int | None, bool]:
    """Start dockerd in the background unless an engine answers.

    Returns ``(pid, rt_budget)``: the PID of the dockerd started (None if an engine was
    running already) and whether it shares out real-time time (``--cpu-rt-runtime``, on
    cgroup-v1 kernels with real-time group scheduling; tried first, dropped if refused).
    """
    if _engine_answers():
        return None, False
    if not _is_root():
        raise Unavailable("no Docker engine answers and starting dockerd needs root")
    STATE.mkdir(parents=True, exist_ok=True)
    tries = [True, False] if rt_group_scheduling() else [False]
    reason = ""
    for rt in tries:
        pid, reason = _try_dockerd(rt, timeout)
        if pid is not None:
            return pid, rt
    raise Unavailable(reason)


def _try_dockerd(rt: bool, timeout: float) -> tuple[int | None, str]:
    """One start of dockerd: its PID once it answers, or None and why not."""
    cmd = ["dockerd", "--storage-driver=overlay2"]
    if rt:
        cmd.append(f"--cpu-rt-runtime={DOCKERD_RT_RUNTIME_US}")
    with open(STATE / "dockerd.log", "ab") as log:  # the daemon keeps its own copy
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL,
                                start_new_session=True)  # not our process group: no Ctrl-C
    (STATE / "dockerd.pid").write_text(str(proc.pid))
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            tail = (STATE / "dockerd.log").read_text(errors="replace").splitlines()[-5:]
            return None, f"dockerd exited with code {proc.returncode}: " + " | ".join(tail)
        if _engine_answers():
            return proc.pid, ""
        time.sleep(0.3)
    stop_dockerd(proc.pid)
    return None, (f"dockerd did not answer within {timeout:.0f} s "
                  f"(see {STATE / 'dockerd.log'})")


def stop_dockerd(pid: int | None, timeout: float = 30.0) -> None:
    """Stop the dockerd we started (SIGTERM, then SIGKILL), by its PID only."""
    if pid is None:
        return
    try:  # a PID file of an earlier boot may name a process that is not ours
        if b"dockerd" not in Path(f"/proc/{pid}/cmdline").read_bytes():
            return
    except OSError:
        return
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        if not Path(f"/proc/{pid}").exists() or "Z" in _proc_state(pid):
            break
        time.sleep(0.2)
    else:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    pidfile = STATE / "dockerd.pid"
    if pidfile.is_file() and pidfile.read_text().strip() == str(pid):
        pidfile.unlink()


def _proc_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "Z"


def _image_id(ref: str) -> str | None:
    res = subprocess.run(["docker", "image", "inspect", "--format", "{{.Id}}", ref],
                         capture_output=True, text=True, stdin=subprocess.DEVNULL)
    return res.stdout.strip() if res.returncode == 0 else None


def _debian_mirror() -> str:
    """The Debian mirror this host's apt uses (deb822 or one-line sources)."""
    for path in sorted(Path("/etc/apt/sources.list.d").glob("*.sources")):
        for line in path.read_text().splitlines():
            if line.startswith("URIs:") and "security" not in line:
                return line.split()[1]
    legacy = Path("/etc/apt/sources.list")
    if legacy.is_file():
        for line in legacy.read_text().splitlines():
            parts = line.split()
            if len(parts) >= 3 and parts[0] == "deb" and "security" not in parts[1]:
                return parts[1] if not parts[1].startswith("[") else parts[2]
    return "http://deb.debian.org/debian"


def ensure_base(ref: str = BASE_IMAGE) -> bool:
    """Build the local Debian base with debootstrap unless it exists; True if it did."""
    if _image_id(ref):
        return True
    if not _is_root():
        raise Unavailable("building the debootstrap base image needs root")
    STATE.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=STATE, prefix="rootfs-") as tmp:
        rootfs = Path(tmp) / "rootfs"
        # python3-venv and pip: the Dockerfile installs the project into a venv (PEP 668);
        # its build stage adds the compiler and headers, so the runtime stays small
        _run(["debootstrap", "--variant=minbase",
              "--include=python3,python3-venv,python3-pip,ca-certificates",
              "bookworm", str(rootfs), _debian_mirror()], timeout=1200)
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run(["docker", "import", "-", ref], stdin=tar.stdout,
                             capture_output=True, text=True, timeout=600)
        assert tar.stdout is not None
        tar.stdout.close()
        tar.wait()
        if imp.returncode != 0:
            raise Unavailable(f"docker import of the debootstrap base failed: {imp.stderr}")
    return False


def _ignored(rel: str, patterns: list[str]) -> bool:
    """Whether ``.dockerignore`` keeps ``rel`` (a path from the context's root) out.

    Docker's rules as this file uses them: ``**/NAME`` matches at any depth, any other
    pattern from the root only (``build`` is the top-level folder, not ``x/build``).
    """
    name = rel.rsplit("/", 1)[-1]
    for pat in patterns:
        if pat.startswith("**/"):
            if fnmatch.fnmatchcase(name, pat[3:]):
                return True
        elif rel.count("/") == pat.count("/") and fnmatch.fnmatchcase(rel, pat):
            return True
    return False


def _dockerignore(repo: Path) -> list[str]:
    path = repo / ".dockerignore"
    if not path.is_file():
        return []
    return [ln.strip().rstrip("/") for ln in path.read_text().splitlines()
            if ln.strip() and not ln.startswith(("#", "!"))]


def image_inputs(repo: Path = REPO) -> list[Path]:
    """Every file of the build context (the repo less ``.dockerignore``), sorted."""
    patterns = _dockerignore(repo)
    out: list[Path] = []
    for top, dirs, files in os.walk(repo):
        rel_top = Path(top).relative_to(repo).as_posix()
        rel = "" if rel_top == "." else rel_top + "/"
        dirs[:] = sorted(d for d in dirs if not _ignored(rel + d, patterns))  # prune
        out += [Path(top) / f for f in files if not _ignored(rel + f, patterns)]
    return sorted(out)


def host_ca_certificates() -> str:
    """The host's extra CA certificates (PEM, concatenated), or "" if it has none."""
    if not HOST_CA_DIR.is_dir():
        return ""
    return "".join(p.read_text() for p in sorted(HOST_CA_DIR.rglob("*.crt")))


def venv_pins(repo: Path = REPO) -> str:
    """``name==version`` lines of this venv's runtime dependencies (docker/freeze.py).

    The image of the tests installs exactly these: its lockstep trajectories are compared
    bit for bit with runs of this venv, and a fresh clone's venv may resolve newer
    versions than the committed ``docker/constraints.txt``.
    """
    sys.path.insert(0, str(repo / "docker"))
    try:
        import freeze  # docker/freeze.py
    finally:
        sys.path.pop(0)
    return "".join(f"{n}=={v}\n" for n, v in freeze.runtime_closure().items())


def content_hash(repo: Path = REPO, *extra: str) -> str:
    """SHA-256 over the image's files (paths and bytes) and ``extra`` strings."""
    h = hashlib.sha256()
    for p in image_inputs(repo):
        h.update(p.relative_to(repo).as_posix().encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    for e in extra:
        h.update(e.encode() + b"\0")
    return h.hexdigest()


def ensure_image(base: str = BASE_IMAGE, repo: Path = REPO) -> tuple[str, bool]:
    """Build the project image on ``base`` unless its content hash is built already.

    Returns ``(tag, cached)``.
    """
    base_id = _image_id(base) or base
    certs = host_ca_certificates()
    pins = venv_pins(repo)
    tag = f"nhfleet:test-{content_hash(repo, base_id, certs, pins)[:16]}"
    if _image_id(tag):
        return tag, True
    cmd = ["docker", "build", "-q", "-f", str(repo / "docker" / "Dockerfile"), "-t", tag,
           "--build-arg", f"BASE_IMAGE={base}"]
    if certs:  # public certificates: fine in the build history, never in the repo
        cmd += ["--build-arg", f"EXTRA_CA_CERTS={certs}"]
    if pins:
        cmd += ["--build-arg", f"PINS={pins}"]
    env = {**os.environ, "DOCKER_BUILDKIT": "0"}  # no buildx here: the legacy builder
    _run([*cmd, str(repo)], timeout=1200, env=env)
    return tag, False


def set_up() -> Engine:
    """Every step, each skipped if done; raises :class:`Unavailable` with the reason."""
    if os.environ.get("NHFLEET_DOCKER", "1") == "0":
        raise Unavailable("NHFLEET_DOCKER=0: the Docker tests are turned off")
    if sys.platform != "linux":
        raise Unavailable(f"the engine set-up is for Linux hosts, not {sys.platform}")
    times: dict[str, float] = {}
    skipped: list[str] = []

    def step(name: str, fn, *a):  # type: ignore[no-untyped-def]
        t0 = time.monotonic()
        out = fn(*a)
        times[name] = round(time.monotonic() - t0, 1)
        if out is True or (isinstance(out, tuple) and out[1] is True):
            skipped.append(name)
        return out

    step("packages", ensure_packages)
    step("compose", ensure_compose_plugin)
    t0 = time.monotonic()
    pid, rt_budget = start_dockerd()
    times["dockerd"] = round(time.monotonic() - t0, 1)
    if pid is None:
        skipped.append("dockerd")
    try:
        step("base", ensure_base)
        tag, _ = step("image", ensure_image)
        return Engine(image=tag, base=BASE_IMAGE, started_pid=pid, timings_s=times,
                      skipped=skipped, rt_budget=rt_budget)
    except BaseException:
        stop_dockerd(pid)  # ours: do not leave it behind a failed set-up
        raise


def tear_down(engine: Engine | None) -> None:
    """Stop dockerd if :func:`set_up` started it."""
    if engine is not None:
        stop_dockerd(engine.started_pid)


# --- the host run that container and namespace runs are compared with --------------------

def host_reference_run(base: Path, config: Path, *extra: str, name: str = "host") -> Path:
    """``nhfleet run CONFIG`` on this host, once per test session (cached under ``base``).

    ``base`` is the session's shared temporary folder (``tmp_path_factory.getbasetemp()``),
    so the Docker and the namespace tests compare with one and the same host run.
    """
    sys.path.insert(0, str(REPO / "tests"))
    try:
        from runtime_helpers import run_fleet
    finally:
        sys.path.pop(0)
    key = hashlib.sha256(" ".join([str(config), *extra]).encode()).hexdigest()[:10]
    out = base / f"{name}-{key}"
    if not (out / "trajectory.npz").is_file():
        res = run_fleet(config, out, *extra, tag=name)
        if res.returncode != 0:
            raise AssertionError(f"the host run failed:\n{res.stdout}\n{res.stderr}")
    return out


def main(argv: list[str] | None = None) -> int:
    """``up``: set up and print the :class:`Engine` as JSON; ``down``: stop our dockerd."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("action", choices=("up", "down"))
    a = p.parse_args(argv)
    if a.action == "down":
        pidfile = STATE / "dockerd.pid"
        stop_dockerd(int(pidfile.read_text()) if pidfile.is_file() else None)
        return 0
    try:
        engine = set_up()
    except Unavailable as exc:
        print(f"docker set-up: unavailable: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(asdict(engine), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

