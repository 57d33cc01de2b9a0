"""Security: ``nhfleet secure init``, mutual TLS, usrpwd and the router's access control.

Real processes on loopback, each test its own free port and a unique prefix: a secured
router (``nhfleet router --secure DIR``) refuses sessions without the right credentials and
certificate, and drops what a legitimate identity may not do; a secured lockstep run, under
attack by a robot's identity all along, equals the unsecured run bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from nhfleet.agents.errors import ConfigError
from nhfleet.net.config.runtime import add_run_arguments, resolve_run
from nhfleet.net.session import zenoh_config
from nhfleet.net.wire import Bundle, Delivery, State, Stop
from runtime_helpers import (
    CONFIGS,
    NHFLEET,
    REPO,
    fleet_command,
    free_port,
    kill_all,
    role_pid,
    run_fleet,
    unique_prefix,
    wait_for_port,
    write_config,
)

from nhfleet.compose import RUN_DIR_SERVICE

CASE = CONFIGS / "paper-case1-eq22.toml"
ROBOTS = 4
SETTLE_S = 0.4  # long enough for declarations to reach the router and come back


def _secure_init(out: Path, prefix: str, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*NHFLEET, "secure", "init", str(CASE), "--out", str(out),
                           "--prefix", prefix, *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A security directory for the paper's Case 1 on a prefix of its own."""
    out = tmp_path_factory.mktemp("secure") / "fleet"
    prefix = unique_prefix("secure")
    done = _secure_init(out, prefix)
    assert done.returncode == 0, done.stderr
    return out, prefix


@pytest.fixture(scope="module")
def router(secure: tuple[Path, str]) -> Iterator[int]:
    """A secured router on a free port (``--listen tcp/...`` is turned into ``tls/``)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "nhfleet.net.router", "--secure", str(secure[0]),
                             "--listen", f"tcp/127.0.0.1:{port}"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(port)
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _identity(secure_dir: Path, who: str, port: int) -> zenoh.Config:
    """The Zenoh configuration of identity ``who``, connecting to the test's router."""
    return zenoh_config("client", [f"tls/127.0.0.1:{port}"],
                        config_file=str(secure_dir / who / "zenoh.json5"))


def _hand_made(port: int, proto: str = "tls", **tls: Any) -> zenoh.Config:
    """A client configuration written by hand: only what is given."""
    conf = zenoh_config("client", [f"{proto}/127.0.0.1:{port}"])
    auth = {k: tls.pop(k) for k in ("user", "password") if k in tls}
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if auth:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return conf


class _Seen:
    """Keys heard by a subscriber."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def wait_for(self, key: str, timeout: float = 5.0) -> bool:
        deadline = time.time() + timeout
        while time.time() < deadline:
            with self.lock:
                if key in self.keys:
                    return True
            time.sleep(0.02)
        return False


# ------------------------------------------------------------------ the files


def test_init_writes_certificates_credentials_rules_and_configs(
        secure: tuple[Path, str], tmp_path: Path) -> None:
    from cryptography import x509

    d, prefix = secure
    manifest = json.loads((d / "fleet.json").read_text())
    names = ([f"robot-{i}" for i in range(1, ROBOTS + 1)]
             + [f"bridge-{i}" for i in range(1, ROBOTS + 1)]
             + ["emulator", "recorder", "launcher", "operator"])
    assert manifest["prefix"] == prefix and manifest["robots"] == ROBOTS
    assert manifest["identities"] == names
    assert (d / "README.txt").read_text().count("nhfleet run") >= 1
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for who in ["router", *names]:
        cert = x509.load_pem_x509_certificate((d / who / "cert.pem").read_bytes())
        assert cert.issuer == ca.subject
        cn = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
        assert cn == who
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in san.get_values_for_type(x509.DNSName)
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        private = [d / who / "key.pem", d / who / "zenoh.json5"]
        if who == "router":
            private.append(d / who / "users.txt")
        for f in private:
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        conf = zenoh.Config.from_file(str(d / who / "zenoh.json5"))  # a stock client reads it
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True
    assert not list(d.glob("**/ca.key")), "the CA's private key is not kept"
    users = dict(line.split(":", 1) for line in
                 (d / "router" / "users.txt").read_text().splitlines())
    assert sorted(users) == sorted(names)
    robot1 = zenoh.Config.from_file(str(d / "robot-1" / "zenoh.json5"))
    assert json.loads(robot1.get_json("transport/auth/usrpwd/password")) == users["robot-1"]
    router_conf = zenoh.Config.from_file(str(d / "router" / "zenoh.json5"))
    acl = json.loads(router_conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == set(names)
    again = _secure_init(d, prefix)
    assert again.returncode == 2 and "--force" in again.stderr  # never overwritten silently
    other = tmp_path / "other"
    assert _secure_init(other, prefix).returncode == 0
    forced = _secure_init(other, prefix + "-b", "--force")
    assert forced.returncode == 0, forced.stderr
    assert json.loads((other / "fleet.json").read_text())["prefix"] == prefix + "-b"


def _resolve(argv: list[str], command: str | None = None) -> Any:
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    parser.add_argument("--robot", type=int, default=None)
    parser.set_defaults(command=command)
    return resolve_run(parser.parse_args(argv))


def test_the_option_is_validated_and_picks_each_identity(secure: tuple[Path, str],
                                                         tmp_path: Path) -> None:
    d, prefix = secure
    _, rc = _resolve([str(CASE), "--secure", str(d), "--prefix", prefix, "--robot", "3"])
    assert rc.identity == "robot-3"
    assert rc.zenoh_config == str(d.resolve() / "robot-3" / "zenoh.json5")
    assert all(e.startswith("tls/") for e in rc.connect)
    _, rc = _resolve([str(CASE), "--secure", str(d), "--prefix", prefix,
                      "--identity", "emulator"])
    assert rc.identity == "emulator"
    _, rc = _resolve([str(CASE), "--secure", str(d), "--prefix", prefix, "--robot", "2"],
                     command="bridge")  # robot 2's MAVLink bridge is not robot 2's agent
    assert rc.identity == "bridge-2"
    assert rc.zenoh_config == str(d.resolve() / "bridge-2" / "zenoh.json5")
    with pytest.raises(ConfigError, match=r"security_dir.*nhfleet secure init"):
        _resolve([str(CASE), "--secure", str(tmp_path / "nothing"), "--prefix", prefix])
    with pytest.raises(ConfigError, match=r"security_dir.*written for prefix"):
        _resolve([str(CASE), "--secure", str(d), "--prefix", prefix + "-other", "--robot", "1"])
    with pytest.raises(ConfigError, match=r"zenoh_config.*security_dir"):
        _resolve([str(CASE), "--secure", str(d), "--prefix", prefix, "--robot", "1",
                  "--zenoh-config", str(d / "robot-1" / "zenoh.json5")])
    broken = tmp_path / "broken"
    shutil.copytree(d, broken)
    (broken / "robot-2" / "key.pem").unlink()
    with pytest.raises(ConfigError, match=r"security_dir.*robot-2/key\.pem.*nhfleet secure"):
        _resolve([str(CASE), "--secure", str(broken), "--prefix", prefix, "--robot", "2"])


def test_security_dir_in_the_scenario_turns_it_on(secure: tuple[Path, str],
                                                  tmp_path: Path) -> None:
    d, prefix = secure
    config = write_config(tmp_path, "paper-case1-eq22",
                          runtime={"security_dir": str(d), "prefix": prefix})
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    parser.add_argument("--robot", type=int, default=None)
    _, rc = resolve_run(parser.parse_args([str(config), "--robot", "2"]))
    assert rc.security_dir == str(d.resolve()) and rc.identity == "robot-2"
    config = write_config(tmp_path, "paper-case1-eq22", name="missing",
                          runtime={"security_dir": str(tmp_path / "none")})
    with pytest.raises(ConfigError, match=r"missing\.toml: \[runtime\] security_dir"):
        resolve_run(parser.parse_args([str(config), "--robot", "2"]))


# ------------------------------------------------------------------ who gets in


@pytest.mark.fleet
def test_sessions_without_the_right_credentials_or_certificate_are_refused(
        secure: tuple[Path, str], router: int, tmp_path: Path) -> None:
    d, prefix = secure
    ca = str(d / "ca.pem")
    cert, key = str(d / "operator" / "cert.pem"), str(d / "operator" / "key.pem")
    users = dict(line.split(":", 1) for line in
                 (d / "router" / "users.txt").read_text().splitlines())
    foreign = tmp_path / "foreign"
    assert _secure_init(foreign, prefix).returncode == 0  # another CA, same names
    mtls = {"root_ca_certificate": ca, "enable_mtls": True}
    refused = {
        "no credentials": _hand_made(router, **mtls, connect_certificate=cert,
                                     connect_private_key=key),
        "wrong password": _hand_made(router, **mtls, connect_certificate=cert,
                                     connect_private_key=key, user="operator",
                                     password=users["operator"] + "x"),
        "another identity's password": _hand_made(router, **mtls, connect_certificate=cert,
                                                  connect_private_key=key, user="operator",
                                                  password=users["robot-1"]),
        "no certificate": _hand_made(router, **mtls, user="operator",
                                     password=users["operator"]),
        "a foreign certificate": _hand_made(
            router, **mtls, connect_certificate=str(foreign / "operator" / "cert.pem"),
            connect_private_key=str(foreign / "operator" / "key.pem"), user="operator",
            password=users["operator"]),
        "a foreign identity whole": _identity(foreign, "operator", router),
        "plain tcp": _hand_made(router, proto="tcp", user="operator",
                                password=users["operator"]),
    }
    for what, conf in refused.items():
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
            pytest.fail(f"a session with {what} was accepted")
    with zenoh.open(_hand_made(router, **mtls, connect_certificate=cert,
                               connect_private_key=key, user="operator",
                               password=users["operator"])):
        pass  # the same by hand, right: accepted
    # the generated file of every identity is accepted as it is
    for who in ("robot-1", "emulator", "recorder", "launcher", "operator"):
        with zenoh.open(_identity(d, who, router)):
            pass


@pytest.mark.fleet
def test_a_moved_security_directory_still_works(secure: tuple[Path, str], router: int,
                                                tmp_path: Path) -> None:
    d, _ = secure
    first, moved = tmp_path / "first", tmp_path / "moved"
    shutil.copytree(d, first)
    shutil.copytree(first, moved)
    shutil.rmtree(first)  # the absolute paths in moved/*/zenoh.json5 point here
    with zenoh.open(_identity(moved, "operator", router)):
        pass


# ------------------------------------------------------------------ what gets through


@pytest.mark.fleet
def test_a_robot_cannot_put_on_other_keys_nor_read_other_inboxes(
        secure: tuple[Path, str], router: int) -> None:
    d, p = secure
    with (zenoh.open(_identity(d, "recorder", router)) as recorder,
          zenoh.open(_identity(d, "robot-1", router)) as robot1,
          zenoh.open(_identity(d, "robot-2", router)) as robot2,
          zenoh.open(_identity(d, "robot-2", router)) as reader2,
          zenoh.open(_identity(d, "emulator", router)) as emulator):
        # reader2: robot 2's identity in a session of its own (a session hears its own puts
        # locally, without the router)
        everything, own_inbox, snooped = _Seen(), _Seen(), _Seen()
        subs = [recorder.declare_subscriber(f"{p}/**", everything),
                robot1.declare_subscriber(f"{p}/robot/1/inbox", own_inbox),
                robot1.declare_subscriber(f"{p}/robot/1/clock", own_inbox)]
        for key in (f"{p}/robot/1/inbox", f"{p}/robot/1/clock", f"{p}/robot/*/state",
                    f"{p}/**", "**"):
            subs.append(reader2.declare_subscriber(key, snooped))
        time.sleep(SETTLE_S)
        forged = _bundle(1, 0.0, [Delivery(sender=2, seq=0, t=0.0, td=0.0, z=(9.0,) * 5,
                                           zdot=(0.0,) * 5, hist=False)])
        spoofed = [f"{p}/robot/1/state", f"{p}/robot/1/status", f"{p}/robot/1/inbox",
                   f"{p}/robot/2/inbox", f"{p}/robot/2/clock", f"{p}/robot/1/clock",
                   f"{p}/emulator/stats", f"{p}/recorder/status", f"{p}/control/stop",
                   f"{p}-other/robot/2/state", "elsewhere/key"]
        for key in spoofed:
            robot2.put(key, forged)
            robot2.declare_publisher(key).put(forged)
        robot2.put(f"{p}/robot/2/state", b"legitimate")  # its own key: allowed
        emulator.put(f"{p}/robot/1/inbox", forged)  # the emulator delivers to robot 1
        emulator.put(f"{p}/robot/1/clock", Stop(robot=1, reason="test").to_wire())
        assert everything.wait_for(f"{p}/robot/2/state"), "the legitimate put did not arrive"
        assert own_inbox.wait_for(f"{p}/robot/1/clock")
        time.sleep(SETTLE_S)
        with everything.lock:
            heard = list(everything.keys)
        # the recorder sees the legitimate puts only: nothing robot 2 spoofed reached it
        assert sorted(heard) == sorted([f"{p}/robot/2/state", f"{p}/robot/1/inbox",
                                        f"{p}/robot/1/clock"]), heard
        assert sorted(own_inbox.keys) == [f"{p}/robot/1/clock", f"{p}/robot/1/inbox"]
        assert snooped.keys == [], "robot 2 received what is not its own"
        for s in subs:
            s.undeclare()


@pytest.mark.fleet
def test_operator_stops_and_launcher_sees_who_is_alive(secure: tuple[Path, str],
                                                       router: int) -> None:
    d, p = secure
    with (zenoh.open(_identity(d, "emulator", router)) as emulator,
          zenoh.open(_identity(d, "robot-3", router)) as robot3,
          zenoh.open(_identity(d, "robot-1", router)) as robot1,
          zenoh.open(_identity(d, "operator", router)) as operator,
          zenoh.open(_identity(d, "launcher", router)) as launcher):
        stops = _Seen()
        sub = emulator.declare_subscriber(f"{p}/control/stop", stops)
        token = robot3.liveliness().declare_token(f"{p}/robot/3/alive")
        stolen = robot3.liveliness().declare_token(f"{p}/robot/4/alive")  # not its own
        time.sleep(SETTLE_S)
        operator.put(f"{p}/control/stop", Stop(reason="operator").to_wire())
        assert stops.wait_for(f"{p}/control/stop"), "the operator's stop did not arrive"
        alive = sorted(str(r.ok.key_expr) for r in
                       launcher.liveliness().get(f"{p}/**", timeout=2.0) if r.ok is not None)
        assert alive == [f"{p}/robot/3/alive"]
        seen = sorted(str(r.ok.key_expr) for r in
                      robot1.liveliness().get(f"{p}/**", timeout=1.0) if r.ok is not None)
        assert seen == [], "a robot may not query the fleet's liveliness"
        for x in (sub, token, stolen):
            x.undeclare()


@pytest.mark.fleet
def test_a_bridge_hears_only_its_robot_and_puts_only_its_own_keys(
        secure: tuple[Path, str], router: int) -> None:
    d, p = secure
    with (zenoh.open(_identity(d, "recorder", router)) as recorder,
          zenoh.open(_identity(d, "bridge-1", router)) as bridge1,
          zenoh.open(_identity(d, "bridge-1", router)) as listener1,
          zenoh.open(_identity(d, "bridge-2", router)) as bridge2,
          zenoh.open(_identity(d, "robot-1", router)) as robot1,
          zenoh.open(_identity(d, "robot-2", router)) as robot2,
          zenoh.open(_identity(d, "operator", router)) as operator):
        everything, heard1, pose_of_1 = _Seen(), _Seen(), _Seen()
        subs = [recorder.declare_subscriber(f"{p}/**", everything),
                robot1.declare_subscriber(f"{p}/robot/1/bridge/pose", pose_of_1)]
        for key in (f"{p}/robot/1/state", f"{p}/robot/2/state", f"{p}/robot/1/inbox",
                    f"{p}/control/estop", f"{p}/robot/*/bridge/*"):
            # listener1: bridge 1's identity in a session of its own (a session hears
            # its own puts locally, without the router)
            subs.append(listener1.declare_subscriber(key, heard1))
        token = bridge1.liveliness().declare_token(f"{p}/robot/1/bridge/alive")
        stolen = bridge1.liveliness().declare_token(f"{p}/robot/2/bridge/alive")
        # bridge 2 answers the latch query, as a running bridge holding the estop does
        answered = threading.Event()

        def answer(query: zenoh.Query) -> None:
            answered.set()
            query.reply(f"{p}/control/estop", b"engaged")

        queryable = bridge2.declare_queryable(f"{p}/control/estop", answer)
        time.sleep(SETTLE_S)
        robot1.put(f"{p}/robot/1/state", b"s1")
        robot2.put(f"{p}/robot/2/state", b"s2")  # robot 2's: not for bridge 1
        forged = [f"{p}/robot/1/state", f"{p}/robot/1/inbox", f"{p}/robot/2/bridge/status",
                  f"{p}/robot/1/clock", f"{p}/control/stop", f"{p}/control/estop"]
        for key in forged:
            bridge1.put(key, b"forged")
        bridge1.put(f"{p}/robot/1/bridge/status", b"ok")
        bridge1.put(f"{p}/robot/1/bridge/pose", b"pose")
        operator.put(f"{p}/control/estop", b"estop")
        assert heard1.wait_for(f"{p}/robot/1/state"), "the bridge did not hear its robot"
        assert heard1.wait_for(f"{p}/control/estop"), "the bridge did not hear the estop"
        assert pose_of_1.wait_for(f"{p}/robot/1/bridge/pose"), "the agent heard no pose"
        replies = [r for r in bridge1.get(f"{p}/control/estop", timeout=2.0) if r.ok]
        assert answered.is_set() and [r.ok.payload.to_bytes() for r in replies] == \
            [b"engaged"]
        # a robot may not ask for the latch, nor answer it
        assert not [r for r in robot1.get(f"{p}/control/estop", timeout=1.0) if r.ok]
        time.sleep(SETTLE_S)
        with everything.lock:
            heard = sorted(everything.keys)
        assert heard == sorted([f"{p}/robot/1/state", f"{p}/robot/2/state",
                                f"{p}/robot/1/bridge/status", f"{p}/robot/1/bridge/pose",
                                f"{p}/control/estop"]), heard
        with heard1.lock:
            assert sorted(set(heard1.keys)) == [f"{p}/control/estop", f"{p}/robot/1/state"]
        with everything.lock:  # the estop that arrived is the operator's, not the forged one
            assert everything.keys.count(f"{p}/control/estop") == 1
        alive = sorted(str(r.ok.key_expr) for r in
                       operator.liveliness().get(f"{p}/**", timeout=2.0) if r.ok is not None)
        assert alive == [f"{p}/robot/1/bridge/alive"]
        # a bridge started after the go asks the emulator for it on its own clock key only
        with zenoh.open(_identity(d, "emulator", router)) as emulator:
            go = emulator.declare_queryable(
                f"{p}/robot/*/clock", lambda q: q.reply(str(q.key_expr), b"go"))
            time.sleep(SETTLE_S)
            got = [r.ok.payload.to_bytes() for r in bridge1.get(f"{p}/robot/1/clock",
                                                                 timeout=2.0) if r.ok]
            assert got == [b"go"], got
            assert not [r for r in bridge1.get(f"{p}/robot/2/clock", timeout=1.0) if r.ok]
            go.undeclare()
        for x in (*subs, token, stolen, queryable):
            x.undeclare()


@pytest.mark.fleet
def test_a_secured_bridge_drives_its_vehicle_and_obeys_the_operators_estop(
        secure: tuple[Path, str], router: int, tmp_path: Path) -> None:
    """``nhfleet bridge --secure``: connected as bridge-1 it streams robot 1's commands
    (published by robot-1) to a vehicle, and ``python -m nhfleet.bridge.estop --secure`` (as
    operator) stops it."""
    from test_bridge import command_for, finish, wait_for
    from vehicles import HOLD, ROVER, Vehicle

    d, p = secure
    q, nu = command_for(0.6, 0.2)
    with (zenoh.open(_identity(d, "robot-1", router)) as robot1,
          zenoh.open(_identity(d, "recorder", router)) as recorder,
          Vehicle(free_port(), ROVER, ekf_delay_s=0.3) as vehicle):
        statuses: list[dict[str, Any]] = []
        sub = recorder.declare_subscriber(
            f"{p}/robot/1/bridge/status",
            lambda s: statuses.append(msgpack.unpackb(s.payload.to_bytes())))
        stop = threading.Event()

        def publish() -> None:
            seq = 0
            while not stop.is_set():
                robot1.put(f"{p}/robot/1/state", State(
                    robot=1, seq=seq, t=0.02 * seq, z=(0.0,) * 5, q=q, zdot=(0.0,) * 5,
                    u=(0.0,) * 3, nu=nu, tw=time.time()).to_wire())
                seq += 1
                time.sleep(0.02)

        agent = threading.Thread(target=publish, daemon=True)
        common = [str(CASE), "--secure", str(d), "--prefix", p, "--connect",
                  f"tcp/127.0.0.1:{router}", "--clock", "realtime"]
        proc = subprocess.Popen([*NHFLEET, "bridge", *common, "--robot", "1", "--mavlink",
                                 f"tcp:127.0.0.1:{vehicle.port}", "--arm", "--tlog",
                                 str(tmp_path / "bridge-1.tlog")], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            agent.start()
            wait_for(lambda: len([s for s in vehicle.accepted() if s.vx > 0]) >= 10, 30,
                     "10 setpoints driving forward", proc)
            assert statuses, "the recorder heard no bridge status"
            put_at = time.time()
            estop = subprocess.run([sys.executable, "-m", "nhfleet.bridge.estop", *common,
                                    "--reason", "secured stop"], cwd=REPO,
                                   capture_output=True, text=True, timeout=60)
            assert estop.returncode == 0, estop.stderr
            wait_for(lambda: statuses[-1]["safety"]["estop_engaged"] is True, 10,
                     "the estop", proc)
            engaged_at = time.time()
            time.sleep(0.5)
        finally:
            stop.set()
            agent.join(5)
            out = finish(proc)
            sub.undeclare()
    assert "EMERGENCY STOP: secured stop" in out, out
    # stopped: nothing but zero velocity once the bridge says it is engaged, and HOLD
    assert not [s for s in vehicle.setpoints if s.tw > engaged_at and s.vx != 0.0]
    assert vehicle.first_mode_after(HOLD, put_at) is not None, out


# ------------------------------------------------------------------ a whole run


def _bundle(robot: int, t: float, deliveries: list[Delivery]) -> bytes:
    """A ``bundle`` (a grant in lockstep) of ``deliveries`` for ``robot``."""
    return Bundle(robot=robot, t=t, tick=True, d=[d.fields_map() for d in deliveries]
                  ).to_wire()


def _attack(port: int, d: Path, p: str, proc: subprocess.Popen[str],
            counts: dict[str, int]) -> None:
    """Robot 3's identity, legitimately connected, forges what would change robot 1's run:
    bundles of deliveries and grants straight to its inbox, its state, a stop."""
    messages = [
        (f"{p}/robot/1/inbox", _bundle(1, 0.02 * k, [Delivery(
            sender=2, seq=k, t=0.02 * k, td=0.02 * k, z=(50.0,) * 5, zdot=(1.0,) * 5,
            hist=False)]))
        for k in range(0, 100, 10)
    ] + [
        (f"{p}/robot/1/inbox", _bundle(1, 10.0, [])),
        (f"{p}/robot/1/state", State(robot=1, seq=5, t=0.1, z=(0.0,) * 5, q=(0.0,) * 5,
                                     zdot=(0.0,) * 5, u=(0.0,) * 3, nu=(0.0,) * 3).to_wire()),
        (f"{p}/control/stop", Stop(reason="forged").to_wire()),
        (f"{p}/robot/1/clock", Stop(robot=1, reason="forged").to_wire()),
    ]
    while proc.poll() is None:
        try:
            session = zenoh.open(_identity(d, "robot-3", port))
            break
        except zenoh.ZError:
            time.sleep(0.05)
    else:
        return
    with session:
        while proc.poll() is None:
            for key, payload in messages:
                session.put(key, payload)
                counts["puts"] += 1
            time.sleep(0.01)


@pytest.mark.fleet
def test_a_secured_fleet_recovers_what_a_router_restart_cut_off(secure: tuple[Path, str],
                                                                 tmp_path: Path) -> None:
    """kill -9 of a secured realtime fleet's router: the recorder gets back from the
    robots' state caches what they put while it had no router (the access rules let the
    caches' tokens, queries and replies through, and nothing else)."""
    d, prefix = secure
    config = write_config(tmp_path, "paper-case1-eq22", scenario={"duration_s": 10.0},
                          faults={"on_robot_lost": "hold", "lost_timeout_s": 2.0})
    port, out = free_port(), tmp_path / "run"
    cmd = fleet_command(config, out, port, prefix, "--clock", "realtime", "--restart",
                        "--secure", str(d), "--progress-interval", "0.5")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "| samples " in line and int(line.split("| samples ")[1].split()[0]) >= 600:
                os.kill(role_pid(prefix, "router"), signal.SIGKILL)  # ~3 s into the run
                break
        lines += proc.stdout.readlines()
        code = proc.wait(timeout=120)
    finally:
        kill_all(prefix, f"127.0.0.1:{port}")
    output = "".join(lines)
    assert code == 0, output
    assert "router exited with code -9; restarting it" in output, output
    rec = json.loads((out / "summary.json").read_text())["recording"]
    (outage,) = rec["router_outages"]
    assert rec["complete"] is True and rec["missing_samples"] == 0, rec
    assert outage["samples_from_caches"] > 0, outage


@pytest.mark.fleet
def test_a_secured_run_equals_the_unsecured_one_under_attack(secure: tuple[Path, str],
                                                             tmp_path: Path) -> None:
    d, prefix = secure
    port = free_port()
    cmd = fleet_command(CASE, tmp_path / "secured", port, prefix, "--secure", str(d),
                        "--duration", "2", "--quiet")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    counts = {"puts": 0}
    attacker = threading.Thread(target=_attack, args=(port, d, prefix, proc, counts))
    try:
        attacker.start()
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        attacker.join(timeout=10)
        kill_all(prefix, f"127.0.0.1:{port}")
    assert proc.returncode == 0, err
    assert counts["puts"] > 50, "the attacker never got to put during the run"
    plain = run_fleet(CASE, tmp_path / "plain", "--duration", "2", "--quiet", tag="plain")
    assert plain.returncode == 0, plain.stderr
    a = np.load(tmp_path / "secured" / "trajectory.npz")
    b = np.load(tmp_path / "plain" / "trajectory.npz")
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
        if name != "publish_wall_s":  # wall clock
            assert np.array_equal(a[name], b[name], equal_nan=True), name
    summary = json.loads((tmp_path / "secured" / "summary.json").read_text())
    assert summary["recording"]["complete"] is True
    assert summary["recording"]["malformed"] == 0
    for robot, status in summary["agents"].items():
        assert status.get("malformed") == 0, (robot, status.get("malformed_examples"))
    assert summary["runtime"]["identity"] == "recorder"
    router_log = (tmp_path / "secured" / "logs" / "router.log").read_text()
    assert f"tls/127.0.0.1:{port}" in router_log


def test_compose_mounts_the_directory_and_secures_every_service(tmp_path: Path) -> None:
    from nhfleet.cli import build_parser, main

    prefix = unique_prefix("compose")
    plain, named = tmp_path / "plain", tmp_path / "named"
    assert _secure_init(plain, prefix).returncode == 0
    assert _secure_init(named, prefix, "--host", "router").returncode == 0
    out = tmp_path / "compose.json"
    base = ["compose", str(CASE), "--out", str(out), "--prefix", prefix]
    assert main([*base, "--secure", str(plain)]) == 2  # the certificates lack "router"
    assert main([*base, "--secure", str(named)]) == 0
    services = json.loads(out.read_text())["services"]
    for name, svc in services.items():
        if name == RUN_DIR_SERVICE:  # no fleet process: it only hands over the run directory
            continue
        cmd = svc["command"]  # the image's entry point is nhfleet: the sub-command first
        args = build_parser(cmd).parse_args(cmd)
        assert args.secure == "/fleet/secure", name
        assert any(v.endswith(":/fleet/secure:ro") for v in svc["volumes"]), name
        if name == "router":
            assert args.listen == ["tls/0.0.0.0:7447"]
        else:
            assert args.connect == ["tls/router:7447"], name
