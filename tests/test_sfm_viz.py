"""vmatcher_hloc.sfm.viz on a tiny hand-built model: 4 level cameras on an arc (z up) looking down at 120 points
on a ground plane and a wall; 3 posed images and one unposed, some keypoints without a 3-D point."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections import Counter

import cv2
import numpy as np
import pycolmap
import pytest

from vmatcher_hloc.sfm import viz

pytest.importorskip("matplotlib")

W, H, FOCAL = 320, 240, 260.0
POINT_RGB = (40, 160, 60)          # green points, far from the frusta's red


def _look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a level camera (image rows horizontal, world z up) at ``centre``."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z])
    return rot, -rot @ centre


def build_reconstruction(num_points: int = 120, seed: int = 0) -> pycolmap.Reconstruction:
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-2, 2, (num_points // 2, 2)), np.zeros(num_points // 2)]
    wall = np.c_[rng.uniform(-2, 2, num_points - num_points // 2), np.full(num_points - num_points // 2, 2.0),
                 rng.uniform(0, 2, num_points - num_points // 2)]
    points = np.concatenate([ground, wall])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                    params=[FOCAL, FOCAL, W / 2, H / 2], camera_id=1))
    K = np.array([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1]])
    tracks: dict[int, list[tuple[int, int]]] = {n: [] for n in range(len(points))}
    for k, angle in enumerate(np.radians([-110, -95, -80, -65])):
        centre = np.array([6 * np.cos(angle), 6 * np.sin(angle), 2.5])
        rot, t = _look_at(centre, np.array([0.0, 0.5, 0.5]))
        uv = (K @ (points @ rot.T + t).T).T
        uv = uv[:, :2] / uv[:, 2:]
        seen = np.flatnonzero((uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
        seen = seen[: len(seen) - 10 * k]                                 # different counts per image
        keypoints = np.concatenate([uv[seen], rng.uniform([0, 0], [W, H], (15, 2))])  # + keypoints without 3-D
        image = pycolmap.Image(name=f"frame_{k:02d}.jpg", keypoints=keypoints, camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(rot), t))
        for idx, n in enumerate(seen):
            tracks[int(n)].append((k + 1, idx))
    for n, elements in tracks.items():
        if len(elements) >= 2:
            track = pycolmap.Track()
            for image_id, idx in elements:
                track.add_element(image_id, idx)
            rec.add_point3D(points[n], track, np.array(POINT_RGB, np.uint8))
    rec.deregister_frame(rec.image(4).frame_id)
    return rec


@pytest.fixture(scope="module")
def rec() -> pycolmap.Reconstruction:
    return build_reconstruction()


def _counts_from_tracks(rec: pycolmap.Reconstruction) -> dict[str, int]:
    per_id = Counter(el.image_id for p in rec.points3D.values() for el in p.track.elements)
    return {rec.images[i].name: per_id[i] for i in sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name)}


def test_fixture_is_as_intended(rec):
    assert rec.num_images() == 4 and rec.num_reg_images() == 3 and rec.num_points3D() >= 80
    assert not rec.image(4).has_pose


def test_registered_keypoints_per_image(rec):
    counts = viz.registered_keypoints_per_image(rec)
    assert list(counts) == ["frame_00.jpg", "frame_01.jpg", "frame_02.jpg"]
    assert counts == _counts_from_tracks(rec)
    by_points2d = {im.name: sum(p.has_point3D() for p in im.points2D) for im in rec.images.values() if im.has_pose}
    assert counts == by_points2d
    assert len(set(counts.values())) > 1


def test_figure_bars_and_title(rec):
    fig = viz.reconstruction_figure(rec, title="tiny", gt={"frame_00.jpg": np.zeros(3)})
    top, side, bars = fig.axes
    heights = [p.get_height() for p in bars.patches]
    assert heights == list(viz.registered_keypoints_per_image(rec).values())
    assert [t.get_text() for t in bars.get_xticklabels()] == ["frame_00.jpg", "frame_01.jpg", "frame_02.jpg"]
    assert "3/4 images registered" in fig.get_suptitle() and f"{rec.num_points3D()} points" in fig.get_suptitle()
    # the frame has z up: the ground (z = 0) is flat in the side view
    scene = viz._scene(rec, 1000)
    assert abs(scene.basis[2] @ [0, 0, 1]) > 0.999
    ground = scene.points[np.abs(scene.points[:, 2] - scene.points[:, 2].min()) < 1e-6]
    assert len(ground) >= 30


def test_plot_reconstruction_png(rec, tmp_path):
    import matplotlib

    before = (matplotlib.get_backend(), dict(matplotlib.rcParams))
    path = viz.plot_reconstruction(rec, tmp_path / "sub" / "model.png", title="tiny", gt=rec)
    assert (matplotlib.get_backend(), dict(matplotlib.rcParams)) == before
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (1000, 1400, 3)
    assert img.reshape(-1, 3).std(axis=0).mean() > 10
    red = np.array([int(viz.FRUSTUM_COLOR[i:i + 2], 16) for i in (5, 3, 1)])   # BGR
    assert (np.abs(img.astype(int) - red).max(axis=2) < 30).sum() > 100
    green = np.array(POINT_RGB[::-1])
    assert (np.abs(img.astype(int) - green).max(axis=2) < 30).sum() > 20


def test_many_images_and_subsampling(tmp_path):
    rec = build_reconstruction(num_points=600)
    fig = viz.reconstruction_figure(rec, max_points=50)
    assert "(showing 50)" in fig.get_suptitle()
    big = pycolmap.Reconstruction()
    big.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48,
                                                    params=[50, 32, 24], camera_id=1))
    for k in range(80):
        rot, t = _look_at(np.array([np.cos(k / 20), np.sin(k / 20), 0.3]) * 5, np.zeros(3))
        big.add_image_with_trivial_frame(pycolmap.Image(name=f"a_very_long_image_name_number_{k:04d}.png",
                                                        keypoints=np.zeros((0, 2)), camera_id=1, image_id=k + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(rot), t))
    fig = viz.reconstruction_figure(big)
    labels = [t.get_text() for t in fig.axes[2].get_xticklabels()]
    assert 0 < len(labels) <= viz.MAX_TICK_LABELS and all(len(s) <= viz.MAX_NAME_CHARS for s in labels)
    assert viz.plot_reconstruction(big, tmp_path / "big.png").exists()


def _embedded(path) -> dict:
    text = path.read_text(encoding="utf-8")
    assert not re.search(r"https?:|\bsrc\s*=|<link|@import", text)
    blob = re.search(r'<script id="data" type="application/json">(.*?)</script>', text, re.S).group(1)
    return json.loads(blob)


def test_write_html(rec, tmp_path):
    data = _embedded(viz.write_html(rec, tmp_path / "model.html", title="</script><b>x"))
    assert len(data["points"]) == 3 * rec.num_points3D() and len(data["colors"]) == 3 * rec.num_points3D()
    assert [c["name"] for c in data["cameras"]] == ["frame_00.jpg", "frame_01.jpg", "frame_02.jpg"]
    assert all(np.shape(c["frustum"]) == (5, 3) for c in data["cameras"])
    assert data["title"] == "</script><b>x" and np.abs(data["points"]).max() < 1.5
    assert data["colors"][:3] == list(POINT_RGB)
    small = _embedded(viz.write_html(rec, tmp_path / "small.html", max_points=20))
    assert len(small["points"]) == 60 and small["num_points"] == rec.num_points3D()


NODE_STUB = r"""
const fs = require("fs"), html = fs.readFileSync(process.argv[1], "utf8");
const data = html.match(/<script id="data" type="application\/json">([\s\S]*?)<\/script>/)[1];
const code = html.match(/<script>([\s\S]*?)<\/script>/)[1];
const calls = {fillRect: 0, lineTo: 0, fillText: 0, draws: 0}, handlers = {};
const ctx = new Proxy({}, {get: (t, k) => k in t ? t[k] : (...a) => { if (k in calls) calls[k]++; },
                           set: (t, k, v) => { t[k] = v; return true; }});
const canvas = {getContext: () => ctx, addEventListener: (n, f) => { handlers[n] = f; }};
global.document = {getElementById: id => id === "data" ? {textContent: data} : canvas};
global.innerWidth = 800; global.innerHeight = 600;
global.requestAnimationFrame = f => { calls.draws++; f(); };
global.addEventListener = (n, f) => { handlers["window_" + n] = f; };
eval(code);
handlers.mousedown({clientX: 10, clientY: 10}); handlers.window_mousemove({clientX: 90, clientY: 40});
handlers.window_mouseup(); handlers.wheel({deltaY: -300, preventDefault() {}});
console.log(JSON.stringify(calls));
"""


@pytest.mark.skipif(shutil.which("node") is None, reason="needs node to run the page's script")
def test_html_script_draws(rec, tmp_path):
    path = viz.write_html(rec, tmp_path / "model.html")
    out = subprocess.run(["node", "-e", NODE_STUB, str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    calls = json.loads(out.stdout)
    draws = calls["draws"]
    assert draws >= 3 and calls["fillText"] == 0
    assert calls["fillRect"] == draws * (rec.num_points3D() + 1)      # background + every point, every frame
    assert calls["lineTo"] == draws * 8 * rec.num_reg_images()         # 8 edges per frustum, every frame
    empty = viz.write_html(pycolmap.Reconstruction(), tmp_path / "empty.html")
    out = subprocess.run(["node", "-e", NODE_STUB, str(empty)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and json.loads(out.stdout)["fillText"] > 0, out.stderr


def test_empty_reconstruction(tmp_path):
    empty = pycolmap.Reconstruction()
    assert viz.registered_keypoints_per_image(empty) == {}
    img = cv2.imread(str(viz.plot_reconstruction(empty, tmp_path / "empty.png")))
    assert img.shape == (1000, 1400, 3) and img.std() > 1
    data = _embedded(viz.write_html(empty, tmp_path / "empty.html"))
    assert data["points"] == [] and data["cameras"] == []
    no_points = build_reconstruction()
    for pid in list(no_points.point3D_ids()):
        no_points.delete_point3D(pid)
    assert viz.plot_reconstruction(no_points, tmp_path / "no_points.png").exists()
    assert len(_embedded(viz.write_html(no_points, tmp_path / "no_points.html"))["cameras"]) == 3
