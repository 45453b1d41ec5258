"""The synthetic scene generator: projection/texture alignment, depth, correspondences, COLMAP export."""

from __future__ import annotations

import numpy as np
import pytest

from vmatcher_hloc import synthetic as S

W, H = 320, 240


@pytest.fixture(scope="module")
def scene() -> S.SyntheticScene:
    return S.make_scene(num_views=4, image_size=(W, H), arc_deg=30.0, seed=0)


def _dot_scene(view: S.View, supersample: int, center_texel: tuple[float, float], sigma: float = 2.0):
    """One 2 m x 2 m face (normal +Z, at Z = 0) with a dark Gaussian dot on a white 256^2 texture."""
    T = 256
    yy, xx = np.mgrid[0:T, 0:T] + 0.5  # texel centres, corner origin
    s0, t0 = center_texel
    tex = np.rint(255 - 200 * np.exp(-((xx - s0) ** 2 + (yy - t0) ** 2) / (2 * sigma ** 2))).astype(np.uint8)
    face = S.Face(origin=[-1, -1, 0], u_axis=[2, 0, 0], v_axis=[0, 2, 0], texture=0,
                  tex_from_ab=[[T, 0, 0], [0, T, 0]])
    sc = S.SyntheticScene(views=[view], faces=[face], textures=[np.repeat(tex[..., None], 3, 2)],
                          supersample=supersample)
    return sc, face.point(s0 / T, t0 / T)


def _centroid(rgb: np.ndarray, uv: np.ndarray, r: int = 8) -> np.ndarray:
    g = 255.0 - rgb[..., 0].astype(np.float64)
    cx, cy = int(uv[0]), int(uv[1])
    w = g[cy - r:cy + r + 1, cx - r:cx + r + 1]
    w = np.clip(w - np.median(g[cy - 20:cy + 21, cx - 20:cx + 21]), 0, None)
    ys, xs = np.mgrid[cy - r:cy + r + 1, cx - r:cx + r + 1] + 0.5  # COLMAP coordinates of pixel centres
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


@pytest.mark.parametrize("cam, target, tol", [
    ([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], 0.02),  # fronto-parallel
    ([1.5, -1.0, 2.0], [-0.2, 0.1, 0.0], 0.03),  # oblique, perspective
    ([0.1, 0.05, 6.0], [-0.3, 0.2, 0.0], 0.03),  # far: minified, mipmapped
])
@pytest.mark.parametrize("supersample", [1, 2])
def test_texture_point_lands_at_projection(cam, target, tol, supersample):
    K = S.intrinsics(W, H, 300.0)
    view = S.look_at(cam, target, K, W, H, up=(0, 1, 0))
    sc, X = _dot_scene(view, supersample, (100.3, 140.7))
    rgb, depth = sc.render(0)
    uv, z = sc.project(0, X)
    err = _centroid(rgb, uv[0]) - uv[0]
    assert np.abs(err).max() < tol, err
    # the depth map at the nearest pixel centre is that plane's depth there
    j, i = np.floor(uv[0]).astype(int)
    centre = np.array([[j + 0.5, i + 0.5]])
    expected = sc.backproject(0, centre, depth[i, j])
    assert abs(expected[0, 2]) < 1e-5  # on the plane Z = 0
    assert depth[i, j] == pytest.approx(z[0], rel=0.02)


def test_project_backproject_roundtrip(scene):
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [W, H], (500, 2))
    z = rng.uniform(0.5, 20, 500)
    X = scene.backproject(2, uv, z)
    uv2, z2 = scene.project(2, X)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, z, rtol=1e-12)
    v = scene.views[2]
    np.testing.assert_allclose(v.center, -v.R.T @ v.t)
    np.testing.assert_allclose(scene.project(2, v.center[None] + v.R[2] * 4.0)[0][0], v.K[:2, 2], atol=1e-9)


def test_depth_map_matches_ray_casting(scene):
    for i in (0, 3):
        depth = scene.depth_map(i)
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        exact = scene.depth_at(i, scene.views[i].pixel_centers(1)).reshape(H, W)
        np.testing.assert_array_equal(depth > 0, exact > 0)
        np.testing.assert_allclose(depth, exact, rtol=2e-7)
        assert (depth > 0).mean() > 0.9  # the scene fills the frame
        assert depth[depth > 0].max() / depth[depth > 0].min() > 2  # several depths, parallax


def test_depth_consistency_across_views(scene):
    depth0 = scene.depth_map(0)
    uv0 = scene.views[0].pixel_centers(4)
    d = depth0[(uv0[:, 1] - 0.5).astype(int), (uv0[:, 0] - 0.5).astype(int)]
    X = scene.backproject(0, uv0[d > 0], d[d > 0])
    vis, uv1 = scene.visible(2, X, rel_tol=1e-5)
    assert vis.mean() > 0.4
    _, z1 = scene.project(2, X[vis])
    np.testing.assert_allclose(scene.depth_at(2, uv1[vis]), z1, rtol=1e-5)
    # against the rendered depth map of view 2, bilinearly interpolated at the projections
    from scipy.ndimage import map_coordinates

    depth2 = scene.depth_map(2).astype(np.float64)
    interp = map_coordinates(depth2, [uv1[vis, 1] - 0.5, uv1[vis, 0] - 0.5], order=1, mode="nearest")
    rel = np.abs(interp - z1) / z1
    assert np.median(rel) < 1e-4 and np.mean(rel < 1e-2) > 0.97


def test_correspondences_reproject(scene):
    uv0, uv1, X = scene.correspondences(0, 1, step=6, return_points=True)
    assert len(uv0) > 0.5 * len(scene.views[0].pixel_centers(6))
    p0, z0 = scene.project(0, X)
    p1, z1 = scene.project(1, X)
    np.testing.assert_allclose(p0, uv0, atol=1e-8)
    np.testing.assert_allclose(p1, uv1, atol=1e-8)
    assert np.all((uv1 >= 0) & (uv1 < [W, H]))
    np.testing.assert_allclose(scene.depth_at(1, uv1), z1, rtol=1e-6)
    # reverse direction gives back the same points
    back0, back1 = scene.correspondences(1, 0, uv_i=uv1)
    np.testing.assert_allclose(back1, uv0, atol=1e-6)
    # given sub-pixel points are kept as they are
    sub = uv0[:50] + 0.37
    q0, _ = scene.correspondences(0, 1, uv_i=sub)
    assert len(q0) > 40 and np.isin(q0[:, 0], sub[:, 0]).all()


def _occlusion_scene(with_occluder: bool) -> S.SyntheticScene:
    """A back plane (Z = 0) and a 0.6 m square 1 m in front of it; two cameras 1.5 m apart at Z = 4."""
    K = S.intrinsics(W, H, 260.0)
    views = [S.look_at([x, 0.0, 4.0], [x, 0.0, 0.0], K, W, H, name=f"{k}.png", up=(0, 1, 0))
             for k, x in enumerate((-0.75, 0.75))]
    tex = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    faces = [S.Face([-4, -4, 0], [8, 0, 0], [0, 8, 0], 0, [[256, 0, 0], [0, 256, 0]])]
    if with_occluder:
        faces.append(S.Face([-0.3, -0.3, 1.0], [0.6, 0, 0], [0, 0.6, 0], 0, [[64, 0, 0], [0, 64, 0]]))
    return S.SyntheticScene(views=views, faces=faces, textures=[tex])


def test_correspondences_exclude_occluded_points():
    open_sc, occ_sc = _occlusion_scene(False), _occlusion_scene(True)
    uv0 = open_sc.views[0].pixel_centers(4)
    a0, a1, Xa = open_sc.correspondences(0, 1, uv_i=uv0, return_points=True)
    b0, b1, Xb = occ_sc.correspondences(0, 1, uv_i=uv0, return_points=True)
    assert len(b0) < len(a0) - 100
    # which back-plane points does the square hide from camera 1? (segment X -> C1 crosses Z = 1 inside it)
    C1 = occ_sc.views[1].center
    back = np.abs(Xa[:, 2]) < 1e-9
    s = (1.0 - Xa[:, 2]) / (C1[2] - Xa[:, 2])
    hit = Xa + s[:, None] * (C1 - Xa)
    hidden = back & (np.abs(hit[:, 0]) <= 0.3) & (np.abs(hit[:, 1]) <= 0.3)
    # ...and which are hidden from camera 0 (they are not lifted to the back plane in the occluded scene)
    C0 = occ_sc.views[0].center
    s0 = (1.0 - Xa[:, 2]) / (C0[2] - Xa[:, 2])
    hit0 = Xa + s0[:, None] * (C0 - Xa)
    hidden0 = (np.abs(hit0[:, 0]) <= 0.3) & (np.abs(hit0[:, 1]) <= 0.3)
    ambiguous = (np.abs(np.abs(hit[:, :2]) - 0.3) < 1e-6).any(axis=1)  # grazing the occluder's edge
    assert hidden.sum() > 100
    kept = {tuple(p) for p in np.round(b0, 6)}
    for p, h, h0, amb in zip(np.round(a0, 6), hidden, hidden0, ambiguous):
        if h0 or amb:
            continue
        assert (tuple(p) in kept) == (not h)
    # occluder points themselves (Z = 1) are matched where both cameras see them
    on_square = np.abs(Xb[:, 2] - 1.0) < 1e-9
    assert on_square.sum() > 50
    np.testing.assert_allclose(occ_sc.project(1, Xb)[0], b1, atol=1e-8)


def test_faces_crossing_the_camera_plane():
    """A ground plane extending behind the camera: depth and colour are right everywhere (near clipping)."""
    K = S.intrinsics(W, H, 200.0)
    view = S.look_at([0.0, 0.0, 1.5], [0.0, 6.0, 0.5], K, W, H)
    tex = np.full((64, 64, 3), (10, 200, 30), np.uint8)
    ground = S.Face([-30, -30, 0], [60, 0, 0], [0, 60, 0], 0, [[64, 0, 0], [0, 64, 0]])
    sc = S.SyntheticScene(views=[view], faces=[ground], textures=[tex], background=(0, 0, 255))
    rgb, depth = sc.render(0)
    # independent ray/plane intersection at each pixel centre
    uv = view.pixel_centers(1)
    rays = np.linalg.solve(K, np.c_[uv, np.ones(len(uv))].T).T @ view.R  # world directions, camera z = 1
    lam = -view.center[2] / rays[:, 2]
    hit = view.center + lam[:, None] * rays
    inside = (lam > 0) & (np.abs(hit[:, 0]) <= 30) & (np.abs(hit[:, 1]) <= 30)
    expected = np.where(inside, lam, 0.0).reshape(H, W)
    np.testing.assert_allclose(depth, expected, rtol=1e-6)
    assert 0.3 < (depth > 0).mean() < 0.95
    inner = (depth > 0)
    inner[1:-1] &= inner[:-2] & inner[2:]  # away from the horizon row
    assert np.abs(rgb[inner].astype(int) - [10, 200, 30]).max() <= 1
    assert np.abs(rgb[depth == 0].astype(int) - [0, 0, 255]).max() <= 1


def test_images_are_textured_and_views_overlap(scene):
    rgb0, _ = scene.render(0)
    assert rgb0.dtype == np.uint8 and rgb0.shape == (H, W, 3)
    gray = rgb0.astype(np.float64).mean(axis=2)
    gx, gy = np.abs(np.diff(gray, axis=1)), np.abs(np.diff(gray, axis=0))
    assert np.mean(gx[:-1] + gy[:, :-1] > 8) > 0.25  # texture nearly everywhere
    n = len(scene.views[0].pixel_centers(8))
    for j in (1, 3):
        assert len(scene.correspondences(0, j, step=8)[0]) > 0.3 * n


def test_gt_model_roundtrip(scene, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    files = scene.write(tmp_path / "out", num_points=400)
    assert [p.name for p in files.image_paths] == files.image_names == [v.name for v in scene.views]
    assert all(p.is_file() for p in files.image_paths)
    depth = np.load(files.depth / "view_001.npy")
    np.testing.assert_array_equal(depth, scene.depth_map(1))
    rec = pycolmap.Reconstruction(str(files.gt_model))
    assert rec.num_images() == len(scene.views) and rec.num_reg_images() == len(scene.views)
    assert rec.num_cameras() == 1  # identical intrinsics are shared
    assert 300 <= rec.num_points3D() <= 400
    for image in rec.images.values():
        view = scene.views[image.image_id - 1]
        assert image.name == view.name
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), view.R, atol=1e-9)
        np.testing.assert_allclose(pose.translation, view.t, atol=1e-9)
        cam = rec.cameras[image.camera_id]
        assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (W, H)
        np.testing.assert_allclose(cam.calibration_matrix(), view.K, atol=1e-12)
    errors, lengths = [], []
    for pid, point in rec.points3D.items():
        lengths.append(point.track.length())
        for el in point.track.elements:
            image = rec.images[el.image_id]
            p2d = image.points2D[el.point2D_idx]
            assert p2d.point3D_id == pid
            errors.append(np.linalg.norm(image.project_point(point.xyz) - p2d.xy))
    assert max(errors) < 1e-6 and min(lengths) >= 2 and np.mean(lengths) > 2.5
    assert rec.compute_mean_reprojection_error() < 1e-6


def test_png_and_no_depth(tmp_path):
    sc = S.make_scene(num_views=2, image_size=(96, 64), seed=3)
    files = sc.write(tmp_path, image_format="png", write_depth=False, num_points=50)
    assert files.depth is None and not (tmp_path / "depth").exists()
    assert files.image_names == ["view_000.png", "view_001.png"]
    import cv2

    back = cv2.cvtColor(cv2.imread(str(files.image_paths[1])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, sc.render(1)[0])  # lossless
    v = sc.views[0]
    query = sc.with_views([S.View("query/q_000.jpg", v.K, v.R, v.t, v.width, v.height)])
    np.testing.assert_array_equal(query.render(0)[0], sc.render(0)[0])
    qfiles = query.write(tmp_path / "q", image_format="png", write_model=False)
    assert qfiles.gt_model is None and not (tmp_path / "q" / "gt_model").exists()
    assert qfiles.image_paths == [tmp_path / "q" / "images" / "query" / "q_000.png"]
    assert (tmp_path / "q" / "depth" / "query" / "q_000.npy").is_file()


def test_determinism():
    a = S.make_scene(num_views=2, image_size=(160, 120), seed=7)
    b = S.make_scene(num_views=2, image_size=(160, 120), seed=7)
    c = S.make_scene(num_views=2, image_size=(160, 120), seed=8)
    for i in range(2):
        np.testing.assert_array_equal(a.render(i)[0], b.render(i)[0])
        np.testing.assert_array_equal(a.views[i].R, b.views[i].R)
    assert np.abs(a.render(0)[0].astype(int) - c.render(0)[0].astype(int)).mean() > 10
    assert not np.allclose(a.views[1].R, c.views[1].R)
    photo = [S.SyntheticScene(views=a.views, faces=a.faces, textures=a.textures, photometric=1.0, seed=7)
             for _ in range(2)]
    diff = np.abs(photo[0].render(1)[0].astype(int) - a.render(1)[0].astype(int))
    assert 0 < diff.mean() < 40
    np.testing.assert_array_equal(photo[0].render(1)[0], photo[1].render(1)[0])


def test_layouts(scene):
    kw = dict(image_size=(160, 120), rotation_jitter_deg=0.0, height_jitter=0.0, distance=6.0, seed=2)
    tgt = np.array([0.0, 0.5, 0.6])
    orbit = S.camera_trajectory(5, layout="orbit", arc_deg=60.0, **kw)
    radii = [np.linalg.norm((v.center - tgt)[:2]) for v in orbit]
    np.testing.assert_allclose(radii, 6.0)
    d0, d1 = (orbit[k].center - tgt for k in (0, -1))
    assert np.degrees(np.arccos(d0[:2] @ d1[:2] / 36.0)) == pytest.approx(60.0)
    for v in orbit:  # no jitter: the target projects to the principal point
        np.testing.assert_allclose(v.project(tgt[None])[0][0], [80, 60], atol=1e-9)
    line = S.camera_trajectory(3, layout="line", baseline=2.0, **kw)
    cs = np.stack([v.center for v in line])
    np.testing.assert_allclose(cs[:, 0], [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(line[0].R, line[2].R)
    fwd = S.camera_trajectory(3, layout="forward", baseline=2.0, **kw)
    cs = np.stack([v.center for v in fwd])
    np.testing.assert_allclose(np.diff(cs[:, 1]), [1.0, 1.0])
    assert [v.name for v in fwd] == ["view_000.jpg", "view_001.jpg", "view_002.jpg"]
    jittered = S.camera_trajectory(3, image_size=(160, 120), rotation_jitter_deg=3.0, seed=2)
    offsets = [np.linalg.norm(v.project(tgt[None])[0][0] - [80, 60]) for v in jittered]
    assert 0 < max(offsets) < 160 * 0.9 * np.tan(np.radians(3 * np.sqrt(3)))
    size = scene.scene_size()
    centres = np.stack([v.center for v in scene.views])
    assert size >= np.linalg.norm(centres.max(0) - centres.min(0)) and 5.0 < size < 30.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_views=1), "num_views"),
    (dict(num_views=0), "num_views"),
    (dict(num_views=2.5), "num_views"),
    (dict(image_size=(0, 480)), "image_size"),
    (dict(image_size=(640, -1)), "image_size"),
    (dict(focal=0.0), "focal"),
    (dict(layout="spiral"), "layout"),
    (dict(distance=0.0), "distance"),
    (dict(num_boxes=-1), "num_boxes"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        S.make_scene(**kwargs)


def test_bad_scene_arguments(scene, tmp_path):
    with pytest.raises(ValueError, match="texture index"):
        S.SyntheticScene(views=[], faces=[S.Face([0, 0, 0], [1, 0, 0], [0, 1, 0], 3, np.eye(2, 3))],
                         textures=[np.zeros((8, 8, 3), np.uint8)])
    with pytest.raises(ValueError, match="span a plane"):
        S.Face([0, 0, 0], [1, 0, 0], [2, 0, 0], 0, np.eye(2, 3))
    with pytest.raises(ValueError, match="image_format"):
        scene.write(tmp_path, image_format="bmp")
    with pytest.raises(IndexError):
        scene.render(10)
