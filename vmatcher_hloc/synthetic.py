"""Synthetic multi-view scenes with exact ground truth: textured planes and boxes rendered from pinhole cameras.

A scene is a set of planar, textured, single-sided rectangular faces (a ground plane split into cells, two
walls, a few boxes standing on the ground) and a list of pinhole cameras. Textures come from
scikit-image's bundled photos. Everything is deterministic for a given seed.

>>> scene = make_scene(num_views=8, image_size=(640, 480), layout="orbit", arc_deg=40.0, seed=0)
>>> rgb, depth = scene.render(0)                     # uint8 (H, W, 3), float32 (H, W) z-depth, 0 = no surface
>>> uv0, uv1 = scene.correspondences(0, 1, step=8)   # GT matches, COLMAP pixel convention
>>> files = scene.write("out")                       # out/images, out/depth, out/gt_model (COLMAP binary)

Conventions
-----------
* World frame: metres, Z up, ground plane at Z = 0. ``make_scene`` puts the content around ``target``
  (default (0, 0.5, 0.6)), walls behind it (+Y) and on its left (-X); cameras look towards +Y.
* Poses are COLMAP's ``cam_from_world``: ``x_cam = R @ X + t``; camera axes x right, y down, z forward;
  camera centre ``-R.T @ t`` (``View.center``).
* Pixels are in COLMAP's convention: the origin is the top-left *corner* of the top-left pixel, so the
  centre of pixel (row i, col j) is ``uv = (j + 0.5, i + 0.5)``. ``K`` maps camera rays to that convention
  (principal point (W/2, H/2)). hloc keypoints use the pixel-centre origin: ``uv_colmap = kp_hloc + 0.5``.
* Depth is z-depth along the optical axis (not ray length), float32, evaluated analytically at pixel
  centres, and 0 where no surface is hit (background "sky", a constant colour, is at infinity).
* Faces are visible only from the side their normal ``u_axis x v_axis`` points to (back faces are culled);
  points closer than ``SyntheticScene.near`` (0.05 m) to the image plane are clipped.
* Visibility (``visible``, ``correspondences``, the GT model) is decided by exact ray casting: a point is
  visible in a view when it projects inside the image, is in front of the camera, and the first surface
  along its ray is at its depth (relative tolerance ``rel_tol``).

API
---
* ``make_scene(...) -> SyntheticScene``: the default world (``build_world``) + cameras (``camera_trajectory``).
* ``SyntheticScene.render(i)`` -> (RGB uint8, depth float32); ``depth_map(i)`` depth only. Both cached.
* ``project(i, X)`` -> (uv, z); ``backproject(i, uv, z)`` -> X; ``depth_at(i, uv)`` exact ray-cast depth at
  arbitrary (sub-pixel) points; ``lift(i, uv)`` -> (X, valid); ``visible(j, X)`` -> (mask, uv).
* ``correspondences(i, j, uv_i=None, step=8)`` -> (uv_i, uv_j) ground-truth matches.
* ``sample_points`` / ``to_reconstruction`` / ``write``: surface points with tracks, a pycolmap
  Reconstruction, files on disk (``SceneFiles``). ``scene_size()`` for relative thresholds.
* ``with_views(views)``: the same world from other cameras (build them with ``look_at`` / ``intrinsics``).
* Custom worlds: ``SyntheticScene(views, faces=[Face(...)], textures=[...])``.

Views are treated as immutable once rendered (results are cached per view index).

Rendering: each face's texture is sampled through the exact pixel -> texture homography (trilinear mipmap,
wrap-around so textures tile), faces are composited with a z-buffer, at ``supersample`` x the resolution
and box-filtered down (pixel centres stay aligned). Depth maps come from the same analytic plane equations,
so ``render``, ``depth_at``, ``project`` and ``backproject`` agree to floating-point precision (a textured
point lands at its projection to ~0.01 px).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

if TYPE_CHECKING:
    import pycolmap

__all__ = [
    "View", "Face", "SyntheticScene", "SceneFiles", "make_scene", "camera_trajectory", "look_at",
    "intrinsics", "build_world", "LAYOUTS",
]

LAYOUTS = ("orbit", "line", "forward")
_EDGE_TOL = 1e-6  # px: pixel centres this close outside a face edge still belong to it (no cracks)


# ----------------------------------------------------------------------------------------------- cameras

@dataclass(eq=False)
class View:
    """One pinhole camera (COLMAP conventions: cam_from_world pose, pixel origin at the top-left corner)."""

    name: str  # image file name, e.g. "view_000.jpg"
    K: np.ndarray  # (3, 3) float64 intrinsics
    R: np.ndarray  # (3, 3) float64 cam_from_world rotation
    t: np.ndarray  # (3,) float64 cam_from_world translation
    width: int
    height: int

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"view {self.name!r}: image size must be positive, got {self.width}x{self.height}")

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R.T @ t``."""
        return -self.R.T @ self.t

    @property
    def cam_from_world(self) -> np.ndarray:
        """(3, 4) matrix ``[R | t]``."""
        return np.concatenate([self.R, self.t[:, None]], axis=1)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (uv (N, 2) COLMAP pixels, z-depth (N,)); uv is NaN where depth <= 0."""
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        cam = pts @ self.R.T + self.t
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ self.K.T)[:, :2] / z[:, None]
        uv[z <= 0] = np.nan
        return uv, z

    def backproject(self, uv: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
        """COLMAP pixels (N, 2) and z-depths (N,) -> world points (N, 3)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        depth = np.broadcast_to(np.asarray(depth, dtype=np.float64), (len(uv),))
        rays = np.linalg.solve(self.K, np.concatenate([uv, np.ones((len(uv), 1))], axis=1).T).T
        return (rays * depth[:, None] - self.t) @ self.R

    def pixel_centers(self, step: int = 1) -> np.ndarray:
        """(N, 2) COLMAP coordinates of every ``step``-th pixel centre, row-major, starting at step // 2."""
        xs = np.arange(step // 2, self.width, step) + 0.5
        ys = np.arange(step // 2, self.height, step) + 0.5
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)


def intrinsics(width: int, height: int, focal: float | None = None) -> np.ndarray:
    """(3, 3) pinhole K with square pixels, principal point at the image centre; focal defaults to 0.9 * width."""
    f = 0.9 * width if focal is None else float(focal)
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"focal length must be a positive number of pixels, got {focal}")
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _rotation_from_vector(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def look_at(center: Sequence[float], target: Sequence[float], K: np.ndarray, width: int, height: int,
            name: str = "view.jpg", up: Sequence[float] = (0.0, 0.0, 1.0)) -> View:
    """A view at ``center`` looking at ``target`` with no roll (image "up" along world ``up``)."""
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    if np.linalg.norm(z) < 1e-12:
        raise ValueError("look_at: center and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return View(name=name, K=K, R=R, t=-R @ c, width=width, height=height)


def camera_trajectory(num_views: int, image_size: tuple[int, int] = (640, 480), focal: float | None = None,
                      layout: str = "orbit", arc_deg: float = 40.0, baseline: float | None = None,
                      distance: float = 7.0, camera_height: float = 1.7,
                      target: Sequence[float] = (0.0, 0.5, 0.6), rotation_jitter_deg: float = 2.0,
                      height_jitter: float = 0.2, seed: int = 0,
                      name_format: str = "view_{:03d}.jpg") -> list[View]:
    """Cameras in front of ``target`` (on its -Y side), deterministic for a seed.

    Layouts: ``orbit``: on a horizontal arc of ``arc_deg`` degrees and radius ``distance`` around
    ``target``, each looking at it; ``line``: on a lateral (X) segment of length ``baseline`` at
    ``distance``, all with the same orientation (looking at ``target`` from the segment's middle);
    ``forward``: along the viewing axis, from ``distance`` to ``distance - baseline``, looking at ``target``.
    ``baseline`` defaults to 0.3 * distance. Camera heights (world Z) are ``camera_height`` + U(-height_jitter,
    +height_jitter); each rotation
    is then perturbed by a rotation vector with components U(-rotation_jitter_deg, +rotation_jitter_deg).
    """
    width, height_px = _check_size(image_size)
    if not isinstance(num_views, (int, np.integer)) or isinstance(num_views, bool) or num_views < 1:
        raise ValueError(f"num_views must be a positive integer, got {num_views!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    if not distance > 0:
        raise ValueError(f"distance must be > 0, got {distance}")
    if baseline is None:
        baseline = 0.3 * distance
    if baseline < 0 or arc_deg < 0 or rotation_jitter_deg < 0 or height_jitter < 0:
        raise ValueError("baseline, arc_deg, rotation_jitter_deg and height_jitter must be >= 0")
    if layout == "forward" and baseline >= distance:
        raise ValueError(f"forward layout: baseline ({baseline}) must be smaller than distance ({distance})")
    K = intrinsics(width, height_px, focal)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    tgt = np.asarray(target, dtype=np.float64)
    s = np.linspace(-0.5, 0.5, num_views) if num_views > 1 else np.zeros(1)
    views = []
    for k in range(num_views):
        h = camera_height + rng.uniform(-height_jitter, height_jitter)
        if layout == "orbit":
            a = np.deg2rad(arc_deg) * s[k]
            c = np.array([tgt[0] + distance * np.sin(a), tgt[1] - distance * np.cos(a), h])
            look = tgt
        elif layout == "line":
            c = np.array([tgt[0] + baseline * s[k], tgt[1] - distance, h])
            look = c + (tgt - np.array([tgt[0], tgt[1] - distance, camera_height]))
        else:
            c = np.array([tgt[0], tgt[1] - distance + baseline * (s[k] + 0.5), h])
            look = tgt
        v = look_at(c, look, K, width, height_px, name=name_format.format(k))
        R = _rotation_from_vector(np.deg2rad(rng.uniform(-rotation_jitter_deg, rotation_jitter_deg, 3))) @ v.R
        views.append(View(name=v.name, K=K.copy(), R=R, t=-R @ c, width=width, height=height_px))
    return views


def _check_size(image_size: tuple[int, int]) -> tuple[int, int]:
    try:
        width, height = (int(x) for x in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (width, height), got {image_size!r}") from None
    if width <= 0 or height <= 0:
        raise ValueError(f"image_size must be positive (width, height), got {image_size!r}")
    return width, height


# ----------------------------------------------------------------------------------------------- world

@dataclass(eq=False)
class Face:
    """A textured parallelogram ``origin + a * u_axis + b * v_axis``, a, b in [0, 1], visible from its normal side.

    ``tex_from_ab`` (2, 3) maps (a, b, 1) to texel coordinates of ``textures[texture]`` at full resolution
    (x right, y down, origin at the top-left texel's corner); textures wrap around (tile) outside.
    ``shade`` multiplies the texture colour (fixed, view-independent lighting).
    """

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    texture: int
    tex_from_ab: np.ndarray
    shade: float = 1.0

    def __post_init__(self) -> None:
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        self.u_axis = np.asarray(self.u_axis, dtype=np.float64).reshape(3)
        self.v_axis = np.asarray(self.v_axis, dtype=np.float64).reshape(3)
        self.tex_from_ab = np.asarray(self.tex_from_ab, dtype=np.float64).reshape(2, 3)
        if np.linalg.norm(np.cross(self.u_axis, self.v_axis)) < 1e-12:
            raise ValueError("Face: u_axis and v_axis must span a plane")

    @property
    def normal(self) -> np.ndarray:
        """Unit normal ``u_axis x v_axis`` (the visible side)."""
        n = np.cross(self.u_axis, self.v_axis)
        return n / np.linalg.norm(n)

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) corners in order origin, +u, +u+v, +v."""
        o, u, v = self.origin, self.u_axis, self.v_axis
        return np.stack([o, o + u, o + u + v, o + v])

    def point(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """World points at face parameters (a, b) -> (N, 3)."""
        a, b = np.asarray(a, dtype=np.float64).reshape(-1, 1), np.asarray(b, dtype=np.float64).reshape(-1, 1)
        return self.origin + a * self.u_axis + b * self.v_axis


_PHOTOS = {  # file in skimage.data.data_dir -> loader name in skimage.data
    "astronaut.png": "astronaut", "coffee.png": "coffee", "chelsea.png": "chelsea", "rocket.jpg": "rocket",
    "ihc.png": "immunohistochemistry", "motorcycle_left.png": "stereo_motorcycle", "brick.png": "brick",
    "grass.png": "grass", "gravel.png": "gravel", "coins.png": "coins", "camera.png": "camera",
    "moon.png": "moon", "text.png": "text", "page.png": "page", "hubble_deep_field.jpg": "hubble_deep_field",
}
_COLOUR = ["astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg", "ihc.png", "motorcycle_left.png"]
_GRAY_GROUND = ["gravel.png", "grass.png", "brick.png", "coins.png", "moon.png"]
_GRAY_OBJECT = ["brick.png", "camera.png", "text.png", "coins.png", "gravel.png", "page.png"]


@functools.lru_cache(maxsize=None)
def _photo(filename: str) -> np.ndarray:
    """A bundled scikit-image photo as uint8 RGB or gray (read-only, cached)."""
    import skimage.data

    path = os.path.join(skimage.data.data_dir, filename)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED) if os.path.isfile(path) else None
    if img is None:
        img = getattr(skimage.data, _PHOTOS[filename])()
        if isinstance(img, tuple):
            img = img[0]
    elif img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    img = np.ascontiguousarray(img[..., :3] if img.ndim == 3 else img, dtype=np.uint8)
    img.setflags(write=False)
    return img


def _texture(rng: np.random.Generator, filename: str, size: int, detail: str | None,
             palette: str = "any") -> np.ndarray:
    """A (size, size, 3) uint8 texture: a random square crop of a photo, gray ones colourised, plus fine detail."""
    src = _photo(filename)
    h, w = src.shape[:2]
    side = int(min(h, w) * rng.uniform(0.6, 1.0))
    y0, x0 = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
    crop = src[y0:y0 + side, x0:x0 + side]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if side > size else cv2.INTER_CUBIC
    img = cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=interp)
    if img.ndim == 2:
        if palette == "earth":
            dark = rng.uniform([0.05, 0.04, 0.02], [0.35, 0.30, 0.20])
            light = rng.uniform([0.55, 0.50, 0.35], [1.0, 0.95, 0.80])
        else:
            dark = rng.uniform(0.0, 0.4, 3)
            light = rng.uniform(0.5, 1.0, 3)
            light[rng.integers(3)] = 1.0
        lo, hi = np.percentile(img[::8, ::8], [2, 98])
        g = np.clip((np.arange(256) - lo) / max(hi - lo, 1.0), 0.0, 1.0)[:, None]
        lut = np.clip(255.0 * (dark + g * (light - dark)) + 0.5, 0, 255).astype(np.uint8)
        img = cv2.LUT(cv2.merge([img, img, img]), lut.reshape(256, 1, 3))
    if detail is None:
        return img
    d = _photo(detail)
    d = d if d.ndim == 2 else cv2.cvtColor(d, cv2.COLOR_RGB2GRAY)
    dy, dx = rng.integers(0, d.shape[0] - 128 + 1), rng.integers(0, d.shape[1] - 128 + 1)
    d = cv2.resize(d[dy:dy + 128, dx:dx + 128], (size, size), interpolation=cv2.INTER_CUBIC)
    mean, std = cv2.meanStdDev(d)
    gain = np.clip((d.astype(np.float32) - np.float32(mean[0, 0])) * np.float32(1.0 / max(std[0, 0], 1.0)),
                   -2.5, 2.5)
    gain *= 0.18
    gain += 1.0
    return cv2.multiply(img, cv2.merge([gain, gain, gain]), dtype=cv2.CV_8U)


def _dihedral(rng: np.random.Generator) -> np.ndarray:
    """A random 2x2 rotation by a multiple of 90 degrees, optionally mirrored."""
    k = int(rng.integers(4))
    c, s = [1, 0, -1, 0][k], [0, 1, 0, -1][k]
    m = np.array([[c, -s], [s, c]], dtype=np.float64)
    return m @ np.diag([1.0, -1.0]) if rng.random() < 0.5 else m


def _rect(rng: np.random.Generator, origin: np.ndarray, u: np.ndarray, v: np.ndarray, texture: int,
          tex_size: int, texels_per_m: float, light: np.ndarray, random_orientation: bool = True) -> Face:
    lin = np.diag([np.linalg.norm(u), np.linalg.norm(v)]) * texels_per_m
    if random_orientation:
        lin = _dihedral(rng) @ lin
    off = rng.uniform(0, tex_size, 2)
    n = np.cross(u, v)
    n /= np.linalg.norm(n)
    shade = 0.55 + 0.45 * max(0.0, float(n @ light))
    return Face(origin, u, v, texture, np.concatenate([lin, off[:, None]], axis=1), shade)


def build_world(seed: int = 0, num_boxes: int = 4, texture_size: int = 512, texels_per_m: float = 256.0,
                ) -> tuple[list[Face], list[np.ndarray], np.ndarray]:
    """The default world: ground (2 m cells), back wall (Y = 4.5), left wall (X = -6), ``num_boxes`` boxes.

    Returns (faces, textures (uint8 RGB, side ``texture_size``), bounds (2, 3): min/max corner of the boxes
    and the default target region, the "content" used by ``SyntheticScene.scene_size``).
    """
    if texture_size < 16 or texture_size & (texture_size - 1):
        raise ValueError(f"texture_size must be a power of two >= 16, got {texture_size}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0]))
    light = np.array([-0.35, -0.55, 0.76])
    light /= np.linalg.norm(light)
    ts = texture_size
    textures: list[np.ndarray] = []

    def add(filename: str, detail: str | None, palette: str = "any") -> int:
        textures.append(_texture(rng, filename, ts, detail, palette))
        return len(textures) - 1

    ground_tex = [add(f, "gravel.png", "earth") for f in _GRAY_GROUND] + [add("coffee.png", "gravel.png")]
    wall_tex = [add(f, "grass.png") for f in ("astronaut.png", "rocket.jpg", "motorcycle_left.png",
                                               "chelsea.png")] + [add("brick.png", "gravel.png")]
    box_tex = [add(f, "gravel.png") for f in ("coffee.png", "ihc.png", "chelsea.png", "astronaut.png")]
    box_tex += [add(f, "grass.png") for f in _GRAY_OBJECT[:4]]
    faces: list[Face] = []
    ex, ey, ez = np.eye(3)
    cell = 2.0
    for gx in np.arange(-12.0, 12.0, cell):  # ground, normal +Z
        for gy in np.arange(-11.5, 4.5, cell):
            faces.append(_rect(rng, np.array([gx, gy, 0.0]), ex * cell, ey * cell,
                               int(rng.choice(ground_tex)), ts, texels_per_m, light))
    wall_h = 5.0
    for wx in np.arange(-6.0, 10.0, 2.0):  # back wall at Y = 4.5, normal -Y
        for k, wz in enumerate(np.arange(0.0, wall_h, wall_h / 3)):
            faces.append(_rect(rng, np.array([wx, 4.5, wz]), ex * 2.0, ez * wall_h / 3,
                               int(wall_tex[(int(wx) // 2 + k) % len(wall_tex)]), ts, texels_per_m, light,
                               random_orientation=False))
    for wy in np.arange(-6.5, 4.5, 2.2):  # left wall at X = -6, normal +X
        for wz in (0.0, 1.75):
            faces.append(_rect(rng, np.array([-6.0, wy + 2.2, wz]), -ey * 2.2, ez * 1.75,
                               int(rng.choice(wall_tex)), ts, texels_per_m, light))
    placed: list[tuple[float, float, float]] = []
    lo, hi = np.array([-3.0, -1.5, 0.0]), np.array([3.0, 2.5, 0.0])
    tries = 0
    while len(placed) < num_boxes and tries < 1000:
        tries += 1
        sx, sy = rng.uniform(0.6, 1.6, 2)
        sz = rng.uniform(0.5, 2.0)
        cx, cy = rng.uniform([-2.8, -1.2], [2.8, 2.4])
        r = 0.5 * np.hypot(sx, sy)
        if any(np.hypot(cx - px, cy - py) < r + pr + 0.15 for px, py, pr in placed):
            continue
        placed.append((cx, cy, r))
        yaw = rng.uniform(0, np.pi / 2)
        a = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * sx
        b = np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * sy
        h = ez * sz
        o = np.array([cx, cy, 0.0]) - 0.5 * a - 0.5 * b
        for origin, u, v in ((o, a, h), (o + a, b, h), (o + a + b, -a, h), (o + b, -b, h), (o + h, a, b)):
            faces.append(_rect(rng, origin, u, v, int(rng.choice(box_tex)), ts, texels_per_m, light))
        lo = np.minimum(lo, o + np.minimum(a, 0) + np.minimum(b, 0))
        hi = np.maximum(hi, o + np.maximum(a, 0) + np.maximum(b, 0) + h)
    return faces, textures, np.stack([lo, hi])


# ----------------------------------------------------------------------------------------------- scene

@dataclass
class SceneFiles:
    """Paths written by ``SyntheticScene.write``."""

    root: Path
    images: Path  # folder of images
    gt_model: Path | None  # COLMAP binary model (cameras, images, points3D, rigs, frames .bin), or None
    depth: Path | None  # folder of <stem>.npy float32 depth maps, or None
    image_names: list[str]  # names in the images folder and the model, in view order
    image_paths: list[Path]


@dataclass(eq=False)
class SyntheticScene:
    """Faces + textures + views; renders images/depth and answers ground-truth geometry queries."""

    views: list[View]
    faces: list[Face]
    textures: list[np.ndarray]  # uint8 RGB (H, W, 3); sides divisible by a power of two give more mip levels
    bounds: np.ndarray | None = None  # (2, 3) min/max corner of the main content, None: all faces
    background: tuple[int, int, int] = (190, 205, 225)  # RGB where no face is hit (depth 0)
    supersample: int = 2  # render at this multiple of the resolution and box-filter down
    photometric: float = 0.0  # per-view gain/gamma/noise strength, 0 = identical photometry in all views
    seed: int = 0  # seeds the photometric variation
    near: float = 0.05  # near clipping distance (z-depth, metres)
    _pyramids: dict[int, tuple[np.ndarray, int]] = field(default_factory=dict, init=False, repr=False)
    _cache: dict[tuple[str, int], Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.faces:
            raise ValueError("SyntheticScene needs at least one face")
        if int(self.supersample) != self.supersample or self.supersample < 1:
            raise ValueError(f"supersample must be a positive integer, got {self.supersample}")
        for f in self.faces:
            if not 0 <= f.texture < len(self.textures):
                raise ValueError(f"face texture index {f.texture} out of range ({len(self.textures)} textures)")
        self.textures = [np.ascontiguousarray(t if t.ndim == 3 else np.repeat(t[..., None], 3, 2), np.uint8)
                         for t in self.textures]
        n = np.stack([f.normal for f in self.faces])
        u, v = np.stack([f.u_axis for f in self.faces]), np.stack([f.v_axis for f in self.faces])
        # dual basis: a = (X - origin) . u_dual, b = (X - origin) . v_dual for X on the plane
        vn, nu = np.cross(v, n), np.cross(n, u)
        self._n = n
        self._o = np.stack([f.origin for f in self.faces])
        self._u_dual = vn / np.einsum("ij,ij->i", u, vn)[:, None]
        self._v_dual = nu / np.einsum("ij,ij->i", v, nu)[:, None]
        self._corners = np.stack([f.corners for f in self.faces])
        self._centroids = self._corners.mean(axis=1)
        lin = np.stack([f.tex_from_ab[:, :2] for f in self.faces])
        self._texel_density = np.abs(np.linalg.det(lin)) / np.linalg.norm(np.cross(u, v), axis=1)  # texels / m^2

    def __len__(self) -> int:
        return len(self.views)

    def with_views(self, views: list[View]) -> SyntheticScene:
        """The same world seen from other cameras (e.g. query views of a localization dataset)."""
        other = SyntheticScene(views=list(views), faces=self.faces, textures=self.textures, bounds=self.bounds,
                               background=self.background, supersample=self.supersample,
                               photometric=self.photometric, seed=self.seed, near=self.near)
        other._pyramids = self._pyramids  # same textures: share the mipmaps
        return other

    def _view(self, i: int) -> View:
        if not -len(self.views) <= i < len(self.views):
            raise IndexError(f"view index {i} out of range ({len(self.views)} views)")
        return self.views[i]

    # ------------------------------------------------------------------ geometry
    def project(self, i: int, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (uv (N, 2) in view i, COLMAP pixels; z-depth (N,)); uv NaN behind the camera."""
        return self._view(i).project(points_world)

    def backproject(self, i: int, uv: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
        """COLMAP pixels (N, 2) of view i with z-depths (N,) -> world points (N, 3)."""
        return self._view(i).backproject(uv, depth)

    def _coefficients(self, view: View, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per face, affine functions of p = (u, v, 1) (pixels at ``scale`` x resolution).

        Returns (c (F,), G (F, 3, 3), H (F, 6, 3)): along the ray of p the face plane is at z-depth
        c / (G[:, 0] . p), with parameters a = (G[:, 1] . p) / (G[:, 0] . p), b likewise with G[:, 2];
        H are the six half-planes (H . p >= 0, rows normalised to pixel distances) whose intersection is
        the image of the face in front of the near plane. c >= 0 marks back-facing faces.
        """
        Ks = np.diag([scale, scale, 1.0]) @ view.K
        M = view.R.T @ np.linalg.inv(Ks)  # world direction of pixel p, unit camera z
        C = view.center
        c = np.einsum("ij,ij->i", self._n, self._o - C)
        gw = self._n @ M
        ea = np.einsum("ij,ij->i", C - self._o, self._u_dual)
        eb = np.einsum("ij,ij->i", C - self._o, self._v_dual)
        ga = ea[:, None] * gw + c[:, None] * (self._u_dual @ M)
        gb = eb[:, None] * gw + c[:, None] * (self._v_dual @ M)
        near = np.zeros_like(gw)
        near[:, 2] = c / self.near
        # valid where w < 0 (c < 0): z >= near <=> w >= c/near; a in [0, 1] <=> ga.p <= 0 and ga.p >= w
        H = np.stack([-gw, gw - near, -ga, ga - gw, -gb, gb - gw], axis=1)
        norm = np.linalg.norm(H[:, :, :2], axis=2, keepdims=True)
        H = np.where(norm > 1e-300, H / np.maximum(norm, 1e-300), H)
        return c, np.stack([gw, ga, gb], axis=1), H

    def depth_at(self, i: int, uv: np.ndarray, return_face: bool = False
                 ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Exact z-depth of the first surface along the rays of COLMAP pixels uv (N, 2) of view i (0: none).

        With ``return_face``, also the index of the face hit (-1: none).
        """
        view = self._view(i)
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        c, G, H = self._coefficients(view)
        inv_best = np.zeros(len(uv))
        face_best = np.full(len(uv), -1, dtype=np.int64)
        finite = np.flatnonzero(np.isfinite(uv).all(axis=1))
        u_all, v_all = uv[finite, 0], uv[finite, 1]
        cam_corners = self._corners @ view.R.T + view.t
        for f in np.flatnonzero(c < 0):
            box = _image_bbox(cam_corners[f], view.K, self.near)
            if box is None:
                continue
            sel = np.flatnonzero((u_all >= box[0]) & (u_all <= box[1]) & (v_all >= box[2]) & (v_all <= box[3]))
            if not len(sel):
                continue
            u, v = u_all[sel], v_all[sel]
            ok = np.ones(len(sel), dtype=bool)
            for h0, h1, h2 in H[f]:
                ok &= h0 * u + h1 * v + h2 >= -_EDGE_TOL
            g = G[f, 0] / c[f]
            inv = g[0] * u + g[1] * v + g[2]
            idx = finite[sel]
            better = ok & (inv > inv_best[idx])
            inv_best[idx[better]] = inv[better]
            face_best[idx[better]] = f
        with np.errstate(divide="ignore"):
            depth = np.where(inv_best > 0, 1.0 / inv_best, 0.0)
        return (depth, face_best) if return_face else depth

    def lift(self, i: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """COLMAP pixels (N, 2) of view i -> (world points (N, 3) of the surface seen there, valid (N,) bool)."""
        depth = self.depth_at(i, uv)
        valid = depth > 0
        pts = np.full((len(depth), 3), np.nan)
        pts[valid] = self.backproject(i, np.asarray(uv, dtype=np.float64).reshape(-1, 2)[valid], depth[valid])
        return pts, valid

    def visible(self, j: int, points_world: np.ndarray, rel_tol: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
        """(visible (N,) bool, uv (N, 2)) of world points in view j: inside the image, in front, not occluded."""
        view = self._view(j)
        uv, z = view.project(points_world)
        ok = (z > self.near) & np.isfinite(uv).all(axis=1)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        idx = np.flatnonzero(ok)
        if len(idx):
            d = self.depth_at(j, uv[idx])
            ok[idx] = np.abs(d - z[idx]) <= rel_tol * z[idx]
        return ok, uv

    def correspondences(self, i: int, j: int, uv_i: np.ndarray | None = None, step: int = 8,
                        rel_tol: float = 1e-4, return_points: bool = False
                        ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground-truth matches (uv_i (M, 2), uv_j (M, 2)) between views i and j, COLMAP pixels.

        Points of view i (``uv_i``, default: every ``step``-th pixel centre) are lifted with the exact
        depth of view i and kept when visible in view j (see ``visible``). With ``return_points``, also
        the (M, 3) world points.
        """
        if uv_i is None:
            if int(step) != step or step < 1:
                raise ValueError(f"step must be a positive integer, got {step}")
            uv_i = self._view(i).pixel_centers(int(step))
        uv_i = np.asarray(uv_i, dtype=np.float64).reshape(-1, 2)
        pts, valid = self.lift(i, uv_i)
        vis = np.zeros(len(uv_i), dtype=bool)
        uv_j = np.full((len(uv_i), 2), np.nan)
        if valid.any():
            vis_v, uv_v = self.visible(j, pts[valid], rel_tol)
            vis[valid] = vis_v
            uv_j[valid] = uv_v
        out = (uv_i[vis], uv_j[vis])
        return (*out, pts[vis]) if return_points else out

    def scene_size(self) -> float:
        """Diagonal (m) of the bounding box of the camera centres and the content ``bounds``."""
        pts = [np.stack([v.center for v in self.views])] if self.views else []
        pts.append(self.bounds if self.bounds is not None else self._corners.reshape(-1, 3))
        pts = np.concatenate(pts)
        return float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))

    # ------------------------------------------------------------------ rendering
    def _atlas(self, k: int) -> tuple[np.ndarray, int]:
        """Mipmap of texture k as RGBA levels packed side by side, each padded by one wrapped texel.

        Level l (W0 / 2^l x H0 / 2^l) starts at atlas column 2 W0 (1 - 2^-l) + 2 l + 1, row 1.
        Returns (atlas uint8 (H0 + 2, sum(W_l + 2), 4), number of levels).
        """
        if k not in self._pyramids:
            tex = self.textures[k]
            levels = [cv2.cvtColor(tex, cv2.COLOR_RGB2RGBA)]
            while min(levels[-1].shape[:2]) >= 16 and all(s % 2 == 0 for s in levels[-1].shape[:2]):
                h, w = levels[-1].shape[:2]
                levels.append(cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
            h0 = levels[0].shape[0]
            padded = [cv2.copyMakeBorder(lv, 1, 1, 1, 1, cv2.BORDER_WRAP) for lv in levels]
            padded = [cv2.copyMakeBorder(p, 0, h0 + 2 - p.shape[0], 0, 0, cv2.BORDER_CONSTANT) for p in padded]
            self._pyramids[k] = (np.ascontiguousarray(np.concatenate(padded, axis=1)), len(levels))
        return self._pyramids[k]

    def _sample(self, k: int, s: np.ndarray, t: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear, wrap-around lookup of texture k at texel coordinates (s, t) (full resolution, corner
        origin; float32 2-D arrays, fewer than 32767 columns); lod = log2 of a pixel's texel footprint.
        Returns RGBA uint8 (..., 4)."""
        atlas, num_levels = self._atlas(k)
        h0, w0 = self.textures[k].shape[:2]
        s = s - np.float32(w0) * np.floor(s * np.float32(1.0 / w0))
        t = t - np.float32(h0) * np.floor(t * np.float32(1.0 / h0))
        lod = np.clip(lod, np.float32(0.0), np.float32(num_levels - 1))
        lmin, lmax = int(lod.min()), int(lod.max())
        if lmin == lmax:  # one level pair for the whole block: scalar offsets
            base = np.float32(lmin)
            top = np.float32(min(lmin + 1, num_levels - 1))
        else:
            base = np.floor(lod)
            top = np.minimum(base + np.float32(1.0), np.float32(num_levels - 1))
        samples = []
        for lev in (base, top):
            scale = np.exp2(-lev)
            x = s * scale
            x += np.float32(2 * w0) * (np.float32(1.0) - scale) + np.float32(2.0) * lev + np.float32(0.5)
            y = t * scale
            y += np.float32(0.5)
            samples.append(cv2.remap(atlas, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
            if lmin == lmax == num_levels - 1:
                return samples[0]
        frac = lod - base
        return cv2.blendLinear(samples[0], samples[1], np.float32(1.0) - frac, frac)

    def _rasterize(self, view: View, scale: int, color: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Inverse z-depth buffer (H*scale, W*scale) (0: none; float64, float32 with colour) and optionally
        the RGBA uint8 image."""
        Ws, Hs = view.width * scale, view.height * scale
        if color and max(Ws, Hs) >= 32767:
            raise ValueError(f"image size x supersample must be < 32767 pixels, got {Ws}x{Hs}")
        Ks = np.diag([scale, scale, 1.0]) @ view.K
        c, G, H = self._coefficients(view, scale)
        dtype = np.float32 if color else np.float64
        inv = np.zeros((Hs, Ws), dtype)
        rgba = None
        if color:
            bg = np.array([*self.background, 0], np.uint8)
            rgba = np.empty((Hs, Ws, 4), np.uint8)
            rgba[:] = bg
            packed = rgba.view(np.uint32)[..., 0]
        cam_corners = self._corners @ view.R.T + view.t  # (F, 4, 3)
        # log2 of the texel area per pixel: c^2 |det M| density / |w|^3, M = R^T Ks^-1
        log_area = np.log2(np.maximum(c ** 2 * self._texel_density / abs(np.linalg.det(Ks)), 1e-300))
        order = np.argsort(np.linalg.norm(self._centroids - view.center, axis=1), kind="stable")
        all_xs = np.arange(Ws, dtype=np.float64)
        for f in order:
            if c[f] >= 0:
                continue
            box = _image_bbox(cam_corners[f], Ks, self.near)
            if box is None:
                continue
            y0 = max(int(np.floor(box[2] - 0.5)), 0)
            y1 = min(int(np.ceil(box[3] - 0.5)), Hs - 1)
            if y1 < y0 or box[1] < 0 or box[0] > Ws:
                continue
            vs = np.arange(y0, y1 + 1) + 0.5
            lo, hi = _spans(H[f], vs)
            xlo = np.maximum(np.ceil(lo - 0.5), 0)
            xhi = np.minimum(np.floor(hi - 0.5), Ws - 1)
            rows = np.flatnonzero(xlo <= xhi)
            if not len(rows):
                continue
            r0, r1 = rows[0], rows[-1] + 1
            xlo, xhi, vs = xlo[r0:r1], xhi[r0:r1], vs[r0:r1]
            x0, x1 = int(xlo.min()), int(xhi.max())
            xs = all_xs[x0:x1 + 1]
            g = G[f, 0] / c[f]
            inv_f = (g[0] * (xs + 0.5)).astype(dtype)[None, :] + (g[1] * vs + g[2]).astype(dtype)[:, None]
            block = inv[y0 + r0:y0 + r1, x0:x1 + 1]
            upd = inv_f > block
            upd &= xs[None, :] >= xlo[:, None]
            upd &= xs[None, :] <= xhi[:, None]
            np.copyto(block, inv_f, where=upd)
            if rgba is None:
                continue
            rows_hit = np.flatnonzero(upd.any(axis=1))
            if not len(rows_hit):
                continue
            cols_hit = np.flatnonzero(upd.any(axis=0))
            ra, rb, ca, cb = rows_hit[0], rows_hit[-1] + 1, cols_hit[0], cols_hit[-1] + 1
            upd = upd[ra:rb, ca:cb]
            r0, r1, x0, x1 = r0 + ra, r0 + rb, x0 + ca, x0 + cb - 1
            # texture coordinates over the block: s = (gs . p) / w with p local to the block, in float32
            shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [x0 + 0.5, y0 + r0 + 0.5, 1.0]])
            A = self.faces[f].tex_from_ab
            gw = (shift @ G[f, 0]).astype(np.float32)
            gs = (shift @ (A[0, 0] * G[f, 1] + A[0, 1] * G[f, 2] + A[0, 2] * G[f, 0])).astype(np.float32)
            gt = (shift @ (A[1, 0] * G[f, 1] + A[1, 1] * G[f, 2] + A[1, 2] * G[f, 0])).astype(np.float32)
            pu = np.arange(x1 - x0 + 1, dtype=np.float32)
            pv = np.arange(r1 - r0, dtype=np.float32)[:, None]
            rw = gw[0] * pu + (gw[1] * pv + gw[2])
            np.reciprocal(rw, out=rw)
            s_map = (gs[0] * pu + (gs[1] * pv + gs[2])) * rw
            t_map = (gt[0] * pu + (gt[1] * pv + gt[2])) * rw
            lod = np.log2(np.abs(rw))
            lod *= np.float32(1.5)
            lod += np.float32(0.5 * log_area[f])
            tex = self._sample(self.faces[f].texture, s_map, t_map, lod)
            if self.faces[f].shade != 1.0:
                tex = cv2.convertScaleAbs(tex, alpha=float(self.faces[f].shade))
            np.copyto(packed[y0 + r0:y0 + r1, x0:x1 + 1], tex.view(np.uint32)[..., 0], where=upd)
        return inv, rgba

    def depth_map(self, i: int) -> np.ndarray:
        """(H, W) float32 z-depth of view i at pixel centres, 0 where no surface (cheaper than ``render``)."""
        key = ("depth", i % len(self.views))
        if key not in self._cache:
            inv, _ = self._rasterize(self._view(i), 1, color=False)
            with np.errstate(divide="ignore"):
                self._cache[key] = np.where(inv > 0, 1.0 / inv, 0.0).astype(np.float32)
        return self._cache[key].copy()

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """View i as (RGB uint8 (H, W, 3), z-depth float32 (H, W), 0 where no surface). Cached."""
        view = self._view(i)
        key = ("rgb", i % len(self.views))
        if key not in self._cache:
            s = int(self.supersample)
            _, rgba = self._rasterize(view, s, color=True)
            if s > 1:
                rgba = cv2.resize(rgba, (view.width, view.height), interpolation=cv2.INTER_AREA)
            rgb = np.ascontiguousarray(rgba[..., :3])
            if self.photometric > 0:
                rgb = self._photometric(rgb, i % len(self.views))
            self._cache[key] = rgb
        return self._cache[key].copy(), self.depth_map(i)

    def _photometric(self, rgb: np.ndarray, i: int) -> np.ndarray:
        """Seeded per-view gain, gamma and Gaussian noise of strength ``photometric`` (uint8 in and out)."""
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), 2, i]))
        s = float(self.photometric)
        gain = np.exp(rng.normal(0.0, 0.15 * s))
        gamma = np.exp(rng.normal(0.0, 0.15 * s))
        out = 255.0 * np.power(np.clip(rgb / 255.0 * gain, 0.0, 1.0), gamma)
        out += rng.normal(0.0, 3.0 * s, out.shape)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------ ground-truth model
    def sample_points(self, num_points: int = 2000, min_track_length: int = 2, rel_tol: float = 1e-4,
                      seed: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Up to ``num_points`` random surface points seen by >= ``min_track_length`` views (image-uniform).

        Returns (points (N, 3), visible (V, N) bool, uv (V, N, 2) COLMAP pixels, NaN where not visible).
        """
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed if seed is None else seed), 3]))
        per_view = int(np.ceil(2.0 * num_points / max(len(self.views), 1))) + 16
        pts = []
        for i, v in enumerate(self.views):
            uv = rng.uniform([0.0, 0.0], [v.width, v.height], (per_view, 2))
            p, ok = self.lift(i, uv)
            pts.append(p[ok])
        pts = np.concatenate(pts) if pts else np.zeros((0, 3))
        pts = pts[rng.permutation(len(pts))]
        vis = np.zeros((len(self.views), len(pts)), dtype=bool)
        uv = np.full((len(self.views), len(pts), 2), np.nan)
        for j in range(len(self.views)):
            vis[j], uv[j] = self.visible(j, pts, rel_tol)
        keep = np.flatnonzero(vis.sum(axis=0) >= min_track_length)[:num_points]
        uv = uv[:, keep]
        uv[~vis[:, keep]] = np.nan
        return pts[keep], vis[:, keep], uv

    def to_reconstruction(self, num_points: int = 2000, min_track_length: int = 2,
                          image_names: list[str] | None = None) -> pycolmap.Reconstruction:
        """The ground truth as a pycolmap Reconstruction: PINHOLE cameras (shared when identical), images
        (ids 1..V in view order) with their exact poses, and ``sample_points`` points with full tracks."""
        import pycolmap

        names = image_names if image_names is not None else [v.name for v in self.views]
        if len(names) != len(self.views):
            raise ValueError("image_names must have one name per view")
        rec = pycolmap.Reconstruction()
        cam_ids: dict[tuple[float, ...], int] = {}
        points, vis, uv = self.sample_points(num_points, min_track_length)
        for idx, v in enumerate(self.views):
            key = (v.width, v.height, v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2])
            if key not in cam_ids:
                cam_ids[key] = len(cam_ids) + 1
                rec.add_camera_with_trivial_rig(pycolmap.Camera(
                    model="PINHOLE", width=v.width, height=v.height, params=list(key[2:]),
                    camera_id=cam_ids[key]))
            obs = np.flatnonzero(vis[idx])
            image = pycolmap.Image(name=names[idx], keypoints=uv[idx, obs] if len(obs) else np.zeros((0, 2)),
                                   camera_id=cam_ids[key], image_id=idx + 1)
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(v.R), v.t))
        p2d_index = np.cumsum(vis, axis=1) - 1  # index of each observation among its image's points2D
        colors = self._point_colors(vis, uv)
        for n in range(len(points)):
            track = pycolmap.Track()
            for idx in np.flatnonzero(vis[:, n]):
                track.add_element(int(idx) + 1, int(p2d_index[idx, n]))
            rec.add_point3D(points[n], track, colors[n])
        rec.update_point_3d_errors()
        return rec

    def _point_colors(self, vis: np.ndarray, uv: np.ndarray) -> np.ndarray:
        colors = np.zeros((vis.shape[1], 3), dtype=np.uint8)
        first = np.argmax(vis, axis=0)
        for i in np.unique(first) if vis.shape[1] else []:
            sel = np.flatnonzero(first == i)
            img = self.render(int(i))[0]
            px = np.clip(np.floor(uv[i, sel]).astype(np.int64), 0, [img.shape[1] - 1, img.shape[0] - 1])
            colors[sel] = img[px[:, 1], px[:, 0]]
        return colors

    def write(self, out_dir: str | os.PathLike, image_format: str = "jpg", jpeg_quality: int = 95,
              write_depth: bool = True, num_points: int = 2000, min_track_length: int = 2,
              write_model: bool = True) -> SceneFiles:
        """Write images/<stem>.<image_format>, depth/<stem>.npy (float32, 0 = none) and gt_model/ (COLMAP binary,
        see ``to_reconstruction``).

        Image names are the view names with the suffix replaced by ``image_format`` (sub-folders in names,
        e.g. "query/q_000.jpg", are created). ``write_model=False`` skips gt_model (``SceneFiles.gt_model``
        is then None).
        """
        fmt = image_format.lower().lstrip(".")
        if fmt not in ("jpg", "jpeg", "png"):
            raise ValueError(f"image_format must be 'jpg' or 'png', got {image_format!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        root = Path(out_dir)
        images, model = root / "images", (root / "gt_model" if write_model else None)
        depth_dir = root / "depth" if write_depth else None
        for d in (images, model, depth_dir):
            if d is not None:
                d.mkdir(parents=True, exist_ok=True)
        names = [Path(v.name).with_suffix("." + fmt).as_posix() for v in self.views]
        if len(set(names)) != len(names):
            raise ValueError("view names must be unique")
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt in ("jpg", "jpeg") else []
        paths = []
        for i, name in enumerate(names):
            rgb, depth = self.render(i)
            path = images / name
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
                raise OSError(f"cannot write {path}")
            paths.append(path)
            if depth_dir is not None:
                dpath = depth_dir / Path(name).with_suffix(".npy")
                dpath.parent.mkdir(parents=True, exist_ok=True)
                np.save(dpath, depth)
        if model is not None:
            self.to_reconstruction(num_points, min_track_length, names).write(str(model))
        return SceneFiles(root=root, images=images, gt_model=model, depth=depth_dir, image_names=names,
                          image_paths=paths)


def _image_bbox(cam_corners: np.ndarray, K: np.ndarray, near: float, pad: float = 1e-3
                ) -> tuple[float, float, float, float] | None:
    """(u_min, u_max, v_min, v_max) of a face (camera-frame corners) clipped at z >= near; None if empty."""
    poly = _clip_near(cam_corners, near)
    if len(poly) < 3:
        return None
    proj = poly @ K.T
    uv = proj[:, :2] / proj[:, 2:]
    lo, hi = uv.min(axis=0) - pad, uv.max(axis=0) + pad
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (camera coordinates, (K, 3)) against z >= near."""
    out = []
    k = len(poly)
    for m in range(k):
        p, q = poly[m], poly[(m + 1) % k]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            out.append(p + (near - p[2]) / (q[2] - p[2]) * (q - p))
    return np.array(out).reshape(-1, 3)


def _spans(H: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row v, the u-interval where all half-planes H (K, 3) . (u, v, 1) >= -tol hold."""
    lo = np.full(len(vs), -np.inf)
    hi = np.full(len(vs), np.inf)
    for h0, h1, h2 in H:
        rest = h1 * vs + h2 + _EDGE_TOL
        if h0 > 0:
            lo = np.maximum(lo, -rest / h0)
        elif h0 < 0:
            hi = np.minimum(hi, -rest / h0)
        else:
            hi = np.where(rest >= 0, hi, -np.inf)
    return lo, hi


# ----------------------------------------------------------------------------------------------- factory

def make_scene(num_views: int = 8, image_size: tuple[int, int] = (640, 480), focal: float | None = None,
               layout: str = "orbit", arc_deg: float = 40.0, baseline: float | None = None,
               distance: float = 7.0, camera_height: float = 1.7, target: Sequence[float] = (0.0, 0.5, 0.6),
               rotation_jitter_deg: float = 2.0, height_jitter: float = 0.2, num_boxes: int = 4,
               photometric: float = 0.0, supersample: int = 2, seed: int = 0,
               name_format: str = "view_{:03d}.jpg") -> SyntheticScene:
    """A textured room-corner scene (ground, two walls, ``num_boxes`` boxes) seen by ``num_views`` cameras.

    ``image_size`` is (width, height); ``focal`` in pixels (default 0.9 * width); the camera layout
    arguments are those of ``camera_trajectory``. The world depends only on ``seed`` and ``num_boxes``.
    Raises ValueError for fewer than 2 views, a non-positive image size or focal, an unknown layout.
    """
    if not isinstance(num_views, (int, np.integer)) or isinstance(num_views, bool) or num_views < 2:
        raise ValueError(f"num_views must be an integer >= 2, got {num_views!r}")
    _check_size(image_size)
    if not isinstance(num_boxes, (int, np.integer)) or num_boxes < 0:
        raise ValueError(f"num_boxes must be a non-negative integer, got {num_boxes}")
    if photometric < 0:
        raise ValueError(f"photometric must be >= 0, got {photometric}")
    views = camera_trajectory(int(num_views), image_size, focal, layout, arc_deg, baseline, distance,
                              camera_height, target, rotation_jitter_deg, height_jitter, seed, name_format)
    faces, textures, bounds = build_world(seed, int(num_boxes))
    return SyntheticScene(views=views, faces=faces, textures=textures, bounds=bounds,
                          supersample=supersample, photometric=photometric, seed=seed)
