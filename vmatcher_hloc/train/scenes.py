"""Depth-supervised training scenes in the MegaDepth layout, from posed RGB-D sequences and synthetic scenes.

Every source becomes what :class:`~.datasets.MegaDepthDataset` reads, so one training path serves them all::

    ROOT/<scene>/images/<name>.jpg     grayscale or colour JPEG
    ROOT/<scene>/depths/<name>.h5      dataset ``depth`` (float32 metres, 0 = unknown), image resolution
    ROOT/index/<scene>.npz             image_paths, depth_paths (relative to ROOT), intrinsics (3x3, pixel
                                       centres at integers: the reference's convention), poses (world-to-camera
                                       4x4), pair_infos [((i, j), overlap, None), ...]

``overlap`` is the smaller of the two directions' share of depth-valid pixels that land inside the other image
with a consistent depth (occlusion-aware covisibility), measured on a sub-sampled grid.

Sources:
- :func:`depth_posed_frames`: a folder with ``meta.npz`` (``names``, ``K``, ``T_c2w``, ``depth_scale``) and
  colour/depth PNG or JPEG files, the layout of common RGB-D captures (sparse LiDAR depth is splatted).
- :func:`synthetic_frames`: views of :func:`vmatcher_hloc.synthetic.make_scene` with their exact depth.
- :func:`sfm_frames`: an undistorted (pinhole) COLMAP model of a photo collection, e.g. pycolmap's SIFT SfM:
  pseudo ground truth whose depth is known only near the model's 3-D points (splatted, and interpolated
  over small planar triangles between them).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImageError

logger = logging.getLogger(__name__)


@dataclass
class Frame:
    """One posed image with depth: ``K`` with pixel centres at integer coordinates, ``T_w2c`` world-to-camera."""

    name: str
    image: np.ndarray  # (H, W) or (H, W, 3) uint8, RGB
    depth: np.ndarray  # (H, W) float32 metres, 0 = unknown
    K: np.ndarray  # (3, 3)
    T_w2c: np.ndarray  # (4, 4)


def resize_frame(frame: Frame, max_side: int) -> Frame:
    """Downscale image, depth (nearest: no mixed depths across edges) and K so the long side is ``max_side``."""
    h, w = frame.depth.shape
    s = max_side / max(h, w)
    if s >= 1:
        return frame
    size = (int(round(w * s)), int(round(h * s)))
    sx, sy = size[0] / w, size[1] / h
    K = frame.K.copy()
    # pixel centres at integers: x' = (x + 0.5) * s - 0.5
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    image = cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA)
    depth = cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST)
    return Frame(frame.name, image, depth, K, frame.T_w2c)


def splat_sparse(depth: np.ndarray, radius: int) -> np.ndarray:
    """Spread each valid pixel of a sparse depth map over a disc of ``radius`` pixels (the nearest depth wins
    where discs overlap), so that points sampled near a LiDAR or SfM measurement get a depth."""
    if radius <= 0:
        return depth
    inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), 0).astype(np.float32)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    grown = cv2.dilate(inv, kernel)  # max inverse depth = nearest surface
    return np.where(grown > 0, 1.0 / np.maximum(grown, 1e-12), 0).astype(np.float32)


def interpolate_sparse(uv: np.ndarray, z: np.ndarray, shape: tuple[int, int], max_edge: float,
                       max_depth_ratio: float = 1.1) -> np.ndarray:
    """Depth map (H, W) from depths ``z`` at pixels ``uv`` (n, 2): inverse depth interpolated linearly over the
    Delaunay triangles of the points whose edges are all at most ``max_edge`` pixels and whose corner depths
    differ by at most ``max_depth_ratio``, 0 elsewhere.

    Inverse depth is affine in the pixel coordinates on a plane, so a triangle lying on one planar facet is
    filled exactly; the two limits keep triangles from spanning depth discontinuities.
    """
    from scipy.spatial import Delaunay, QhullError

    h, w = shape
    depth = np.zeros((h, w), np.float32)
    if len(z) < 3:
        return depth
    try:
        tri = Delaunay(uv)
    except QhullError:  # all points on a line
        return depth
    corners = uv[tri.simplices]  # (t, 3, 2)
    edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1).max(1)
    zt = z[tri.simplices]
    keep = (edges <= max_edge) & (zt.max(1) <= max_depth_ratio * zt.min(1))
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    simplex = tri.find_simplex(pix)
    inside = simplex >= 0
    inside[inside] = keep[simplex[inside]]
    s = simplex[inside]
    T = tri.transform[s]  # (m, 3, 2): barycentric coordinates of p are T[:2] @ (p - T[2])
    b = np.einsum("mij,mj->mi", T[:, :2], pix[inside] - T[:, 2])
    bary = np.concatenate([b, 1 - b.sum(1, keepdims=True)], 1)
    inv = (bary * (1.0 / z[tri.simplices[s]])).sum(1)
    depth.ravel()[np.flatnonzero(inside)] = (1.0 / inv).astype(np.float32)
    return depth


def _read(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ImageError(f"cannot read {path}")
    return image


def depth_posed_frames(folder: str | Path, max_side: int = 640, splat_radius: int = 0,
                       register_7scenes: bool = False) -> Iterator[Frame]:
    """Frames of an RGB-D sequence folder with ``meta.npz``.

    Colour and depth files are found as ``<image_dir>/<name>.png|jpg`` + ``<depth_dir>/<name>.png`` or
    ``frames/<name><image_ext>`` + ``frames/<name><depth_ext>``. ``splat_radius`` > 0 spreads sparse depth
    (LiDAR) over discs of that radius in output pixels (after the resize to ``max_side``). ``register_7scenes`` re-projects 7-Scenes depth from its depth camera into the colour camera
    (f 585 -> 525; the poses stay those of the depth camera, an approximation of about 2-3 px).
    """
    folder = Path(folder)
    try:
        meta = dict(np.load(folder / "meta.npz"))
    except OSError as err:
        raise ImageError(f"cannot read {folder / 'meta.npz'}: {err}") from None
    scale = float(meta["depth_scale"])
    for i, name in enumerate(str(n) for n in meta["names"]):
        if "image_ext" in meta:
            image_path = folder / "frames" / f"{name}{meta['image_ext']}"
            depth_path = folder / "frames" / f"{name}{meta['depth_ext']}"
        else:
            base = folder / str(meta["image_dir"]) / name
            image_path = next((p for p in (base.with_suffix(".png"), base.with_suffix(".jpg"),
                                           Path(str(base) + ".jpg"), Path(str(base) + ".png")) if p.exists()),
                              base.with_suffix(".png"))
            depth_path = Path(str(folder / str(meta["depth_dir"]) / name) + ".png")
        image = cv2.cvtColor(_read(image_path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        depth = _read(depth_path, cv2.IMREAD_UNCHANGED).astype(np.float32) / scale
        K = np.asarray(meta["K"][i], np.float64)
        if register_7scenes:
            K_rgb = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
            depth = _reproject_depth(depth, K, K_rgb)
            K = K_rgb
        if depth.shape != image.shape[:2]:
            raise ImageError(f"{depth_path}: depth {depth.shape} does not match image {image.shape[:2]}")
        if splat_radius > 0:  # at full resolution, so that the resize keeps the discs
            depth = splat_sparse(depth, int(np.ceil(splat_radius * max(depth.shape) / min(max_side, max(depth.shape)))))
        T_w2c = np.linalg.inv(np.asarray(meta["T_c2w"][i], np.float64))
        yield resize_frame(Frame(name.replace("/", "_"), image, depth, K, T_w2c), max_side)


def _reproject_depth(depth: np.ndarray, K_from: np.ndarray, K_to: np.ndarray) -> np.ndarray:
    """Depth seen by a camera with intrinsics K_from -> the same centre with K_to (z-buffered)."""
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    X = np.stack([(u - K_from[0, 2]) / K_from[0, 0] * z, (v - K_from[1, 2]) / K_from[1, 1] * z, z], 1)
    p = X @ K_to.T
    x = np.round(p[:, 0] / p[:, 2]).astype(int)
    y = np.round(p[:, 1] / p[:, 2]).astype(int)
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.full((h, w), np.inf, np.float32)
    np.minimum.at(out, (y[ok], x[ok]), z[ok].astype(np.float32))
    out[np.isinf(out)] = 0
    return out


def synthetic_frames(scene) -> Iterator[Frame]:
    """Frames of a :class:`vmatcher_hloc.synthetic.SyntheticScene` (its K is in COLMAP pixels: shifted by 0.5)."""
    for i, view in enumerate(scene.views):
        rgb, depth = scene.render(i)
        K = np.asarray(view.K, np.float64).copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = view.R, view.t
        yield Frame(Path(view.name).stem.replace("/", "_"), rgb, depth.astype(np.float32), K, T)


def sfm_frames(model_dir: str | Path, image_dir: str | Path, max_side: int = 640, splat_radius: int = 3,
               max_edge: float = 0.0, max_error: float = 1.0, min_track_length: int = 2,
               extra_models: Sequence[str | Path] = ()) -> Iterator[Frame]:
    """Frames of an undistorted COLMAP model (pinhole cameras, as ``pycolmap.undistort_images`` writes).

    Each image's depth is its camera's depth of the 3-D points it observes, placed at their projections in
    the image resized to ``max_side``: splatted over ``splat_radius`` pixels, and, with ``max_edge`` > 0,
    also interpolated over the small triangles between them (:func:`interpolate_sparse`). Points with a mean
    reprojection error above ``max_error`` px or fewer than ``min_track_length`` observations are left out.
    Elsewhere the depth is unknown (0), so supervision lands only near points seen in both images.
    ``extra_models`` add their 3-D points (same filters) to the images of the same name: models triangulated
    at this model's poses, e.g. from another matcher's matches (``tools/make_training_scenes.py --densify``).
    """
    import pycolmap

    model = pycolmap.Reconstruction(str(model_dir))
    extras = [pycolmap.Reconstruction(str(m)) for m in extra_models]
    for extra, path in zip(extras, extra_models):
        _check_same_poses(model, extra, path)
    image_dir = Path(image_dir)
    for image_id in sorted(model.images):
        im = model.images[image_id]
        cam = model.cameras[im.camera_id]
        if cam.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise ImageError(f"{model_dir}: image {im.name} has a {cam.model_name} camera; "
                             "undistort the model first (pycolmap.undistort_images)")
        image = cv2.cvtColor(_read(image_dir / im.name, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        h, w = image.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise ImageError(f"{image_dir / im.name}: {w}x{h} does not match its camera ({cam.width}x{cam.height})")
        s = min(1.0, max_side / max(h, w))
        size = (int(round(w * s)), int(round(h * s)))
        if s < 1:
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        sx, sy = size[0] / w, size[1] / h
        K = np.asarray(cam.calibration_matrix(), np.float64).copy()
        # COLMAP puts pixel centres at +0.5; Frame's K has them at integers, in the resized image
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = K[0, 2] * sx - 0.5
        K[1, 2] = K[1, 2] * sy - 0.5
        T = np.eye(4)
        T[:3] = im.cam_from_world().matrix()
        xyz = np.concatenate([_observed_points(m, m.find_image_with_name(im.name), max_error, min_track_length)
                              for m in [model, *extras]])
        cam_pts = xyz @ T[:3, :3].T + T[:3, 3]
        z = cam_pts[:, 2]
        uv = cam_pts @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = uv[:, :2] / uv[:, 2:]
        u, v = np.round(np.nan_to_num(xy, nan=-1)).astype(int).T
        ok = (z > 0) & (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])
        depth = np.full((size[1], size[0]), np.inf, np.float32)
        np.minimum.at(depth, (v[ok], u[ok]), z[ok].astype(np.float32))
        depth[np.isinf(depth)] = 0
        depth = splat_sparse(depth, splat_radius)
        if max_edge > 0:
            filled = interpolate_sparse(xy[ok], z[ok], depth.shape, max_edge)
            depth = np.where(filled > 0, filled, depth)
        yield Frame(Path(im.name).stem.replace("/", "_"), image, depth, K, T)


def _observed_points(model, image, max_error: float, min_track_length: int) -> np.ndarray:
    """(N, 3) the 3-D points ``image`` observes in ``model`` that pass the error and track filters."""
    if image is None:
        return np.zeros((0, 3))
    points = [model.points3D[p.point3D_id] for p in image.points2D if p.has_point3D()]
    return np.array([p.xyz for p in points if p.error <= max_error and p.track.length() >= min_track_length]
                    ).reshape(-1, 3)


def _check_same_poses(model, extra, path: str | Path, tol: float = 1e-6) -> None:
    """Raise unless every image of ``extra`` is in ``model`` with the same pose (extra points need them)."""
    for image in extra.images.values():
        ref = model.find_image_with_name(image.name)
        if ref is None:
            raise ImageError(f"{path}: image {image.name} is not in the reference model")
        if not np.allclose(ref.cam_from_world().matrix(), image.cam_from_world().matrix(), atol=tol):
            raise ImageError(f"{path}: image {image.name} has another pose than in the reference model")


def covisibility(a: Frame, b: Frame, step: int = 8, rel_tol: float = 0.1, sparse: bool = False) -> float:
    """Share of a's depth-valid grid pixels that land inside b with a consistent depth (or unknown depth in b).

    ``sparse`` (depth known only at scattered points): unknown depth in b does not count as seen, and every
    valid pixel of a is tested rather than a grid, so the share is that of a's points that b sees too.
    """
    h, w = a.depth.shape
    ys, xs = np.mgrid[0:h, 0:w] if sparse else np.mgrid[step // 2:h:step, step // 2:w:step]
    d = a.depth[ys, xs].ravel()
    valid = d > 0
    if not valid.any():
        return 0.0
    pix = np.stack([xs.ravel()[valid], ys.ravel()[valid], np.ones(valid.sum())], 0)
    cam = np.linalg.inv(a.K) @ pix * d[valid]
    T = b.T_w2c @ np.linalg.inv(a.T_w2c)
    cam_b = T[:3, :3] @ cam + T[:3, 3:]
    z = cam_b[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (b.K @ cam_b)[:2] / z
    hb, wb = b.depth.shape
    inside = (z > 0) & (uv[0] >= 0) & (uv[0] <= wb - 1) & (uv[1] >= 0) & (uv[1] <= hb - 1)
    seen = np.zeros(len(z), bool)
    idx = np.flatnonzero(inside)
    db = b.depth[np.round(uv[1, idx]).astype(int), np.round(uv[0, idx]).astype(int)]
    consistent = np.abs(db - z[idx]) < rel_tol * db
    seen[idx] = consistent & (db > 0) if sparse else consistent | (db == 0)
    return float(seen.sum() / valid.sum())


def write_scene(frames: Iterable[Frame], root: str | Path, scene_id: str, min_overlap: float = 0.1,
                max_overlap: float = 0.95, max_pairs: int | None = None, seed: int = 0,
                sparse: bool = False) -> Path:
    """Write ``frames`` as one MegaDepth-layout scene under ``root``; returns the scene-info ``.npz`` path.

    Pairs are all (i < j) with ``min_overlap <= overlap <= max_overlap``; with ``max_pairs``, a seeded random
    subset. ``sparse``: the depth is known only at scattered points (see :func:`covisibility`).
    """
    import h5py

    root = Path(root)
    (root / scene_id / "images").mkdir(parents=True, exist_ok=True)
    (root / scene_id / "depths").mkdir(parents=True, exist_ok=True)
    (root / "index").mkdir(parents=True, exist_ok=True)
    frames = list(frames)
    if len(frames) < 2:
        raise ImageError(f"scene {scene_id}: needs at least 2 frames, got {len(frames)}")
    image_paths, depth_paths = [], []
    for f in frames:
        image_rel = f"{scene_id}/images/{f.name}.jpg"
        depth_rel = f"{scene_id}/depths/{f.name}.h5"
        image = f.image if f.image.ndim == 2 else cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(root / image_rel), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        with h5py.File(root / depth_rel, "w") as h:
            h.create_dataset("depth", data=f.depth.astype(np.float32), compression="gzip", compression_opts=4)
        image_paths.append(image_rel)
        depth_paths.append(depth_rel)
    pairs = []
    for i in range(len(frames)):
        for j in range(i + 1, len(frames)):
            overlap = min(covisibility(frames[i], frames[j], sparse=sparse),
                          covisibility(frames[j], frames[i], sparse=sparse))
            if min_overlap <= overlap <= max_overlap:
                pairs.append(((i, j), overlap, None))
    if max_pairs is not None and len(pairs) > max_pairs:
        keep = np.random.default_rng(seed).choice(len(pairs), max_pairs, replace=False)
        pairs = [pairs[k] for k in sorted(keep)]
    info = {"image_paths": np.array(image_paths, dtype=object), "depth_paths": np.array(depth_paths, dtype=object),
            "intrinsics": np.stack([f.K for f in frames]), "poses": np.stack([f.T_w2c for f in frames]),
            "pair_infos": np.array(pairs, dtype=object)}
    path = root / "index" / f"{scene_id}.npz"
    np.savez(path, **info)
    logger.info("scene %s: %d images, %d pairs (overlap %.2f-%.2f)", scene_id, len(frames), len(pairs),
                min_overlap, max_overlap)
    return path


def overlap_histogram(npz: str | Path, bins: Sequence[float] = (0.1, 0.3, 0.5, 0.7, 0.95)) -> dict[str, int]:
    """Pairs per overlap bin of a scene-info file (to check a scene has wide-baseline pairs)."""
    pairs = np.load(npz, allow_pickle=True)["pair_infos"]
    ov = np.array([p[1] for p in pairs])
    counts, _ = np.histogram(ov, bins=list(bins))
    return {f"{lo:.1f}-{hi:.2f}": int(c) for lo, hi, c in zip(bins[:-1], bins[1:], counts)}
