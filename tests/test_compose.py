"""`nhfleet compose` without an engine: the file's structure and the one process table.

What the file does on a real Docker engine is tests/test_docker.py; here, what needs no
engine: every service command parses, the commands are exactly those `nhfleet run` starts
(captured from a real run), the per-run names, ports and mounts.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from nhfleet.agents.errors import ConfigError
from runtime_helpers import CONFIGS, REPO, free_port, kill_all, unique_prefix

from nhfleet.cli import build_parser, main
from nhfleet.commands import FLEET
from nhfleet.compose import (
    RUN_DIR_SERVICE,
    RUN_IN_CONTAINER,
    SCENARIO_IN_CONTAINER,
    ZENOH_CONFIG_IN_CONTAINER,
    bridge_link,
    parse_robots,
)

CONFIG = CONFIGS / "paper-case1-eq22.toml"


def _compose(tmp_path: Path, *extra: str, name: str = "compose.json") -> dict:
    out = tmp_path / name
    assert main(["compose", str(CONFIG), "--out", str(out), *extra]) == 0
    return json.loads(out.read_text())


def test_one_service_per_process_and_each_command_parses(tmp_path: Path) -> None:
    doc = _compose(tmp_path, "--clock", "realtime")
    services = dict(doc["services"])
    assert set(services) == {"router", "emulator", "recorder", RUN_DIR_SERVICE,
                             *(f"agent-{i}" for i in range(1, 5))}
    run_dir = services.pop(RUN_DIR_SERVICE)  # one-shot: the run directory to the services
    assert run_dir["user"] == "0:0" and run_dir["network_mode"] == "none"
    assert run_dir["entrypoint"][:2] == ["python3", "-c"] and "os.chown" in run_dir["entrypoint"][2]
    for name, svc in services.items():
        cmd = svc["command"]  # the image's entry point is `nhfleet`
        args = build_parser(cmd).parse_args(cmd)  # SystemExit on a bad command
        assert args.command == cmd[0]
        assert svc["pull_policy"] == "never" and svc["init"] is True
        if name != "router":
            assert args.config == SCENARIO_IN_CONTAINER
            assert args.connect == ["tcp/router:7447"]
            assert args.clock == "realtime"
            assert svc["depends_on"]["router"] == {"condition": "service_healthy"}
            assert any(v.endswith(f":{SCENARIO_IN_CONTAINER}:ro") for v in svc["volumes"])
    assert services["agent-3"]["command"][-2:] == ["--robot", "3"]
    assert "healthcheck" in services["router"]
    assert "ports" not in services["router"]  # the whole fleet in one file: nothing published
    assert services["emulator"]["cap_add"] == ["SYS_NICE"]
    assert services["recorder"]["depends_on"][RUN_DIR_SERVICE] == {
        "condition": "service_completed_successfully"}
    assert "build" in next(iter(services.values()))


@pytest.mark.parametrize(("table", "inside", "link"), [
    ("tcp:127.0.0.1:5760", "tcp:host.docker.internal:5760",
     {"extra_hosts": ["host.docker.internal:host-gateway"]}),
    ("udpout:localhost:14550", "udpout:host.docker.internal:14550",
     {"extra_hosts": ["host.docker.internal:host-gateway"]}),
    ("tcp:192.168.1.10:5760", "tcp:192.168.1.10:5760", {}),
    ("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550", {"ports": ["14550:14550/udp"]}),
    ("udpin:127.0.0.1:14551", "udpin:0.0.0.0:14551",
     {"ports": ["127.0.0.1:14551:14551/udp"]}),
    ("tcpin:0.0.0.0:5770", "tcpin:0.0.0.0:5770", {"ports": ["5770:5770/tcp"]}),
    ("udpin:localhost:14552", "udpin:0.0.0.0:14552",
     {"ports": ["127.0.0.1:14552:14552/udp"]}),
])
def test_a_bridges_link_as_its_container_sees_it(table: str, inside: str, link: dict) -> None:
    assert bridge_link(table) == (inside, link)


def test_a_serial_bridge_gets_its_device_and_group() -> None:
    inside, link = bridge_link("/dev/ttyNHTEST0,57600")  # not on this host
    assert inside == "/dev/ttyNHTEST0,57600"
    assert link == {"devices": ["/dev/ttyNHTEST0:/dev/ttyNHTEST0"], "group_add": ["dialout"]}
    for bad in ("somewhere", "udpin:::14550"):
        with pytest.raises(ConfigError, match=r"\[\[bridge\]\] mavlink.*PROTO:HOST:PORT"):
            bridge_link(bad)
    for bad in ("udpbcast:192.168.1.255:14550", "wsserver:0.0.0.0:5760"):
        with pytest.raises(ConfigError, match=r"cannot|not a link.*--robots"):
            bridge_link(bad)


def test_a_bridge_table_is_a_service_beside_its_agent(tmp_path: Path) -> None:
    import tomli_w
    from config_helpers import load_toml

    data = load_toml("paper-case1-eq22")
    data["runtime"] = {"clock": "realtime"}
    key = tmp_path / "rover.key"
    key.write_bytes(bytes(range(32)))
    data["bridge"] = [{"robot": 2, "mavlink": "udpin:0.0.0.0:14550",
                       "signing_key": str(key)}]
    cfg = tmp_path / "bridged.toml"
    cfg.write_text(tomli_w.dumps(data))
    out = tmp_path / "c.json"
    assert main(["compose", str(cfg), "--out", str(out)]) == 0
    services = json.loads(out.read_text())["services"]
    b = services["bridge-2"]
    args = build_parser(b["command"]).parse_args(b["command"])
    assert args.command == "bridge" and args.robot == 2
    assert args.mavlink == "udpin:0.0.0.0:14550" and b["ports"] == ["14550:14550/udp"]
    assert args.tlog == f"{RUN_IN_CONTAINER}/bridge-2.tlog"
    assert args.signing_key == "/fleet/bridge-2.key"
    assert any(v.endswith(":/fleet/bridge-2.key:ro") for v in b["volumes"])
    assert any(v.endswith(f":{RUN_IN_CONTAINER}") for v in b["volumes"])
    # a split file holds the bridges of its own agents only
    part = tmp_path / "part.json"
    assert main(["compose", str(cfg), "--out", str(part), "--services", "agents",
                 "--robots", "1", "--connect", "tcp/core:7447"]) == 0
    assert "bridge-2" not in json.loads(part.read_text())["services"]
    # bridges drive on the wall clock: a lockstep file is refused, naming the fix
    assert main(["compose", str(cfg), "--out", str(out), "--clock", "lockstep"]) == 2


def test_split_across_hosts(tmp_path: Path) -> None:
    doc = _compose(tmp_path, "--services", "agents", "--robots", "2-3",
                   "--connect", "tcp/fleet-core.example:7447")
    assert set(doc["services"]) == {"agent-2", "agent-3"}
    cmd = doc["services"]["agent-2"]["command"]
    assert cmd[cmd.index("--connect") + 1] == "tcp/fleet-core.example:7447"
    assert "depends_on" not in doc["services"]["agent-2"] or \
        doc["services"]["agent-2"]["depends_on"] == {}
    core = _compose(tmp_path, "--services", "router,emulator,recorder", name="core.json")
    assert core["services"]["router"]["ports"] == ["7447:7447"]  # a split needs the port
    local = _compose(tmp_path, "--services", "router,emulator,recorder", "--publish",
                     "127.0.0.1:7999", name="core2.json")
    assert local["services"]["router"]["ports"] == ["127.0.0.1:7999:7447"]
    assert parse_robots("1-2,4", 4) == [1, 2, 4]
    with pytest.raises(ValueError, match=r"numbered 1\.\.4"):
        parse_robots("3-5", 4)


def test_each_file_its_own_project_and_run_directory(tmp_path: Path) -> None:
    a = _compose(tmp_path, name="a.json")
    b = _compose(tmp_path, name="b.json")
    assert a["name"] != b["name"]
    assert a["x-nhfleet"]["run_dir"] != b["x-nhfleet"]["run_dir"]
    for doc in (a, b):
        run_dir = Path(doc["x-nhfleet"]["run_dir"])
        # writing the file creates nothing (issue 18: no empty runs/... folder per call);
        # at `up`, the run-dir service hands the directory Docker makes to the services
        assert not run_dir.exists() and not (tmp_path / "runs").exists()
        assert any(v == f"{run_dir}:{RUN_IN_CONTAINER}" or v.endswith(f":{RUN_IN_CONTAINER}")
                   for v in doc["services"][RUN_DIR_SERVICE]["volumes"])
        rec = doc["services"]["recorder"]
        assert any(v.endswith(f":{RUN_IN_CONTAINER}") for v in rec["volumes"])


def test_zenoh_config_mounted_into_every_service(tmp_path: Path) -> None:
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text('{ metadata: { site: "compose-test" } }\n')
    doc = _compose(tmp_path, "--zenoh-config", str(zconf))
    for name, svc in doc["services"].items():
        if name == RUN_DIR_SERVICE:  # no fleet process: it only hands over the run directory
            continue
        assert f"./zenoh.json5:{ZENOH_CONFIG_IN_CONTAINER}:ro" in svc["volumes"]
        cmd = svc["command"]
        assert cmd[cmd.index("--zenoh-config") + 1] == ZENOH_CONFIG_IN_CONTAINER


_CAPTURE = """
import json, sys
from nhfleet import launcher
seen = []
start = launcher.Fleet.start
def recording_start(self, name, argv, *args, **kwargs):
    seen.append([name, list(argv)])
    return start(self, name, argv, *args, **kwargs)
launcher.Fleet.start = recording_start
code = launcher.main(sys.argv[2:])
open(sys.argv[1], "w").write(json.dumps(seen))
sys.exit(code)
"""


@pytest.mark.fleet
def test_compose_runs_exactly_the_launchers_commands(tmp_path: Path) -> None:
    """One process table: a real `nhfleet run`'s children, captured, against the file."""
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text('{ metadata: { site: "table-test" } }\n')
    port, prefix = free_port(), unique_prefix("table")
    opts = ["--duration", "0.4", "--prefix", prefix, "--zenoh-config", str(zconf)]
    out, seen = tmp_path / "run", tmp_path / "seen.json"
    try:
        res = subprocess.run([sys.executable, "-c", _CAPTURE, str(seen), str(CONFIG), "--out",
                              str(out), "--listen", f"tcp/127.0.0.1:{port}", "--quiet", *opts],
                             cwd=REPO, capture_output=True, text=True, timeout=120)
    finally:
        kill_all(prefix, f"127.0.0.1:{port}")
    assert res.returncode == 0, res.stderr
    launched = dict(json.loads(seen.read_text()))
    doc = _compose(tmp_path, *opts)

    def as_container(arg: str) -> str:
        return {str(CONFIG.resolve()): SCENARIO_IN_CONTAINER, str(out): RUN_IN_CONTAINER,
                str(zconf): ZENOH_CONFIG_IN_CONTAINER,
                f"tcp/127.0.0.1:{port}": "tcp/router:7447"}.get(arg, arg)

    assert set(launched) == set(doc["services"]) - {RUN_DIR_SERVICE}
    for name, argv in launched.items():
        role = "agent" if name.startswith("agent-") else name
        assert argv[:2] == ["-m", FLEET[role].module]
        mapped = [as_container(a) for a in argv[2:]]
        if role == "router":  # the router listens on every interface of its container
            mapped[mapped.index("--listen") + 1] = "tcp/0.0.0.0:7447"
        assert doc["services"][name]["command"] == [FLEET[role].name, *mapped], name
