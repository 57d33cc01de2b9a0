"""``nhfleet export DIR --mcap FILE``: the MCAP file read back with the ``mcap`` library
(protobuf messages decoded from the schemas embedded in the file), against the run."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from config_helpers import write_config
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from runtime_helpers import run_fleet

from nhfleet.cli import main
from nhfleet.foxglove.layout import layout_path
from nhfleet.runfiles import read_summary, read_trajectory

pytestmark = pytest.mark.fleet

OUTAGE = {"sender": 3, "receiver": 1, "start_s": 1.0, "end_s": 2.0}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3 s networked lockstep run of the formation, 5 % loss, link 3 -> 1 down 1-2 s."""
    tmp = tmp_path_factory.mktemp("export")
    cfg = write_config(tmp, "formation-square-eq22", name="export-form",
                       scenario={"duration_s": 3.0},
                       network={"loss_probability": 0.05, "outages": [OUTAGE]})
    out = tmp / "run"
    res = run_fleet(cfg, out, tag="export")
    assert res.returncode == 0, res.stdout + res.stderr
    return out


@pytest.fixture(scope="module")
def mcap_file(run_dir: Path) -> Path:
    path = run_dir.parent / "fleet.mcap"
    assert main(["export", str(run_dir), "--mcap", str(path)]) == 0
    return path


class _JsonDecoders(McapDecoderFactory):
    """JSON messages (jsonschema schemas): plain ``json.loads``."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Any:
        if message_encoding == "json" and schema is not None and \
                schema.encoding == "jsonschema":
            return json.loads
        return None


def _messages(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log_time, decoded message)], protobuf through the file's own schemas."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), _JsonDecoders()])
        for _, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def test_channels_schemas_and_counts_per_robot(mcap_file: Path, run_dir: Path) -> None:
    t = read_trajectory(run_dir)["t"]
    with mcap_file.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chans = {c.topic: c for c in summary.channels.values()}
    counts = summary.statistics.channel_message_counts
    for r in (1, 2, 3, 4):
        for topic, schema, enc in ((f"/robot/{r}/tf", "foxglove.FrameTransform", "protobuf"),
                                   (f"/robot/{r}/scene", "foxglove.SceneUpdate", "protobuf"),
                                   (f"/robot/{r}/state", "nhfleet.RobotState", "jsonschema")):
            c = chans[topic]
            assert summary.schemas[c.schema_id].name == schema
            assert summary.schemas[c.schema_id].encoding == enc
            assert counts[c.id] == t.size  # one per recorded sample (the run is complete)
    assert summary.schemas[chans["/graph/edges"].schema_id].name == "foxglove.SceneUpdate"
    assert counts[chans["/graph/edges"].id] == t.size
    assert counts[chans["/formation/target"].id] == 1
    assert counts[chans["/network/stats"].id] == 1
    assert summary.statistics.message_count == 4 * 3 * t.size + t.size + 2


def test_poses_equal_the_recorded_q(mcap_file: Path, run_dir: Path) -> None:
    traj = read_trajectory(run_dir)
    t, q, z = traj["t"], traj["q"], traj["z"]
    msgs = _messages(mcap_file)
    for i, r in enumerate((1, 2, 3, 4)):
        tf = msgs[f"/robot/{r}/tf"]
        assert [lt for lt, _ in tf] == [round(float(s) * 1e9) for s in t]
        for k, (_, m) in enumerate(tf):
            assert m.parent_frame_id == "world" and m.child_frame_id == f"robot_{r}"
            assert m.timestamp.seconds * 10**9 + m.timestamp.nanos == round(float(t[k]) * 1e9)
            assert (m.translation.x, m.translation.y, m.translation.z) == (
                q[k, i, 0], q[k, i, 1], 0.0)
            yaw = 2 * math.atan2(m.rotation.z, m.rotation.w)
            assert math.remainder(yaw - q[k, i, 2], 2 * math.pi) == pytest.approx(0, abs=1e-12)
            assert m.rotation.x == m.rotation.y == 0.0
        states = msgs[f"/robot/{r}/state"]
        assert np.array_equal([s["z"] for _, s in states], z[:, i])
        assert np.array_equal([s["q"] for _, s in states], q[:, i])
        # the scene: body and both wheels, the wheels at their steering angles
        _, scene = msgs[f"/robot/{r}/scene"][100]
        (ent,) = scene.entities
        assert ent.frame_id == f"robot_{r}" and len(ent.cubes) == 3
        for cube, side, beta in ((ent.cubes[1], 1, q[100, i, 3]), (ent.cubes[2], -1,
                                                                    q[100, i, 4])):
            assert cube.pose.position.x == pytest.approx(side * 0.5)
            yaw = 2 * math.atan2(cube.pose.orientation.z, cube.pose.orientation.w)
            assert math.remainder(yaw - beta - math.pi / 2, 2 * math.pi) == pytest.approx(
                0, abs=1e-12)


def test_links_outage_network_stats_metadata_and_layout(mcap_file: Path, run_dir: Path
                                                       ) -> None:
    traj = read_trajectory(run_dir)
    t, q = traj["t"], traj["q"]
    msgs = _messages(mcap_file)
    edges = msgs["/graph/edges"]
    k = int(np.searchsorted(t, 1.5))
    (ent,) = edges[k][1].entities
    up, down = ent.lines  # grey links, then the one in outage (red)
    assert len(up.points) == 2 * 4 and len(down.points) == 2
    # link 3 -> 1 drawn from robot 3 to robot 1 at their recorded positions
    assert [(p.x, p.y) for p in down.points] == [tuple(q[k, 2, :2]), tuple(q[k, 0, :2])]
    assert len(edges[-1][1].entities[0].lines) == 1
    summary = read_summary(run_dir)
    (_, stats), = msgs["/network/stats"]
    assert stats["totals"] == summary["network"]["totals"] and stats["final"] is True
    assert stats["totals"]["dropped_outage"] > 0
    with mcap_file.open("rb") as f:
        (meta,) = list(make_reader(f).iter_metadata())
    assert meta.name == "nhfleet" and json.loads(meta.metadata["config"]) == summary["config"]
    layout = json.loads(layout_path(mcap_file).read_text())
    text = json.dumps(layout)
    topics = set(msgs)
    referenced = {m.split(".")[0] for m in
                  __import__("re").findall(r'"(/[a-z_/0-9]+(?:\.[a-z_]+\[\d\])?)"', text)}
    assert referenced and referenced <= topics, referenced - topics
    assert "ThreeDee" in text and "Plot" in text and "/robot/4/state.margins[1]" in text


def test_every_kth_sample(run_dir: Path, tmp_path: Path) -> None:
    path = tmp_path / "sparse.mcap"
    assert main(["export", str(run_dir), "--mcap", str(path), "--every", "10"]) == 0
    t = read_trajectory(run_dir)["t"]
    msgs = _messages(path)
    want = [*range(0, t.size, 10)]
    want += [t.size - 1] if want[-1] != t.size - 1 else []
    assert [lt for lt, _ in msgs["/robot/2/tf"]] == [round(float(t[k]) * 1e9) for k in want]
