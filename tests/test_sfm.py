"""vmatcher_hloc.sfm against a synthetic oracle: random 3-D points seen by an arc of pinhole cameras with known
poses, projected to hloc-convention keypoints (COLMAP pixel - 0.5) with 0.25 px noise, distractor keypoints and
15 % wrong matches per pair. Images are noise of the right size (COLMAP only reads their sizes). No network.

Accuracy bounds: with this geometry the maximum-likelihood poses themselves are off by ~0.02-0.03 deg (rotation /
translation coupling of a 77-degree field of view); the bound of 0.1 deg leaves a margin of about 3x.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from vmatcher_hloc.h5io import get_keypoints, get_matches, names_to_pair
from vmatcher_hloc.sfm import alignment, database, reconstruction, summary, triangulation
from vmatcher_hloc.sfm.database import (InvalidMatchesError, MissingFeaturesError, MissingPairError, OptionsError,
                                        SfMInputError)

W, H, FOCAL = 640, 480, 400.0
RADIUS = 3.5                                # camera distance from the centre of the points
N_CAMS, N_POINTS, N_DISTRACTORS = 8, 400, 40
NOISE_PX, OUTLIER_FRAC = 0.25, 0.15
KNOWN_INTRINSICS = {"camera_model": "PINHOLE", "camera_params": [FOCAL, FOCAL, W / 2, H / 2]}
CALIBRATED = int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED)
UNCALIBRATED = int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)


# ---------------------------------------------------------------------------------------------------------------
# the oracle

@dataclass
class Scene:
    root: Path
    images: Path
    features: Path
    matches: Path
    pairs: Path
    gt_dir: Path
    names: list[str]
    points: np.ndarray                      # (N_POINTS, 3) true 3-D points
    kp_point: dict[str, np.ndarray]         # image -> true point id per keypoint (-1 = distractor)
    stored: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)   # matches as get_matches reads them
    true: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)     # bool mask of the correct ones

    @property
    def gt(self) -> pycolmap.Reconstruction:
        return pycolmap.Reconstruction(self.gt_dir)


def look_at(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``centre`` looking at the origin, image y pointing down (world -y up)."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z])
    return rot, -rot @ centre


def camera_poses() -> list[tuple[np.ndarray, np.ndarray]]:
    """An arc of cameras RADIUS from the centre, 120 degrees wide, with some height variation."""
    angles = np.deg2rad(np.linspace(-60, 60, N_CAMS))
    return [look_at(np.array([RADIUS * np.sin(a), -0.5 + 0.3 * np.cos(3 * a), -RADIUS * np.cos(a)]))
            for a in angles]


def make_model(names: list[str], poses: list[tuple[np.ndarray, np.ndarray]]) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                    params=[FOCAL, FOCAL, W / 2, H / 2], camera_id=1))
    for i, (name, (rot, t)) in enumerate(zip(names, poses)):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(rot), t))
    return rec


def build_scene(root: Path, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    names = [f"{'left' if i < N_CAMS // 2 else 'right'}/img{i:02d}.png" for i in range(N_CAMS)]
    points = rng.uniform(-1, 1, (N_POINTS, 3))
    poses = camera_poses()
    scene = Scene(root, root / "images", root / "features.h5", root / "matches.h5", root / "pairs.txt",
                  root / "gt", names, points, {})
    index_of: dict[str, np.ndarray] = {}    # image -> keypoint index of each true point
    with h5py.File(scene.features, "w") as fd:
        for name, (rot, t) in zip(names, poses):
            path = scene.images / name
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), rng.integers(0, 256, (H, W), dtype=np.uint8))
            cam = points @ rot.T + t
            colmap_px = cam[:, :2] / cam[:, 2:] * FOCAL + [W / 2, H / 2]
            assert (colmap_px > 5).all() and (colmap_px[:, 0] < W - 5).all() and (colmap_px[:, 1] < H - 5).all()
            kps = np.concatenate([colmap_px - 0.5 + rng.normal(0, NOISE_PX, colmap_px.shape),
                                  rng.uniform([0, 0], [W - 1, H - 1], (N_DISTRACTORS, 2))])
            order = rng.permutation(len(kps))
            kps = kps[order]
            kp_point = np.where(order < N_POINTS, order, -1)
            scene.kp_point[name] = kp_point
            index = np.empty(N_POINTS, np.int64)
            index[kp_point[kp_point >= 0]] = np.nonzero(kp_point >= 0)[0]
            index_of[name] = index
            grp = fd.create_group(name)
            grp.create_dataset("keypoints", data=kps.astype(np.float32))
            grp.create_dataset("score", data=np.ones(len(kps), np.float32))
    pairs = [(names[i], names[j]) for i in range(N_CAMS) for j in range(i + 1, N_CAMS)]
    with h5py.File(scene.matches, "w") as fd:
        for k, (a, b) in enumerate(pairs):
            n_a, n_b = len(scene.kp_point[a]), len(scene.kp_point[b])
            m0 = -np.ones(n_a, np.int32)
            m0[index_of[a]] = index_of[b]
            real = index_of[a]
            wrong = rng.choice(real, int(OUTLIER_FRAC * N_POINTS), replace=False)
            m0[wrong] = (m0[wrong] + rng.integers(1, n_b, len(wrong))) % n_b     # never the true partner
            scores = rng.uniform(0.3, 1.0, n_a).astype(np.float16)
            if k == 0:  # one pair stored in reverse order (b, a): find_pair must flip it back
                m_rev = -np.ones(n_b, np.int32)
                s_rev = np.zeros(n_b, np.float16)
                for i0 in np.nonzero(m0 >= 0)[0]:
                    if m_rev[m0[i0]] == -1:
                        m_rev[m0[i0]], s_rev[m0[i0]] = i0, scores[i0]
                m0, scores, key = m_rev, s_rev, names_to_pair(b, a)
            else:
                key = names_to_pair(a, b)
            grp = fd.create_group(key)
            grp.create_dataset("matches0", data=m0)
            grp.create_dataset("matching_scores0", data=scores)
    scene.pairs.write_text("\n".join(f"{a} {b}" for a, b in pairs))
    for a, b in pairs:
        m, _ = get_matches(scene.matches, a, b)
        scene.stored[(a, b)] = m
        pa, pb = scene.kp_point[a][m[:, 0]], scene.kp_point[b][m[:, 1]]
        scene.true[(a, b)] = (pa >= 0) & (pa == pb)
    scene.gt_dir.mkdir()
    make_model(names, poses).write(scene.gt_dir)
    return scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Scene:
    return build_scene(tmp_path_factory.mktemp("sfm_scene"))


@pytest.fixture(scope="module")
def triangulated(scene, tmp_path_factory) -> tuple[pycolmap.Reconstruction, Path]:
    sfm_dir = tmp_path_factory.mktemp("tri")
    rec = triangulation.main(sfm_dir, scene.gt_dir, scene.images, scene.pairs, scene.features, scene.matches)
    return rec, sfm_dir


def configs(database_path: Path) -> set[int]:
    return {int(tvg.config) for tvg in database.read_two_view_geometries(database_path).values()}


def true_point_errors(rec: pycolmap.Reconstruction, scene: Scene) -> tuple[np.ndarray, float]:
    """Distance of each triangulated point to the true point of its track (majority), and the share of points
    whose track mixes observations of different true points."""
    names = {image.image_id: image.name for image in rec.images.values()}
    errors, mixed = [], 0
    for point in rec.points3D.values():
        ids = [scene.kp_point[names[el.image_id]][el.point2D_idx] for el in point.track.elements]
        values, counts = np.unique(ids, return_counts=True)
        true_id = values[np.argmax(counts)]
        mixed += len(values) > 1
        errors.append(np.inf if true_id < 0 else np.linalg.norm(point.xyz - scene.points[true_id]))
    return np.array(errors), mixed / max(1, rec.num_points3D())


# ---------------------------------------------------------------------------------------------------------------
# reconstruction from scratch

@pytest.mark.parametrize("mapper", ["incremental", "global", "hierarchical"])
def test_reconstruction_recovers_the_poses(scene, tmp_path, mapper):
    sfm_dir = tmp_path / "sfm"
    rec = reconstruction.main(sfm_dir, scene.images, scene.pairs, scene.features, scene.matches,
                              camera_mode="single", image_options=KNOWN_INTRINSICS, mapper=mapper)
    assert rec is not None
    assert rec.num_reg_images() == N_CAMS
    res = alignment.align_and_compare(rec, scene.gt)
    assert res["num_common"] == N_CAMS and res["missing"] == []
    assert res["max_rotation_error_deg"] < 0.1, res["rotation_errors_deg"]
    assert res["max_relative_centre_error"] < 0.01, res["centre_errors"]
    for name in reconstruction.MODEL_FILES:
        assert (sfm_dir / name).is_file(), name
    on_disk = pycolmap.Reconstruction(sfm_dir)
    assert on_disk.num_reg_images() == N_CAMS and on_disk.num_points3D() == rec.num_points3D()
    stats = summary.summarize(rec, num_input_images=N_CAMS)
    assert stats["num_reg_images"] == N_CAMS and stats["num_input_images"] == N_CAMS
    assert 0.9 * N_POINTS <= stats["num_points3D"] <= 1.1 * N_POINTS
    assert stats["mean_track_length"] > 6.0
    assert stats["mean_reprojection_error"] < 1.0
    assert stats["num_observations"] == pytest.approx(stats["mean_track_length"] * stats["num_points3D"], rel=1e-6)
    assert sorted(stats["registered_images"]) == sorted(scene.names)
    # camera_params give the camera a prior focal length, so RANSAC estimates essential matrices
    assert configs(sfm_dir / "database.db") == {CALIBRATED}


def test_reconstruction_without_intrinsics_estimates_the_focal_length(scene, tmp_path):
    sfm_dir = tmp_path / "sfm"
    rec = reconstruction.main(sfm_dir, scene.images, scene.pairs, scene.features, scene.matches,
                              camera_mode=pycolmap.CameraMode.SINGLE)
    assert rec is not None and rec.num_reg_images() == N_CAMS
    (camera,) = rec.cameras.values()
    assert camera.model.name == "SIMPLE_RADIAL"          # COLMAP's default; initial focal 1.2 * max(W, H)
    assert camera.focal_length == pytest.approx(FOCAL, rel=0.01)
    res = alignment.align_and_compare(rec, scene.gt)
    assert res["max_rotation_error_deg"] < 0.1 and res["max_relative_centre_error"] < 0.01
    assert configs(sfm_dir / "database.db") == {UNCALIBRATED}   # no prior focal: fundamental matrices


def test_reconstruction_skipping_verification(scene, tmp_path):
    """All matches become inliers; they carry a config (UNCALIBRATED), else COLMAP 4.2 would ignore every pair."""
    sfm_dir = tmp_path / "sfm"
    rec = reconstruction.main(sfm_dir, scene.images, scene.pairs, scene.features, scene.matches,
                              camera_mode="single", skip_geometric_verification=True)
    assert rec is not None and rec.num_reg_images() == N_CAMS
    res = alignment.align_and_compare(rec, scene.gt)
    assert res["max_rotation_error_deg"] < 0.1 and res["max_relative_centre_error"] < 0.01
    geometries = database.read_two_view_geometries(sfm_dir / "database.db")
    assert {int(tvg.config) for tvg in geometries.values()} == {UNCALIBRATED}
    assert sum(len(tvg.inlier_matches) for tvg in geometries.values()) == sum(map(len, scene.stored.values()))
    # GLOMAP decomposes the verified E/F into relative poses: without verification there are none
    with pytest.raises(OptionsError, match="global mapper"):
        reconstruction.main(tmp_path / "glob", scene.images, scene.pairs, scene.features, scene.matches,
                            skip_geometric_verification=True, mapper="global")


def test_camera_mode_auto_gives_one_camera_per_image(scene, tmp_path):
    rec = reconstruction.main(tmp_path / "sfm", scene.images, scene.pairs, scene.features, scene.matches,
                              camera_mode="auto", image_options=KNOWN_INTRINSICS, mapper_options={"random_seed": 1})
    assert rec is not None and rec.num_reg_images() == N_CAMS
    assert rec.num_cameras() == N_CAMS


def test_no_model_returns_none_with_a_log_line(scene, tmp_path, caplog):
    """Two pairs with 8 correct matches each: below COLMAP's 15-inlier minimum, nothing can be mapped."""
    a, b, c = scene.names[0], scene.names[1], scene.names[2]
    matches = tmp_path / "few.h5"
    with h5py.File(matches, "w") as fd:
        for x, y in ((a, b), (b, c)):
            full = scene.stored[(x, y)][scene.true[(x, y)]]
            m0 = -np.ones(len(scene.kp_point[x]), np.int32)
            m0[full[:8, 0]] = full[:8, 1]
            grp = fd.create_group(names_to_pair(x, y))
            grp.create_dataset("matches0", data=m0)
            grp.create_dataset("matching_scores0", data=np.ones(len(m0), np.float16))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{a} {b}\n{b} {c}")
    sfm_dir = tmp_path / "sfm"
    sfm_dir.mkdir()
    (sfm_dir / "images.bin").write_bytes(b"stale model of an earlier run")
    with caplog.at_level(logging.INFO, logger="vmatcher_hloc.sfm"):
        rec = reconstruction.main(sfm_dir, scene.images, pairs, scene.features, matches,
                                  camera_mode="single", image_options=KNOWN_INTRINSICS)
    assert rec is None
    assert "Could not reconstruct any model!" in caplog.text
    assert not (sfm_dir / "images.bin").exists()


def _diverge(rec: pycolmap.Reconstruction, image_id: int) -> None:
    """What a diverged bundle adjustment leaves: an absurd focal length and a pose a few degrees off."""
    from scipy.spatial.transform import Rotation

    image = rec.images[image_id]
    camera = rec.cameras[image.camera_id]
    camera.params = [30.0, *camera.params[1:3], 0.0]
    pose = image.cam_from_world()
    rot = Rotation.from_rotvec([0.05, 0.02, 0.0]).as_matrix() @ pose.rotation.matrix()
    image.frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rot), pose.translation + [0.3, 0, 0])


def test_repair_registers_a_diverged_image_again(scene, tmp_path):
    from vmatcher_hloc.sfm.repair import repair_diverged_cameras

    rec = reconstruction.main(tmp_path / "sfm", scene.images, scene.pairs, scene.features, scene.matches,
                              camera_mode="per_image", mapper_trials=1)
    database_path = tmp_path / "sfm" / "database.db"
    assert rec is not None and rec.num_reg_images() == N_CAMS and summary.suspect_images(rec) == []
    assert repair_diverged_cameras(rec, database_path) == (rec, [], [])  # nothing unsound: untouched
    _diverge(rec, 3)
    name = rec.images[3].name
    assert summary.suspect_images(rec) == [name]
    assert alignment.align_and_compare(rec, scene.gt)["max_rotation_error_deg"] > 1.0
    points = rec.num_points3D()
    fixed, repaired, dropped = repair_diverged_cameras(rec, database_path)
    assert repaired == [name] and dropped == [] and summary.suspect_images(fixed) == []
    assert summary.suspect_images(rec) == [name]  # the input model is left as it was
    assert fixed.num_reg_images() == N_CAMS
    assert fixed.cameras[fixed.images[3].camera_id].focal_length == pytest.approx(FOCAL, rel=0.01)
    res = alignment.align_and_compare(fixed, scene.gt)
    assert res["max_rotation_error_deg"] < 0.1 and res["max_relative_centre_error"] < 0.01
    assert fixed.num_points3D() >= 0.98 * points and fixed.compute_mean_reprojection_error() < 1.0
    assert fixed.images[3].num_points3D > 0.8 * N_POINTS


def test_repair_drops_an_image_that_does_not_register_again(scene, tmp_path):
    """An image whose matches are all gone from the database cannot be registered again: it leaves the model
    (with a warning) instead of staying registered with a diverged camera."""
    from vmatcher_hloc.sfm.repair import repair_diverged_cameras

    rec = reconstruction.main(tmp_path / "sfm", scene.images, scene.pairs, scene.features, scene.matches,
                              camera_mode="per_image", mapper_trials=1)
    database_path = tmp_path / "sfm" / "database.db"
    _diverge(rec, 3)
    with pycolmap.Database.open(database_path) as db:
        for other in rec.images:
            if other != 3 and db.exists_matches(3, other):
                db.delete_matches(3, other)
                db.delete_two_view_geometry(3, other)
    fixed, repaired, dropped = repair_diverged_cameras(rec, database_path)
    assert repaired == [] and dropped == [rec.images[3].name]
    assert fixed.num_reg_images() == N_CAMS - 1 and not (fixed.exists_image(3) and fixed.images[3].has_pose)
    assert summary.suspect_images(fixed) == []
    res = alignment.align_and_compare(fixed, scene.gt)
    assert res["max_rotation_error_deg"] < 0.1


@pytest.mark.parametrize("repair", [True, False])
def test_reconstruction_repairs_diverged_cameras_unless_told_not_to(scene, tmp_path, monkeypatch, caplog, repair):
    real = reconstruction.incremental_mapping

    def diverging_mapping(database_path, image_dir, models_path, options):
        models = real(database_path, image_dir, models_path, options)
        _diverge(models[0], 3)
        models[0].write(Path(models_path) / "0")
        return models

    monkeypatch.setattr(reconstruction, "incremental_mapping", diverging_mapping)
    sfm_dir = tmp_path / "sfm"
    with caplog.at_level(logging.INFO, logger="vmatcher_hloc.sfm"):
        rec = reconstruction.main(sfm_dir, scene.images, scene.pairs, scene.features, scene.matches,
                                  camera_mode="per_image", mapper_trials=1, repair_cameras=repair)
    on_disk = pycolmap.Reconstruction(sfm_dir)
    focal = on_disk.cameras[on_disk.images[3].camera_id].focal_length
    if repair:
        assert focal == pytest.approx(FOCAL, rel=0.01) and summary.suspect_images(rec) == []
        assert alignment.align_and_compare(on_disk, scene.gt)["max_rotation_error_deg"] < 0.1
        assert "Registered again, with their cameras reset to the prior: " + on_disk.images[3].name in caplog.text
    else:
        assert focal == 30.0 and summary.suspect_images(on_disk) == [on_disk.images[3].name]
        assert "not to be trusted" in caplog.text


# ---------------------------------------------------------------------------------------------------------------
# triangulation from known poses

def test_triangulation_recovers_the_points(scene, triangulated):
    rec, sfm_dir = triangulated
    assert rec.num_reg_images() == N_CAMS
    assert rec.num_points3D() >= 0.9 * N_POINTS
    errors, mixed = true_point_errors(rec, scene)
    assert np.median(errors) < 0.005          # box of side 2 seen from 3.5 units, 0.25 px noise
    assert np.mean(errors < 0.02) > 0.98
    assert mixed < 0.01
    gt = scene.gt
    for image in rec.images.values():                 # the poses stay fixed
        gt_pose = gt.find_image_with_name(image.name).cam_from_world()
        assert np.allclose(image.cam_from_world().matrix(), gt_pose.matrix(), atol=1e-9)
    assert pycolmap.Reconstruction(sfm_dir).num_points3D() == rec.num_points3D()


def test_triangulation_sets_the_calibrated_config(triangulated):
    """pycolmap 4.2 ignores UNDEFINED two-view geometries (hloc's default): every verified pair must be CALIBRATED."""
    _, sfm_dir = triangulated
    geometries = database.read_two_view_geometries(sfm_dir / "database.db")
    assert len(geometries) == N_CAMS * (N_CAMS - 1) // 2
    assert {int(tvg.config) for tvg in geometries.values()} == {CALIBRATED}


def test_hloc_two_view_geometry_without_config_triangulates_nothing(scene, tmp_path, monkeypatch):
    """The trap itself: hloc's ``TwoViewGeometry(inlier_matches=...)`` (config UNDEFINED) -> 0 points in pycolmap
    4.2.1. If pycolmap stops ignoring such pairs this test fails; the CALIBRATED guard is then merely redundant."""
    monkeypatch.setattr(database, "two_view_geometry",
                        lambda inliers, config: pycolmap.TwoViewGeometry(inlier_matches=inliers))
    rec = triangulation.main(tmp_path / "tri", scene.gt_dir, scene.images, scene.pairs, scene.features,
                             scene.matches)
    assert configs(tmp_path / "tri" / "database.db") == {int(pycolmap.TwoViewGeometryConfiguration.UNDEFINED)}
    assert rec.num_points3D() == 0


def test_epipolar_verification_drops_the_outliers(scene, triangulated):
    _, sfm_dir = triangulated
    geometries = database.read_two_view_geometries(sfm_dir / "database.db")
    ids = {name: i + 1 for i, name in enumerate(scene.names)}
    kept_true = kept_false = n_true = n_false = 0
    for (a, b), stored in scene.stored.items():
        key = (a, b) if ids[a] < ids[b] else (b, a)
        inliers = geometries[key].inlier_matches.astype(np.int64)
        if key != (a, b):
            inliers = inliers[:, ::-1]
        kept = {tuple(m) for m in inliers}
        is_kept = np.array([tuple(m) in kept for m in stored])
        truth = scene.true[(a, b)]
        kept_true += int((is_kept & truth).sum())
        kept_false += int((is_kept & ~truth).sum())
        n_true += int(truth.sum())
        n_false += int((~truth).sum())
        assert is_kept.sum() == len(kept)      # no inlier outside the stored matches
    assert n_false >= OUTLIER_FRAC * N_POINTS * len(scene.stored) * 0.9
    assert kept_true >= 0.995 * n_true       # 4 px threshold vs 0.3 px noise
    assert kept_false <= 0.05 * n_false      # a random wrong match lies in the 4 px epipolar band rarely
    assert abs((kept_true + kept_false) - n_true) <= 0.02 * n_true


def test_triangulation_verification_variants(scene, tmp_path):
    """RANSAC re-estimation (cameras carry a prior focal: E, CALIBRATED) and no verification at all."""
    for kwargs in ({"estimate_two_view_geometries": True}, {"skip_geometric_verification": True}):
        sfm_dir = tmp_path / next(iter(kwargs))
        rec = triangulation.main(sfm_dir, scene.gt_dir, scene.images, scene.pairs, scene.features, scene.matches,
                                 **kwargs)
        assert rec.num_points3D() >= 0.9 * N_POINTS, kwargs
        assert np.median(true_point_errors(rec, scene)[0]) < 0.005, kwargs
        assert configs(sfm_dir / "database.db") == {CALIBRATED}, kwargs


# ---------------------------------------------------------------------------------------------------------------
# database import details and bad input

def test_import_matches_deduplicates_and_filters_scores(scene, tmp_path):
    a, b, c = scene.names[:3]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{a} {b}\n{b} {a}\n{a} {a}\n{a} {b}\n{c} {a}")
    db_path = tmp_path / "database.db"
    image_ids = database.create_db_from_model(scene.gt, db_path)
    with pycolmap.Database.open(db_path) as db:
        database.import_features(image_ids, db, scene.features)
        assert db.read_keypoints(image_ids[a])[:, :2] == pytest.approx(get_keypoints(scene.features, a) + 0.5)
        written = database.import_matches(image_ids, db, pairs, scene.matches, min_match_score=0.6)
        assert written == [(a, b), (c, a)]
        assert db.num_matched_image_pairs() == 2
        for x, y in written:
            m, scores = get_matches(scene.matches, x, y)
            stored = db.read_matches(image_ids[x], image_ids[y])
            assert len(stored) == int((scores > 0.6).sum()) > 0
            assert {tuple(r) for r in stored.astype(int)} == {tuple(r) for r in m[scores > 0.6]}


def test_pair_with_an_image_missing_from_the_features_file(scene, tmp_path):
    missing = scene.names[5]
    features = tmp_path / "features.h5"
    shutil.copy(scene.features, features)
    with h5py.File(features, "a") as fd:
        del fd[missing]
    first_pair = next(p for p in scene.stored if missing in p)
    with pytest.raises(MissingFeaturesError) as err:
        reconstruction.main(tmp_path / "sfm", scene.images, scene.pairs, features, scene.matches)
    assert f"({first_pair[0]}, {first_pair[1]})" in str(err.value)
    assert str(features) in str(err.value) and isinstance(err.value, ValueError)
    with pytest.raises(MissingFeaturesError, match=missing):
        triangulation.main(tmp_path / "tri", scene.gt_dir, scene.images, scene.pairs, features, scene.matches)


def test_pair_missing_from_the_matches_file(scene, tmp_path):
    a, b = scene.names[0], scene.names[7]
    matches = tmp_path / "matches.h5"
    shutil.copy(scene.matches, matches)
    with h5py.File(matches, "a") as fd:
        del fd[names_to_pair(a, b)]
    with pytest.raises(MissingPairError, match=f"pair \\({a}, {b}\\)"):
        triangulation.main(tmp_path / "tri", scene.gt_dir, scene.images, scene.pairs, scene.features, matches)


def test_match_index_out_of_range(scene, tmp_path):
    a, b = scene.names[1], scene.names[2]
    matches = tmp_path / "matches.h5"
    shutil.copy(scene.matches, matches)
    with h5py.File(matches, "a") as fd:
        m0 = fd[names_to_pair(a, b)]["matches0"]
        m0[3] = len(scene.kp_point[b]) + 10
    with pytest.raises(InvalidMatchesError, match=f"pair \\({a}, {b}\\)"):
        reconstruction.main(tmp_path / "sfm", scene.images, scene.pairs, scene.features, matches)


def test_unknown_image_in_pairs_and_bad_options(scene, tmp_path):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{scene.names[0]} left/nope.png")
    with pytest.raises(SfMInputError, match="left/nope.png"):
        triangulation.main(tmp_path / "tri", scene.gt_dir, scene.images, pairs, scene.features, scene.matches)
    with pytest.raises(OptionsError, match="ba_refine_focal_lenght"):
        reconstruction.main(tmp_path / "sfm", scene.images, scene.pairs, scene.features, scene.matches,
                            mapper_options={"ba_refine_focal_lenght": False})
    with pytest.raises(OptionsError, match="mapper"):
        reconstruction.mapper_options_for("sequential")
    with pytest.raises(OptionsError, match="camera_mode"):
        database.to_camera_mode("per_camera")


def test_mapper_options_and_option_strings():
    opts = reconstruction.mapper_options_for("hierarchical", {"ba_refine_focal_length": False,
                                                              "clustering_options": {"leaf_max_num_images": 50}})
    assert opts.incremental_options.ba_refine_focal_length is False
    assert opts.clustering_options.leaf_max_num_images == 50
    opts = reconstruction.mapper_options_for("global", {"mapper": {"global_positioning": {"use_gpu": False}}})
    assert opts.mapper.global_positioning.use_gpu is False
    parsed = triangulation.parse_option_args(["ba_refine_focal_length=False", "triangulation.min_angle=1"],
                                             pycolmap.IncrementalPipelineOptions())
    assert parsed == {"ba_refine_focal_length": False, "triangulation": {"min_angle": 1.0}}
    with pytest.raises(OptionsError, match="nope"):
        triangulation.parse_option_args(["nope=1"], pycolmap.IncrementalPipelineOptions())
    with pytest.raises(OptionsError, match="True or False"):
        triangulation.parse_option_args(["ba_refine_focal_length=1"], pycolmap.IncrementalPipelineOptions())


# ---------------------------------------------------------------------------------------------------------------
# alignment

def test_align_and_compare_measures_pose_errors(scene):
    gt = scene.gt
    moved = scene.gt
    sim = pycolmap.Sim3d(2.5, pycolmap.Rotation3d(np.array([0.3, -0.2, 0.9])), np.array([1.0, -4.0, 2.0]))
    moved.transform(sim)
    res = alignment.align_and_compare(moved, gt)
    assert res["scale"] == pytest.approx(1 / 2.5, rel=1e-9)
    assert res["max_rotation_error_deg"] < 1e-6 and res["max_centre_error"] < 1e-9
    aligned = scene.gt
    aligned.transform(sim)
    aligned.transform(alignment.gt_from_rec_sim3d(res))
    for image in aligned.images.values():
        assert np.allclose(image.projection_center(), gt.find_image_with_name(image.name).projection_center())

    poses = camera_poses()
    tilt = pycolmap.Rotation3d(np.deg2rad(1.0) * np.array([0.0, 1.0, 0.0])).matrix()
    rot, t = poses[3]
    centre = -rot.T @ t
    poses[3] = (tilt @ rot, -(tilt @ rot) @ centre)          # same centre, rotated by 1 degree
    res = alignment.align_and_compare(make_model(scene.names, poses), gt, method="centres")
    assert res["rotation_errors_deg"][scene.names[3]] == pytest.approx(1.0, abs=1e-6)
    assert res["median_rotation_error_deg"] < 1e-6 and res["max_centre_error"] < 1e-9
    res = alignment.align_and_compare(make_model(scene.names, poses), gt)     # rotation from the orientations:
    assert res["rotation_errors_deg"][scene.names[3]] == pytest.approx(7 / 8, abs=1e-3)   # 1/8 goes to the mean
    assert res["median_rotation_error_deg"] == pytest.approx(1 / 8, abs=1e-3)
    poses = camera_poses()
    rot, t = poses[6]
    poses[6] = (rot, t + rot @ np.array([0.0, 0.1, 0.0]))   # centre moved by 0.1
    res = alignment.align_and_compare(make_model(scene.names, poses), gt)
    assert max(res["centre_errors"], key=res["centre_errors"].get) == scene.names[6]
    assert res["max_centre_error"] > 0.05
    assert res["max_relative_centre_error"] == pytest.approx(res["max_centre_error"] / res["scene_size"])
    renamed = scene.names[:6] + ["other.png"] + scene.names[7:]
    res = alignment.align_and_compare(make_model(renamed, camera_poses()), gt)
    assert res["missing"] == [scene.names[6]] and res["num_common"] == N_CAMS - 1
    assert res["max_centre_error"] < 1e-9
    with pytest.raises(alignment.AlignmentError, match="in common"):
        alignment.align_and_compare(make_model(["x.png", "y.png"] + scene.names[2:3], poses[:3]), gt)
