"""``map_images`` / ``vmatcher-hloc map``: an image folder -> a COLMAP model, through the real HDF5 + pycolmap path.

An oracle dense matcher (ground-truth correspondences of the synthetic scene, plus outliers) must give every
mapper every image with the true poses; the real network must map small images; bad input gets a clear message.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from vmatcher_hloc import cli
from vmatcher_hloc.images import load_and_preprocess
from vmatcher_hloc.matching import dense, get_conf
from vmatcher_hloc.sfm.alignment import align_and_compare
from vmatcher_hloc.sfm.mapping import MappingError, map_images
from vmatcher_hloc.synthetic import make_scene

SIZE = (640, 480)


def _key(image: torch.Tensor) -> str:
    return hashlib.sha1(image.detach().cpu().float().numpy().tobytes()).hexdigest()


class Oracle:
    """Dense matcher with the scene's true correspondences (hloc's convention: pixel centres at integers),
    on the pixel grid of image 1 (the lattice side), plus ``outliers`` random wrong matches per pair."""

    def __init__(self, scene, image_paths: list[Path], outliers: float = 0.15, seed: int = 0):
        self.scene, self.outliers, self.rng = scene, outliers, np.random.default_rng(seed)
        self.index = {_key(load_and_preprocess(p).tensor): i for i, p in enumerate(image_paths)}

    def __call__(self, data: dict) -> dict:
        i, j = self.index[_key(data["image0"][0])], self.index[_key(data["image1"][0])]
        uv_j, uv_i = self.scene.correspondences(j, i, step=14)
        k0, k1 = uv_i - 0.5, uv_j - 0.5
        n_out = int(self.outliers * len(k0))
        h, w = data["image0"].shape[-2:]
        k0 = np.concatenate([k0, self.rng.uniform(0, [w - 1, h - 1], (n_out, 2))])
        k1 = np.concatenate([k1, k1[self.rng.integers(0, len(k1), n_out)]])
        return {"keypoints0": torch.from_numpy(k0).float(), "keypoints1": torch.from_numpy(k1).float(),
                "scores": torch.full((len(k0),), 0.9)}


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    scene = make_scene(num_views=6, image_size=SIZE, seed=3)
    files = scene.write(tmp_path_factory.mktemp("scene"), image_format="png")
    return scene, files


def oracle_conf(scene, files, monkeypatch) -> dict:
    oracle = Oracle(scene, [Path(files.images) / n for n in files.image_names])
    monkeypatch.setitem(dense.MATCHERS, "oracle", lambda conf: oracle)
    conf = get_conf("vmatcher")
    conf["model"] = {"name": "oracle"}
    return conf


@pytest.mark.parametrize("mapper", ["incremental", "global", "hierarchical"])
def test_oracle_matches_give_the_true_poses_with_every_mapper(scene_files, tmp_path, monkeypatch, mapper):
    scene, files = scene_files
    conf = oracle_conf(scene, files, monkeypatch)
    focal = scene.views[0].K[0, 0]
    summary = map_images(files.images, tmp_path / "out", conf=conf, mapper=mapper, camera_mode="single",
                         camera_model="PINHOLE", camera_params=f"{focal},{focal},{SIZE[0] / 2},{SIZE[1] / 2}")
    assert summary["num_reg_images"] == summary["num_input_images"] == 6
    result = align_and_compare(pycolmap.Reconstruction(summary["model"]), pycolmap.Reconstruction(str(files.gt_model)))
    assert result["num_common"] == 6
    assert result["max_rotation_error_deg"] < 0.1
    assert result["max_centre_error"] < 0.01 * scene.scene_size()
    written = json.loads((tmp_path / "out" / "sfm" / "summary.json").read_text())
    assert written["num_points3D"] == summary["num_points3D"] > 500
    assert set(written["seconds"]) >= {"pairs", "matching", "database", "verification", "mapping"}
    assert written["models"][0]["registered_images"] == 6


def test_triangulation_from_true_poses_puts_points_at_the_true_depth(scene_files, tmp_path, monkeypatch):
    scene, files = scene_files
    conf = oracle_conf(scene, files, monkeypatch)
    pairs = tmp_path / "pairs.txt"
    names = files.image_names
    pairs.write_text("\n".join(f"{a} {b}" for i, a in enumerate(names) for b in names[i + 1:]))
    # a reference model with the true poses and no points (what a user triangulates into)
    reference = pycolmap.Reconstruction(str(files.gt_model))
    for point_id in list(reference.point3D_ids()):
        reference.delete_point3D(point_id)
    (tmp_path / "reference").mkdir()
    reference.write(str(tmp_path / "reference"))
    from vmatcher_hloc.matching import main as match_dense
    from vmatcher_hloc.sfm import triangulation

    features, matches = match_dense(conf, pairs, files.images, tmp_path / "out")
    rec = triangulation.main(tmp_path / "out" / "sfm", tmp_path / "reference", files.images, pairs, features, matches)
    assert rec.num_points3D() > 500
    depth_errors = []
    for image in rec.images.values():
        i = names.index(image.name)
        observed = [p2d for p2d in image.points2D if p2d.has_point3D()]
        xy = np.array([p2d.xy for p2d in observed])
        xyz = np.array([rec.points3D[p2d.point3D_id].xyz for p2d in observed])
        true = scene.depth_at(i, xy)
        estimated = scene.views[i].project(xyz)[1]
        ok = true > 0
        depth_errors.extend(np.abs(estimated[ok] - true[ok]) / true[ok])
    assert len(depth_errors) > 500
    assert np.median(depth_errors) < 5e-3 and np.percentile(depth_errors, 95) < 2e-2  # merged keypoints: ~0.3 px


@pytest.mark.slow
def test_real_network_maps_small_images(tmp_path):
    """The shipped weights through the whole pipeline on a small synthetic scene (floors below what it gives:
    4 / 4 images, about 200 points)."""
    scene = make_scene(num_views=4, image_size=(480, 360), seed=0)
    files = scene.write(tmp_path / "scene")
    summary = map_images(files.images, tmp_path / "out", variant="T", weights="shipped")
    assert summary["model"] is not None, summary
    assert summary["num_reg_images"] >= 3 and summary["num_points3D"] >= 100
    rec = pycolmap.Reconstruction(summary["model"])
    assert rec.num_reg_images() == summary["num_reg_images"]
    assert summary["mean_reprojection_error"] < 1.5


class NoMatches:
    calls = 0

    def __call__(self, data: dict) -> dict:
        type(self).calls += 1
        z = torch.zeros((0, 2))
        return {"keypoints0": z, "keypoints1": z.clone(), "scores": torch.zeros(0)}


def test_bad_input(tmp_path, monkeypatch, capsys, scene_files):
    _, files = scene_files
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MappingError, match=f"no images found in {empty}"):
        map_images(empty, tmp_path / "o1")
    assert cli.main(["map", "--images", str(empty), "--outputs", str(tmp_path / "o1")]) == 2
    assert "no images found" in capsys.readouterr().err

    single = tmp_path / "single"
    single.mkdir()
    (single / "only.png").write_bytes((Path(files.images) / files.image_names[0]).read_bytes())
    (single / "notes.txt").write_text("not an image")
    with pytest.raises(MappingError, match="only one image .*only.png"):
        map_images(single, tmp_path / "o2")

    with pytest.raises(MappingError, match="sequential:N"):
        map_images(files.images, tmp_path / "o3", pairs="sequential")


def test_no_overlap_is_no_model_with_exit_code_1_and_a_rerun_reuses_the_matching(tmp_path, monkeypatch, capsys,
                                                                                   scene_files, caplog):
    _, files = scene_files
    images = tmp_path / "images"
    images.mkdir()
    for name in files.image_names[:3]:
        (images / name).write_bytes((Path(files.images) / name).read_bytes())
    (images / "readme.md").write_text("skip me")
    monkeypatch.setitem(dense.MATCHERS, "vmatcher", lambda conf: NoMatches())
    args = ["map", "--images", str(images), "--outputs", str(tmp_path / "out"), "--weights", "random"]
    with caplog.at_level("WARNING"):
        assert cli.main(args) == 1
    assert "no model" in capsys.readouterr().out
    assert "readme.md" in caplog.text  # the skipped file is named
    summary = json.loads((tmp_path / "out" / "sfm" / "summary.json").read_text())
    assert summary["model"] is None and summary["skipped_files"] == ["readme.md"]
    calls = NoMatches.calls
    assert cli.main(args) == 1
    assert NoMatches.calls == calls  # every pair was already in the matches file


def test_mapper_trials_reach_the_mapper(tmp_path, monkeypatch, scene_files):
    """``map --mapper-trials N`` / ``--no-camera-repair`` -> map_images -> reconstruction.main; without them the
    library defaults stand."""
    import vmatcher_hloc.sfm.mapping as mapping
    from vmatcher_hloc.sfm.reconstruction import DEFAULT_MAPPER_TRIALS

    _, files = scene_files
    seen = []
    monkeypatch.setattr(mapping, "match_dense", lambda conf, pairs, images, outputs, **kw: (outputs / "f.h5",
                                                                                          outputs / "m.h5"))
    monkeypatch.setattr(mapping, "reconstruct",
                        lambda *a, mapper_trials, repair_cameras, **kw: seen.append((mapper_trials, repair_cameras)))
    args = ["map", "--images", str(files.images), "--outputs", str(tmp_path / "out"), "--weights", "random"]
    assert cli.main(args + ["--mapper-trials", "1"]) == 1 and cli.main(args) == 1  # (no model: reconstruct is fake)
    assert cli.main(args + ["--no-camera-repair"]) == 1
    assert seen == [(1, True), (DEFAULT_MAPPER_TRIALS, True), (DEFAULT_MAPPER_TRIALS, False)]
