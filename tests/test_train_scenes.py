"""Depth-supervised training scenes: synthetic, RGB-D and SfM frames -> MegaDepth layout -> correct ground truth;
the trainer's mixed kind draws depth and homography batches."""

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from vmatcher_hloc.errors import ImageError
from vmatcher_hloc.synthetic import make_scene
from vmatcher_hloc.train.datasets import MegaDepthDataset, rotate_view1
from vmatcher_hloc.train.scenes import (Frame, covisibility, interpolate_sparse, resize_frame, sfm_frames,
                                        splat_sparse, synthetic_frames, write_scene)
from vmatcher_hloc.train.supervision import cell_points, coarse_supervision


@pytest.fixture(scope="module")
def scene():
    return make_scene(num_views=3, image_size=(192, 144), arc_deg=30, seed=5, supersample=1)


def test_synthetic_scene_ground_truth_matches_the_generator(scene, tmp_path):
    """Coarse ground truth from the exported depth, K and poses lands where the generator projects the same
    points (checks the half-pixel shift between COLMAP pixels and the reference's integer pixel centres)."""
    npz = write_scene(synthetic_frames(scene), tmp_path, "syn", min_overlap=0.0)
    ds = MegaDepthDataset(tmp_path, npz, img_resize=192, depth_pad=None, img_padding=False)
    assert len(ds) == 3  # all pairs of 3 views overlap
    s = ds[0]
    batch = default_collate([s])
    h, w = s["image0"].shape[-2] // 8, s["image0"].shape[-1] // 8
    spv = coarse_supervision(batch, (h, w), (h, w))
    assert len(spv["spv_i_ids"]) > 100
    (i0, i1), _, _ = ds.pairs[0]
    pts0 = cell_points(spv["spv_i_ids"], w).numpy()  # integer pixel centres
    world, ok = scene.lift(i0, pts0 + 0.5)
    uv1, _ = scene.project(i1, world[ok])
    j_expected = np.round((uv1 - 0.5) / 8)
    j_gt = cell_points(spv["spv_j_ids"], w).numpy()[ok] / 8
    assert ok.mean() > 0.95
    assert (np.abs(j_expected - j_gt).max(axis=1) == 0).mean() > 0.97


@pytest.mark.parametrize("angle", [35.0, -60.0])
def test_turned_second_view_keeps_the_ground_truth_exact(scene, tmp_path, angle):
    """Turning view 1 about its optical axis (resized and zero-padded images, scale != 1): the coarse ground
    truth lands where the generator's projection, turned by K R_z K^-1, puts the same points; the image content
    turns with it."""
    npz = write_scene(synthetic_frames(scene), tmp_path, "syn", min_overlap=0.0)
    ds = MegaDepthDataset(tmp_path, npz, img_resize=160, depth_pad=192, img_padding=True)
    s = ds[0]
    r = rotate_view1(s, angle)
    assert torch.equal(r["image0"], s["image0"]) and torch.equal(r["mask1"], s["mask1"])
    batch = default_collate([r])
    side = s["image0"].shape[-1] // 8
    spv = coarse_supervision(batch, (side, side), (side, side))
    assert len(spv["spv_i_ids"]) > 50
    (i0, i1), _, _ = ds.pairs[0]
    scale0, scale1 = s["scale0"].numpy(), s["scale1"].numpy()
    pts0 = cell_points(spv["spv_i_ids"], side).numpy() * scale0  # original integer-centre pixels
    world, ok = scene.lift(i0, pts0 + 0.5)
    uv1, _ = scene.project(i1, world[ok])
    t = np.radians(angle)
    Rz = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    K = s["K1"].double().numpy()
    turned = (K @ Rz @ np.linalg.inv(K) @ np.c_[uv1 - 0.5, np.ones(len(uv1))].T).T
    j_expected = np.round(turned[:, :2] / turned[:, 2:] / scale1 / 8)
    j_gt = cell_points(spv["spv_j_ids"], side).numpy()[ok] / 8
    assert ok.mean() > 0.95
    assert (np.abs(j_expected - j_gt).max(axis=1) == 0).mean() > 0.95
    # content: the turned image at a turned point shows what the original showed there
    S = np.diag([*scale1, 1.0])  # resized -> original pixels
    H = np.linalg.inv(S) @ K @ Rz @ np.linalg.inv(K) @ S
    img0, img1 = s["image1"][0].numpy(), r["image1"][0].numpy()
    ys, xs = np.mgrid[20:100:7, 20:140:7]
    q = H @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    u, v = np.round(q[0] / q[2]).astype(int), np.round(q[1] / q[2]).astype(int)
    inside = (u >= 0) & (v >= 0) & (u < 160) & (v < 120)
    diff = np.abs(img1[v[inside], u[inside]] - img0[ys.ravel()[inside], xs.ravel()[inside]])
    assert inside.sum() > 50 and np.median(diff) < 0.05
    assert r["image1"][0, 130:].abs().max() == 0  # the zero padding stays black


def test_covisibility_and_pairs(scene, tmp_path):
    frames = list(synthetic_frames(scene))
    assert covisibility(frames[0], frames[0]) == pytest.approx(1.0, abs=0.02)
    far = Frame("far", frames[1].image, frames[1].depth, frames[1].K, frames[1].T_w2c.copy())
    far.T_w2c[:3, 3] += [100.0, 0, 0]  # moved far away sideways: sees nothing of frame 0
    assert covisibility(frames[0], far) == 0.0
    npz = write_scene(frames, tmp_path, "syn", min_overlap=0.99)
    assert len(np.load(npz, allow_pickle=True)["pair_infos"]) == 0


def test_resize_and_splat():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    depth = np.zeros((80, 100), np.float32)
    depth[40, 50], depth[42, 50] = 2.0, 4.0
    grown = splat_sparse(depth, 3)
    assert grown[41, 50] == 2.0 and grown[40, 53] == 2.0 and grown[45, 50] == 4.0 and grown[40, 56] == 0
    f = resize_frame(Frame("a", np.zeros((80, 100, 3), np.uint8), depth, K, np.eye(4)), 50)
    assert f.depth.shape == (40, 50) and f.K[0, 2] == pytest.approx(24.5) and f.K[0, 0] == pytest.approx(50)


def test_trainer_mixed_kind_draws_both_sources(scene, tmp_path):
    import cv2

    from vmatcher_hloc.train.trainer import TrainConfigError, Trainer, load_config

    npz = write_scene(synthetic_frames(scene), tmp_path / "scenes", "syn", min_overlap=0.0)
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "p.png"), cv2.resize(scene.render(0)[0], (256, 192)))
    overrides = [f"run_dir={tmp_path / 'run'}", "model_overrides={num_layers: 2}", "max_steps=4",
                 "data.kind=mixed", f"data.sources=[{photos}]", "log_every_steps=1", "precision=fp32",
                 f"data.megadepth={{root: {tmp_path / 'scenes'}, npz: [{npz}], img_resize: 96, depth_pad: 192}}",
                 "data.homography={size: [64, 64]}", "data.homography_fraction=0.5",
                 "optim.batch_size=1", "optim.accumulation=1", "val_every_steps=0"]
    t = Trainer(load_config(None, overrides))
    kinds = []
    for _ in range(12):
        kinds.append("H_0to1" in t._next_batch())
    assert 0 < sum(kinds) < 12  # both sources drawn
    t.samples = 0
    assert [("H_0to1" in t._next_batch()) for _ in range(12)] == kinds  # the draw is resumable
    t.samples = 0
    t.run()
    assert t.step == 4
    with pytest.raises(TrainConfigError, match="homography_fraction"):
        Trainer(load_config(None, overrides + ["data.homography_fraction=1.0"]))
    # data.megadepth.max_angle turns the depth pairs' second view: same pair, a rotation about the z axis added
    turned = Trainer(load_config(None, [o.replace("depth_pad: 192", "depth_pad: 192, max_angle: 40")
                                        for o in overrides]))
    plain_set, turned_set = t.train_sets[0][0], turned.train_sets[0][0]
    a, b = plain_set[3], turned_set[3]
    assert a["pair_names"] == b["pair_names"] and plain_set.max_angle == 0
    R = b["T_0to1"][:3, :3].double() @ a["T_0to1"][:3, :3].double().T
    angle = np.degrees(np.arctan2(R[1, 0], R[0, 0]))
    assert 0 < abs(angle) <= 40 and float(R[2, 2]) == pytest.approx(1.0, abs=1e-5)


def test_interpolate_sparse_is_exact_on_a_plane_and_leaves_long_triangles_empty():
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 99, (400, 2))
    plane = lambda u, v: 0.5 + 0.001 * u - 0.0005 * v  # noqa: E731  inverse depth of a plane: affine in pixels
    z = 1.0 / plane(uv[:, 0], uv[:, 1])
    depth = interpolate_sparse(uv, z, (80, 100), max_edge=20)
    ys, xs = np.nonzero(depth > 0)
    assert len(ys) > 0.7 * 80 * 100
    np.testing.assert_allclose(depth[ys, xs], 1.0 / plane(xs, ys), rtol=1e-5)
    far = interpolate_sparse(np.array([[5.0, 5], [90, 5], [50, 70]]), np.ones(3), (80, 100), max_edge=20)
    assert not far.any()  # one triangle with 85 px edges: not filled
    tri = np.array([[5.0, 5], [15, 5], [10, 12]])
    assert interpolate_sparse(tri, np.ones(3), (20, 20), max_edge=20).any()
    assert not interpolate_sparse(tri, np.array([1.0, 1.0, 2.0]), (20, 20), max_edge=20).any()  # a depth edge


def test_sfm_frames_put_the_true_depth_at_the_model_points(tmp_path):
    """A COLMAP model (the synthetic scene's exact one) -> frames whose depth is the scene's depth where known,
    in the resized image's integer-centred pixels, and ground truth that lands where the generator projects."""
    scene = make_scene(num_views=3, image_size=(192, 144), arc_deg=30, seed=5, supersample=1)
    files = scene.write(tmp_path / "syn", num_points=3000)
    frames = list(sfm_frames(files.gt_model, files.images, max_side=128, splat_radius=0, max_edge=10))
    assert [f.image.shape for f in frames] == [(96, 128, 3)] * 3
    for i, f in enumerate(frames):
        ys, xs = np.nonzero(f.depth > 0)
        assert len(ys) > 0.3 * f.depth.size
        true = scene.depth_at(i, np.stack([xs, ys], 1) * 1.5 + 0.75)  # integer centres -> COLMAP pixels at 192 px
        rel = np.abs(f.depth[ys, xs] - true) / true
        assert np.median(rel) < 1e-3 and np.mean(rel < 0.01) > 0.95
    npz = write_scene(frames, tmp_path / "scenes", "sfm", min_overlap=0.05, max_overlap=1.0, sparse=True)
    ds = MegaDepthDataset(tmp_path / "scenes", npz, img_resize=128, depth_pad=None, img_padding=False,
                          symmetric=True)
    assert len(ds) == 2 * len(ds.pairs) == 6
    (i0, i1), _, _ = ds.pairs[0]
    for k, (a, b) in ((0, (i0, i1)), (len(ds.pairs), (i1, i0))):  # a pair and its swapped twin
        batch = default_collate([ds[k]])
        h, w = batch["image0"].shape[-2] // 8, batch["image0"].shape[-1] // 8
        spv = coarse_supervision(batch, (h, w), (h, w))
        assert len(spv["spv_i_ids"]) > 30
        world, ok = scene.lift(a, cell_points(spv["spv_i_ids"], w).numpy() * 1.5 + 0.75)
        uv1, _ = scene.project(b, world[ok])
        j_expected = np.round(((uv1 - 0.75) / 1.5) / 8)
        assert ok.mean() > 0.95
        assert (np.abs(j_expected - cell_points(spv["spv_j_ids"], w).numpy()[ok] / 8).max(1) == 0).mean() > 0.95


def test_sfm_frames_add_the_points_of_a_model_at_the_same_poses(tmp_path):
    """A second model at the same poses (--densify's triangulation) adds its points to the known depth, with the
    true depth; one with another pose is refused, naming the image."""
    import pycolmap

    scene = make_scene(num_views=3, image_size=(192, 144), arc_deg=30, seed=5, supersample=1)
    sparse = scene.write(tmp_path / "sparse", num_points=150)
    dense = scene.write(tmp_path / "dense", num_points=3000)
    kwargs = dict(max_side=128, splat_radius=0, max_edge=0)
    alone = list(sfm_frames(sparse.gt_model, sparse.images, **kwargs))
    both = list(sfm_frames(sparse.gt_model, sparse.images, extra_models=[dense.gt_model], **kwargs))
    for i, (a, b) in enumerate(zip(alone, both)):
        assert (b.depth > 0).sum() > 5 * (a.depth > 0).sum()
        ys, xs = np.nonzero(b.depth > 0)
        true = scene.depth_at(i, np.stack([xs, ys], 1) * 1.5 + 0.75)
        rel = np.abs(b.depth[ys, xs] - true) / true  # the point's depth at its nearest pixel's centre
        assert np.median(rel) < 5e-3 and np.mean(rel < 0.02) > 0.95
    moved = pycolmap.Reconstruction(str(dense.gt_model))
    image = next(iter(moved.images.values()))
    pose = image.cam_from_world()
    image.frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, pose.translation + 0.01)
    (tmp_path / "moved").mkdir()
    moved.write(str(tmp_path / "moved"))
    with pytest.raises(ImageError, match=image.name):
        next(sfm_frames(sparse.gt_model, sparse.images, extra_models=[tmp_path / "moved"], **kwargs))
