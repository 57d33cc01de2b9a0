"""``nhfleet animate``: frame count, a frame's content (robots at the recorded poses), files."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from config_helpers import write_config
from matplotlib.colors import to_rgb
from PIL import Image

from nhfleet.cli import main
from nhfleet.report.animation import FleetAnimation, frame_times, save_animation
from nhfleet.report.figures import robot_colors
from nhfleet.runfiles import load_run, read_trajectory

L_R = 0.5  # configs' [robot] l_r_m


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6 s reference run of the square formation (law 22)."""
    tmp = tmp_path_factory.mktemp("anim")
    cfg = write_config(tmp, "formation-square-eq22", scenario={"duration_s": 6.0})
    out = tmp / "run"
    assert main(["reference", str(cfg), "--out", str(out)]) == 0
    return out


def test_frame_times_cover_the_run_at_speed_over_fps() -> None:
    t = np.linspace(0.0, 6.0, 601)
    ft = frame_times(t, fps=10.0, speed=2.0)
    assert ft.size == 31 and ft[0] == 0.0 and ft[-1] == pytest.approx(6.0)
    assert np.allclose(np.diff(ft), 0.2)
    with pytest.raises(ValueError):
        frame_times(t, fps=0.0, speed=1.0)


def test_a_frame_shows_every_robot_at_its_recorded_pose(run_dir: Path) -> None:
    q = read_trajectory(run_dir)["q"]
    t = read_trajectory(run_dir)["t"]
    anim = FleetAnimation(load_run(run_dir), fps=10.0, speed=1.5)
    k = 17  # t = 2.55 s
    anim.draw_frame(k)
    row = int(np.flatnonzero(t <= anim.times[k] + 1e-9)[-1])
    assert anim.rows[k] == row
    assert anim.clock.get_text().strip() == f"t = {anim.times[k]:6.2f} s".strip()
    for i, art in enumerate(anim.robots):
        x, y, th = q[row, i, :3]
        e1 = np.array([math.cos(th), math.sin(th)])
        body = np.asarray(art.body.get_xy())[:4]
        assert np.allclose(body.mean(axis=0), (x, y), atol=1e-12)
        # the wheels: centred at P +- l_r e1, each along its rolling direction
        for line, side, beta in ((art.wheel1, 1.0, q[row, i, 3]), (art.wheel2, -1.0,
                                                                    q[row, i, 4])):
            xs, ys = line.get_data()
            mid = np.array([np.mean(xs), np.mean(ys)])
            assert np.allclose(mid, (x, y) + side * L_R * e1, atol=1e-12)
            d = np.array([xs[1] - xs[0], ys[1] - ys[0]])
            roll = (-math.sin(th + beta), math.cos(th + beta))
            d = d / np.linalg.norm(d)
            assert abs(d[0] * roll[1] - d[1] * roll[0]) < 1e-9
        hx, hy = art.heading.get_data()
        assert math.atan2(hy[1] - hy[0], hx[1] - hx[0]) == pytest.approx(
            math.atan2(math.sin(th), math.cos(th)))
        # the trail is the path so far
        tx, ty = art.trail.get_data()
        assert np.array_equal(tx, q[:row + 1, i, 0]) and np.array_equal(ty, q[:row + 1, i, 1])
    # one drawn link per link of graph A1 (5 of them), between the robots' positions
    assert len(anim.edges.get_segments()) == 5
    seg = {tuple(np.round(s, 9).ravel()) for s in anim.edges.get_segments()}
    assert tuple(np.round([*q[row, 2, :2], *q[row, 0, :2]], 9)) in seg  # 1 hears 3
    # the formation target: the offsets (law 22 drives z-bar to zero)
    tx, ty = anim.target.get_data()
    assert np.allclose(np.c_[tx, ty][:4], [[1.5, 1.5], [-1.5, 1.5], [-1.5, -1.5], [1.5, -1.5]])


def test_the_rendered_frame_has_each_robot_colour_at_its_position(run_dir: Path) -> None:
    q = read_trajectory(run_dir)["q"]
    anim = FleetAnimation(load_run(run_dir), fps=5.0, speed=2.0)
    k = len(anim.times) - 1
    anim.draw_frame(k)
    canvas = anim.fig.canvas
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3] / 255.0
    h = img.shape[0]
    for i, color in enumerate(robot_colors(4)):
        x, y = q[anim.rows[k], i, :2]
        px, py = anim.ax.transData.transform((x, y))
        r, c = round(float(h - py)), round(float(px))
        patch = img[r - 2:r + 3, c - 2:c + 3].reshape(-1, 3)
        # the body is drawn in the robot's colour with alpha 0.85 over white
        want = 0.85 * np.array(to_rgb(color)) + 0.15
        assert np.min(np.abs(patch - want).max(axis=1)) < 0.08, (i, patch, want)


def test_gif_has_one_image_per_frame(run_dir: Path, tmp_path: Path) -> None:
    path = save_animation(load_run(run_dir), tmp_path / "a.gif", fps=5.0, speed=1.0, dpi=40)
    with Image.open(path) as im:
        assert im.n_frames == frame_times(load_run(run_dir).t, 5.0, 1.0).size == 31


def test_mp4_through_the_shipped_ffmpeg(run_dir: Path, tmp_path: Path) -> None:
    import imageio_ffmpeg

    path = save_animation(load_run(run_dir), tmp_path / "a.mp4", fps=5.0, speed=2.0, dpi=40)
    frames, secs = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert frames == 16 and secs == pytest.approx(3.2, abs=0.21)


def test_cli_default_file_and_outage_drawn_as_a_link_down(run_dir: Path, tmp_path: Path
                                                         ) -> None:
    dst = tmp_path / "run"
    shutil.copytree(run_dir, dst)
    s = json.loads((dst / "summary.json").read_text())
    s["config"]["network"] = {"outages": [{"sender": 3, "receiver": 1, "start_s": 1.0,
                                           "end_s": 2.0}]}
    (dst / "summary.json").write_text(json.dumps(s))
    anim = FleetAnimation(load_run(dst), fps=10.0, speed=1.0)
    anim.draw_frame(15)  # t = 1.5 s: link 1 <- 3 down
    assert len(anim.down.get_segments()) == 1 and len(anim.edges.get_segments()) == 4
    anim.draw_frame(25)
    assert len(anim.down.get_segments()) == 0 and len(anim.edges.get_segments()) == 5
    assert main(["animate", str(dst), "--fps", "4", "--speed", "3", "--dpi", "30"]) == 0
    with Image.open(dst / "animation.gif") as im:
        assert im.n_frames == 9
    with pytest.raises(ValueError, match=r"gif or \.mp4"):
        save_animation(load_run(dst), tmp_path / "a.avi")
