"""The summary names the registered images a model only appears to register (implausible intrinsics, no points)."""

import numpy as np
import pycolmap

from vmatcher_hloc.sfm.mapping import format_summary
from vmatcher_hloc.sfm.summary import summarize, suspect_images

W, H = 640, 480


def model_with_cameras(focals: list[float], radial: list[float], points_seen: list[bool]) -> pycolmap.Reconstruction:
    """One SIMPLE_RADIAL camera per image, cameras on a line looking down +z at points on a plane z = 10;
    image k observes the points when ``points_seen[k]``."""
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-3, 3, (40, 2)), np.full(40, 10.0)]
    rec = pycolmap.Reconstruction()
    tracks: list[list[tuple[int, int]]] = [[] for _ in points]
    for k, (focal, k1, seen) in enumerate(zip(focals, radial, points_seen)):
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                                        params=[focal, W / 2, H / 2, k1], camera_id=k + 1))
        t = np.array([-0.5 * k, 0.0, 0.0])
        uv = (points + t)[:, :2] / (points + t)[:, 2:] * focal + [W / 2, H / 2]
        keypoints = uv if seen else rng.uniform([0, 0], [W, H], (5, 2))
        image = pycolmap.Image(name=f"img_{k}.jpg", keypoints=keypoints, camera_id=k + 1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), t))
        if seen:
            for n in range(len(points)):
                tracks[n].append((k + 1, n))
    for n, elements in enumerate(tracks):
        track = pycolmap.Track()
        for image_id, idx in elements:
            track.add_element(image_id, idx)
        rec.add_point3D(points[n], track, np.array([128, 128, 128], np.uint8))
    return rec


def test_suspect_images_by_colmaps_limits():
    rec = model_with_cameras(focals=[600, 30, 600, 600, 7000], radial=[0.05, 0.0, -1.2, 0.0, 0.0],
                             points_seen=[True, True, True, False, True])
    # 30 px < 0.1 x 640; |k1| 1.2 > 1; no 3-D points; 7000 px > 10 x 640
    assert suspect_images(rec) == ["img_1.jpg", "img_2.jpg", "img_3.jpg", "img_4.jpg"]
    stats = summarize(rec, num_input_images=5)
    assert stats["num_reg_images"] == 5 and stats["suspect_images"] == suspect_images(rec)
    summary = {**stats, "model": "sfm", "models": [{}], "seconds": {"mapping": 1.0}}
    lines = format_summary(summary).splitlines()
    assert lines[1].startswith("warning: 4 of the registered images") and "img_4.jpg" in lines[1]


def test_a_sound_model_has_no_suspect_images():
    rec = model_with_cameras(focals=[600, 500, 800], radial=[0.05, -0.3, 0.9], points_seen=[True, True, True])
    assert suspect_images(rec) == []
    summary = {**summarize(rec, 3), "model": "sfm", "models": [{}], "seconds": {"mapping": 1.0}}
    assert "warning" not in format_summary(summary)
