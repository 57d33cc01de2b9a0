"""What ``nhfleet run`` shows while it runs: the rich live view under a pseudo-terminal,
plain lines when piped, nothing with ``--quiet``, and ``--foxglove PORT`` answered by a plain
WebSocket client (``websockets``) that subscribes to channels and decodes the messages."""

from __future__ import annotations

import base64
import fcntl
import json
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from config_helpers import write_config
from runtime_helpers import REPO, fleet_command, free_port, kill_all, run_fleet, unique_prefix

from nhfleet.live import consensus_errors
from nhfleet.runfiles import read_summary, read_trajectory

OUTAGE = {"sender": 3, "receiver": 1, "start_s": 1.0, "end_s": 2.0}
ANSI = re.compile(rb"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]|\r")


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("live")
    return write_config(tmp, "formation-square-eq22", name="live-form",
                        scenario={"duration_s": 4.0},
                        network={"loss_probability": 0.05, "outages": [OUTAGE]})


def _run_in_pty(config: Path, out: Path, *extra: str, timeout: float = 120.0
                ) -> tuple[int, str]:
    """``nhfleet run`` with its stdout on a pseudo-terminal (140 x 60); (code, text seen)."""
    prefix, port = unique_prefix("live"), free_port()
    cmd = fleet_command(config, out, port, prefix, *extra)
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 60, 140, 0, 0))
    proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, cwd=REPO,
                            close_fds=True, env=dict(os.environ, TERM="xterm-256color"))
    os.close(slave)
    raw = b""
    deadline = time.time() + timeout
    try:
        while time.time() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                raw += chunk
            elif proc.poll() is not None:
                break
        code = proc.wait(timeout=30)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{port}")
    return code, ANSI.sub(b"", raw).decode(errors="replace")


def test_consensus_error_is_distance_to_the_mean_or_to_zero() -> None:
    z = np.array([[1.0, 0.1, 0.0, 2.0, 3.0], [3.0, -0.2, 0.0, 2.0, 1.0]])
    # law 17: z1, z4, z5 to their fleet mean (2, 2, 2), z2 and z3 to zero
    assert consensus_errors(z, 17).tolist() == [1.0, 1.0]
    assert consensus_errors(z, 22).tolist() == [3.0, 3.0]  # law 22: everything to zero


@pytest.mark.fleet
def test_live_view_in_a_terminal(config: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, text = _run_in_pty(config, out, "--progress-interval", "0.2")
    assert code == 0, text[-3000:]
    summary = read_summary(out)
    # the last frame of the view, as the terminal shows it after the run
    last = text[text.rfind("real-time factor"):]
    assert "sim time" in text and "real-time factor" in last
    assert re.search(r"sim time\s+4\.00 / 4\.00 s", text), text[-3000:]
    assert re.search(r"real-time factor\s+\d+\.\d\dx", text), "no real-time factor shown"
    for header in ("consensus error", "singular margin", "saturated", "health",
                   "links j → i", "delivered", "dropped", "slowest processes",
                   "CPU [ms/period]"):
        assert header in last, header
    traj = read_trajectory(out)
    err = consensus_errors(traj["z"][-1], 22)
    for i in range(4):
        # robot i at the end: t, its consensus error (law 22: |z|_inf), done
        row = re.search(rf"\n\s*{i + 1}\s+4\.00\s+(\S+)\s+(\S+)\s+no\s+done", last)
        assert row, (i, last[:2500])
        assert float(row.group(1)) == pytest.approx(err[i], rel=1e-3)
    # the link in outage, with the emulator's final counts
    link = next(ln for ln in summary["network"]["links"]
                if (ln["sender"], ln["receiver"]) == (3, 1))
    assert re.search(rf"3 → 1\s+{link['sent']}\s+{link['delivered']}\s+{link['dropped']}\b",
                     last), last[:3000]
    assert "agent-" in last and "emulator (done)" in last
    # the live view replaces the plain lines
    assert not re.search(r"^t = ", text, re.M)
    assert "wrote " in text  # the final lines still follow it


@pytest.mark.fleet
def test_plain_lines_when_piped_and_nothing_with_quiet(config: Path, tmp_path: Path) -> None:
    res = run_fleet(config, tmp_path / "piped", tag="live-pipe")
    assert res.returncode == 0, res.stderr
    assert re.search(r"^t = .* \| spread .* \| samples", res.stdout, re.M)
    assert "real-time factor" not in res.stdout and "\x1b[" not in res.stdout
    code, text = _run_in_pty(config, tmp_path / "quiet", "--quiet")
    assert code == 0, text
    assert "real-time factor" not in text and not re.search(r"^t = ", text, re.M)


def _protobuf_decoder(schema_name: str, schema_b64: str) -> Any:
    """The message class of ``schema_name`` from its advertised FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


@pytest.mark.fleet
def test_foxglove_websocket_stream(config: Path, tmp_path: Path) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    out, port = tmp_path / "fox", free_port()
    prefix, zport = unique_prefix("fox"), free_port()
    cmd = fleet_command(config, out, zport, prefix, "--clock", "realtime", "--quiet",
                        "--foxglove", str(port))
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    got: dict[str, list[tuple[int, Any]]] = {}
    try:
        deadline = time.time() + 60
        ws = None
        while ws is None:
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                             open_timeout=2, max_size=None)
            except OSError:
                assert proc.poll() is None and time.time() < deadline, proc.communicate()
                time.sleep(0.1)
        with ws:
            info = json.loads(ws.recv(timeout=10))
            assert info["op"] == "serverInfo"
            channels: dict[str, dict[str, Any]] = {}
            subs: dict[int, str] = {}
            wanted = ("/robot/1/state", "/robot/2/tf", "/graph/edges", "/network/stats")
            while time.time() < deadline:
                try:
                    msg = ws.recv(timeout=1.0)
                except TimeoutError:
                    if proc.poll() is not None:
                        break
                    continue
                except ConnectionClosed:  # the run is over: the launcher stops its server
                    break
                if isinstance(msg, str):
                    op = json.loads(msg)
                    if op["op"] == "advertise":
                        new = []
                        for ch in op["channels"]:
                            channels[ch["topic"]] = ch
                            if ch["topic"] in wanted:
                                subs[len(subs) + 1] = ch["topic"]
                                new.append({"id": len(subs), "channelId": ch["id"]})
                        if new:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                # binary message data: opcode 1, subscription id u32, log time u64, payload
                assert msg[0] == 0x01
                sub, log_time = struct.unpack_from("<IQ", msg, 1)
                got.setdefault(subs[sub], []).append((log_time, msg[13:]))
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(prefix, f"127.0.0.1:{zport}")
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
    assert channels["/robot/2/tf"]["schemaName"] == "foxglove.FrameTransform"
    assert channels["/robot/1/state"]["encoding"] == "json"
    assert {f"/robot/{r}/{k}" for r in range(1, 5) for k in ("tf", "scene", "state")} <= \
        set(channels)
    traj = read_trajectory(out)
    t_rec, q_rec = traj["t"], traj["q"]
    states = [json.loads(p) for _, p in got["/robot/1/state"]]
    assert len(states) >= 20, len(states)  # 4 s at <= 25 Hz, from when the client joined
    ts = [s["t"] for s in states]
    assert ts == sorted(ts) and ts[-1] == pytest.approx(4.0)
    for s in states:  # what was streamed is what was recorded, bit for bit
        k = int(np.flatnonzero(np.isclose(t_rec, s["t"], atol=1e-9, rtol=0))[0])
        assert s["q"] == q_rec[k, 0].tolist() and s["robot"] == 1 and len(s["z"]) == 5
    tf_cls = _protobuf_decoder("foxglove.FrameTransform", channels["/robot/2/tf"]["schema"])
    tfs = [tf_cls.FromString(p) for _, p in got["/robot/2/tf"]]
    assert len(tfs) >= 20
    for m in tfs:
        t = m.timestamp.seconds + m.timestamp.nanos * 1e-9
        k = int(np.argmin(np.abs(t_rec - t)))
        assert abs(t_rec[k] - t) < 1e-6 and m.child_frame_id == "robot_2"
        assert (m.translation.x, m.translation.y) == (q_rec[k, 1, 0], q_rec[k, 1, 1])
    assert len(got["/graph/edges"]) >= 5
    stats = [json.loads(p) for _, p in got.get("/network/stats", [])]
    assert stats and stats[-1]["totals"]["sent"] > 0


def test_the_launcher_side_pulls_in_no_matplotlib() -> None:
    """The live view and the Foxglove stream run in the launcher, beside the fleet: no
    matplotlib there, and rich and the SDK only once a view or a server is opened."""
    code = ("import sys, nhfleet.launcher, nhfleet.live, nhfleet.foxglove.server, "
            "nhfleet.foxglove.export; "
            "print(','.join(m for m in ('matplotlib', 'rich', 'foxglove') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, check=True).stdout.strip()
    assert out == ""
