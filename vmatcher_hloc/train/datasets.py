"""Training data: random-homography pairs from single photos, and MegaDepth pairs (official layout).

``HomographyDataset`` cuts two views out of one photo, each with its own random rotation, zoom,
perspective and translation, so the pair is related by a known homography ``H_0to1``; pixels that fall
outside the photo are black and marked invalid (``valid0``/``valid1``). Photometric changes are drawn
independently per view. ``MegaDepthDataset`` reads the scene-info ``.npz`` + depth ``.h5`` + images
layout of the reference (ELoFTR / VMatcher) and returns depth, intrinsics and relative poses;
``rotate_view1`` turns its second view about the optical axis (an exact re-rendering for a pinhole camera).
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from ..errors import ImageError
from ..images import read_image

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".tif", ".tiff", ".webp")

#: scikit-image's bundled photos usable as training sources (the Middlebury motorcycle pair is kept out:
#: it is an acceptance benchmark)
SKIMAGE_PHOTOS = ("astronaut", "camera", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "page",
                  "text", "coins", "moon", "hubble_deep_field", "immunohistochemistry", "retina", "clock",
                  "cell")


def to_gray_uint8(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Any uint8/float/16-bit, gray/RGB/RGBA array -> 2-D uint8 grayscale."""
    if image is None or image.ndim not in (2, 3) or min(image.shape[:2]) < 8:
        raise ImageError(f"{name}: not a usable image (shape {getattr(image, 'shape', None)})")
    if image.dtype != np.uint8:
        img = image.astype(np.float32)
        hi = 255.0 if img.max() > 1.0 + 1e-6 and image.dtype != np.uint16 else (65535.0 if image.dtype == np.uint16 else 1.0)
        image = np.clip(img / hi * 255.0, 0, 255).astype(np.uint8)
    if image.ndim == 3:
        image = image[..., :3]
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.shape[2] == 3 else image[..., 0]
    return np.ascontiguousarray(image)


def read_gray(path: str | Path) -> np.ndarray:
    """uint8 grayscale image; ImageError naming the file when missing or unreadable."""
    return read_image(path, grayscale=True)


def list_images(root: str | Path, exclude: Sequence[str] = (".depth.", "_depth", "/depth/", "mask")) -> list[Path]:
    """All image files under ``root`` (recursive, sorted), skipping depth maps / masks and byte-duplicates."""
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise ImageError(f"image folder {root} does not exist")
    seen, out = set(), []
    for p in sorted(root.rglob("*")):
        if p.suffix.lower() not in IMAGE_SUFFIXES or any(e in str(p).lower() for e in exclude):
            continue
        digest = hashlib.md5(p.read_bytes()).hexdigest()
        if digest in seen:
            continue
        seen.add(digest)
        out.append(p)
    return out


def skimage_photos(names: Sequence[str] = SKIMAGE_PHOTOS) -> dict[str, np.ndarray]:
    """Bundled scikit-image photos as grayscale uint8, keyed ``skimage:<name>`` (missing ones skipped)."""
    import skimage.data

    out = {}
    for name in names:
        try:
            out[f"skimage:{name}"] = to_gray_uint8(getattr(skimage.data, name)(), name)
        except Exception:  # noqa: BLE001 - a photo not shipped in this wheel (needs pooch) is skipped
            continue
    return out


def load_sources(items: Sequence[str | Path | np.ndarray], max_side: int = 1024) -> dict[str, np.ndarray]:
    """Paths, folders, ``skimage:<name>`` or arrays -> {name: uint8 gray}, downscaled to ``max_side``."""
    out: dict[str, np.ndarray] = {}
    for k, item in enumerate(items):
        if isinstance(item, np.ndarray):
            out[f"array:{k}"] = to_gray_uint8(item, f"array {k}")
            continue
        s = str(item)
        if s.startswith("skimage:"):
            out.update(skimage_photos([s.split(":", 1)[1]]) if s != "skimage:all" else skimage_photos())
        elif Path(s).is_dir():
            for p in list_images(s):  # inside a folder, unreadable files (e.g. LFS pointers) are skipped
                image = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                if image is None or min(image.shape) < 32:
                    logger.warning("skipping unreadable image %s", p)
                    continue
                out[str(p)] = image
        else:
            out[s] = read_gray(s)
    for name, img in out.items():
        scale = max_side / max(img.shape)
        if scale < 1:
            out[name] = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)),
                                   interpolation=cv2.INTER_AREA)
    return out


@dataclass
class HomographyConfig:
    size: tuple[int, int] = (256, 256)  # (H, W) of each view; multiples of 8
    max_angle: float = 30.0  # degrees, per view (relative rotation up to twice this)
    scale_range: tuple[float, float] = (0.75, 1.33)  # zoom per view (relative up to the ratio squared)
    perspective: float = 0.12  # corner jitter, fraction of the view side
    translation: float = 0.1  # fraction of the view side
    crop_fraction: tuple[float, float] = (0.35, 0.9)  # view side / shorter photo side
    photometric: bool = True
    brightness: float = 0.2
    contrast: tuple[float, float] = (0.65, 1.5)
    gamma: tuple[float, float] = (0.7, 1.45)
    noise: float = 6.0  # max gaussian noise sigma, in 0..255 units
    blur_prob: float = 0.25


def _quad(rng: np.random.Generator, center: np.ndarray, side: float, cfg: HomographyConfig) -> np.ndarray:
    """Four source-image corners (tl, tr, br, bl) of one random view."""
    angle = math.radians(rng.uniform(-cfg.max_angle, cfg.max_angle))
    zoom = math.exp(rng.uniform(math.log(cfg.scale_range[0]), math.log(cfg.scale_range[1])))
    half = side / (2 * zoom)
    base = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * half
    base = base + rng.uniform(-cfg.perspective, cfg.perspective, size=(4, 2)) * side
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    shift = rng.uniform(-cfg.translation, cfg.translation, size=2) * side
    return base @ rot.T + center + shift


def _render(src: np.ndarray, quad: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp the quad of ``src`` onto an (H, W) view; returns (view uint8, valid bool, M src->view)."""
    h, w = size
    dst = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    M = cv2.getPerspectiveTransform(quad.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
    # anti-alias: shrink the source first when the view samples it sparsely
    side = max(np.linalg.norm(quad[1] - quad[0]), np.linalg.norm(quad[3] - quad[0]))
    f = max(1.0, side / max(h, w) / 1.5)
    if f > 1.0:
        small = cv2.resize(src, (max(8, round(src.shape[1] / f)), max(8, round(src.shape[0] / f))),
                           interpolation=cv2.INTER_AREA)
        fx, fy = src.shape[1] / small.shape[1], src.shape[0] / small.shape[0]
        A = np.array([[fx, 0, 0.5 * fx - 0.5], [0, fy, 0.5 * fy - 0.5], [0, 0, 1]])  # small -> full
        view = cv2.warpPerspective(small, M @ A, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        ones = np.ones_like(small)
        valid = cv2.warpPerspective(ones, M @ A, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
    else:
        view = cv2.warpPerspective(src, M, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        valid = cv2.warpPerspective(np.ones_like(src), M, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
    valid = cv2.erode(valid, np.ones((3, 3), np.uint8)) > 0
    return view, valid, M


def photometric(image: np.ndarray, rng: np.random.Generator, cfg: HomographyConfig) -> np.ndarray:
    """Random contrast, brightness, gamma, blur and noise on a uint8 image -> float32 in [0, 1]."""
    x = image.astype(np.float32) / 255.0
    if rng.random() < cfg.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.5))
    x = np.clip(x, 0, 1) ** rng.uniform(*cfg.gamma)
    x = (x - 0.5) * rng.uniform(*cfg.contrast) + 0.5 + rng.uniform(-cfg.brightness, cfg.brightness)
    x = x + rng.normal(0, rng.uniform(0, cfg.noise) / 255.0, size=x.shape).astype(np.float32)
    return np.clip(x, 0, 1).astype(np.float32)


class HomographyDataset(Dataset):
    """Pairs of random homographic views of photos (a folder, a list of files/arrays, ``skimage:<name>``).

    ``length`` samples per epoch; sample ``i`` is a deterministic function of (seed, epoch, i), so a
    validation set (``epoch`` fixed) is the same pairs every time.
    """

    def __init__(self, images: str | Path | Sequence[str | Path | np.ndarray] | dict[str, np.ndarray],
                 config: HomographyConfig | None = None, length: int = 10000, seed: int = 0,
                 max_side: int = 1024):
        self.cfg = config or HomographyConfig()
        if any(s % 8 for s in self.cfg.size):
            raise ImageError(f"HomographyDataset size {self.cfg.size} must be multiples of 8")
        if isinstance(images, dict):
            self.sources = dict(images)
        else:
            items = [images] if isinstance(images, (str, Path, np.ndarray)) else list(images)
            self.sources = load_sources(items, max_side)
        if not self.sources:
            raise ImageError(f"HomographyDataset: no images found in {images!r}")
        self.names = sorted(self.sources)
        self.length, self.seed, self.epoch = length, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        name = self.names[rng.integers(len(self.names))]
        src = self.sources[name]
        h, w = src.shape
        cfg = self.cfg
        side = rng.uniform(*cfg.crop_fraction) * min(h, w)
        margin = side / 2
        center = np.array([rng.uniform(min(margin, w / 2), max(w - margin, w / 2)),
                           rng.uniform(min(margin, h / 2), max(h - margin, h / 2))])
        views, valids, Ms = [], [], []
        for _ in range(2):
            view, valid, M = _render(src, _quad(rng, center, side, cfg), cfg.size)
            views.append(photometric(view, rng, cfg) if cfg.photometric else view.astype(np.float32) / 255)
            valids.append(valid)
            Ms.append(M)
        H = Ms[1] @ np.linalg.inv(Ms[0])
        return {"image0": torch.from_numpy(views[0])[None], "image1": torch.from_numpy(views[1])[None],
                "valid0": torch.from_numpy(valids[0]), "valid1": torch.from_numpy(valids[1]),
                "H_0to1": torch.from_numpy(H / H[2, 2]).float(), "name": name}


# ---------------------------------------------------------------------------------------------------
# MegaDepth (official layout)

def _resize_pad(image: np.ndarray, resize: int | None, df: int = 8,
                pad: bool = True) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    h, w = image.shape
    if resize is not None:
        s = resize / max(h, w)
        w_new, h_new = int(round(w * s)), int(round(h * s))
    else:
        w_new, h_new = w, h
    w_new, h_new = w_new // df * df, h_new // df * df
    image = cv2.resize(image, (w_new, h_new))
    scale = torch.tensor([w / w_new, h / h_new], dtype=torch.float32)
    mask = None
    if pad:
        size = max(h_new, w_new)
        padded = np.zeros((size, size), image.dtype)
        padded[:h_new, :w_new] = image
        mask = torch.zeros(size, size, dtype=torch.bool)
        mask[:h_new, :w_new] = True
        image = padded
    return torch.from_numpy(image).float()[None] / 255, mask, scale


def read_depth_h5(path: str | Path, pad_to: int | None = None) -> torch.Tensor:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            depth = np.array(f["depth"], dtype=np.float32)
    except (OSError, KeyError) as err:
        raise ImageError(f"cannot read depth map {path}: {err}") from None
    if pad_to is not None:
        if max(depth.shape) > pad_to:
            raise ImageError(f"depth map {path} is larger than the padding size {pad_to}")
        out = np.zeros((pad_to, pad_to), np.float32)
        out[:depth.shape[0], :depth.shape[1]] = depth
        depth = out
    return torch.from_numpy(depth)


class MegaDepthDataset(Dataset):
    """One MegaDepth scene from its scene-info ``.npz`` (``image_paths``, ``depth_paths``, ``intrinsics``,
    ``poses`` world-to-camera 4x4, ``pair_infos`` = [((i0, i1), overlap, central_matches), ...]), with paths
    relative to ``root_dir``. Images: longest side ``img_resize``, floored to /8, zero-padded square with
    masks at 1/8; depth padded to ``depth_pad``; ``scale0``/``scale1`` map resized to original pixels.
    ``symmetric`` also serves every pair in the swapped order (indices ``len(pairs)`` and up), which doubles a
    small scene's distinct samples.
    """

    def __init__(self, root_dir: str | Path, npz_path: str | Path, min_overlap_score: float = 0.0,
                 max_overlap_score: float = 1.0, img_resize: int | None = 832, img_padding: bool = True,
                 depth_pad: int | None = 2000, coarse_scale: float = 0.125, symmetric: bool = False):
        self.root = Path(root_dir)
        self.scene_id = Path(npz_path).stem
        try:
            info = dict(np.load(npz_path, allow_pickle=True))
        except (OSError, ValueError) as err:
            raise ImageError(f"cannot read MegaDepth scene info {npz_path}: {err}") from None
        missing = {"image_paths", "depth_paths", "intrinsics", "poses", "pair_infos"} - set(info)
        if missing:
            raise ImageError(f"MegaDepth scene info {npz_path} lacks {', '.join(sorted(missing))}")
        self.info = info
        self.pairs = [p for p in info["pair_infos"] if min_overlap_score < p[1] <= max_overlap_score]
        self.img_resize, self.img_padding, self.depth_pad = img_resize, img_padding, depth_pad
        self.coarse_scale = coarse_scale
        self.symmetric = symmetric

    def __len__(self) -> int:
        return len(self.pairs) * (2 if self.symmetric else 1)

    def __getitem__(self, idx: int) -> dict:
        (i0, i1), overlap, _ = self.pairs[idx % len(self.pairs)]
        if idx >= len(self.pairs):
            i0, i1 = i1, i0
        data: dict = {"dataset_name": "MegaDepth", "scene_id": self.scene_id, "pair_id": idx}
        masks = []
        for k, i in (("0", i0), ("1", i1)):
            name = str(self.info["image_paths"][i])
            image, mask, scale = _resize_pad(read_gray(self.root / name), self.img_resize, 8, self.img_padding)
            data[f"image{k}"], data[f"scale{k}"] = image, scale
            data[f"depth{k}"] = read_depth_h5(self.root / str(self.info["depth_paths"][i]), self.depth_pad)
            data[f"K{k}"] = torch.tensor(np.asarray(self.info["intrinsics"][i], np.float64).reshape(3, 3),
                                         dtype=torch.float32)
            masks.append(mask)
            data.setdefault("pair_names", []).append(name)
        T0 = np.asarray(self.info["poses"][i0], np.float64)
        T1 = np.asarray(self.info["poses"][i1], np.float64)
        T_0to1 = T1 @ np.linalg.inv(T0)
        data["T_0to1"] = torch.tensor(T_0to1, dtype=torch.float32)
        data["T_1to0"] = torch.tensor(np.linalg.inv(T_0to1), dtype=torch.float32)
        data["pair_names"] = tuple(data["pair_names"])
        if masks[0] is not None:
            m = F.interpolate(torch.stack(masks)[None].float(), scale_factor=self.coarse_scale,
                              mode="nearest", recompute_scale_factor=False)[0].bool()
            data["mask0"], data["mask1"] = m[0], m[1]
        return data


def rotate_view1(sample: dict, angle_deg: float) -> dict:
    """A depth pair whose second camera is turned by ``angle_deg`` about its optical axis.

    For a pinhole camera this is exact: the new image is the old one warped by ``K R_z K^-1`` (depth, the
    camera-frame z, is unchanged), and ``T_0to1`` gains ``R_z`` on the left. Image pixels warped from or into
    the zero padding become black; depth there becomes 0 (no supervision). ``K1``, the mask and the scale stay.
    """
    out = dict(sample)
    theta = math.radians(angle_deg)
    c, s = math.cos(theta), math.sin(theta)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float64)
    K = sample["K1"].double().numpy()
    H_orig = K @ Rz @ np.linalg.inv(K)  # original pixels of view 1 -> original pixels of the turned view
    sx, sy = (float(v) for v in sample["scale1"])
    S = np.diag([sx, sy, 1.0])  # resized pixels -> original pixels
    H_img = np.linalg.inv(S) @ H_orig @ S

    image = sample["image1"][0].numpy()
    size = image.shape[::-1]
    valid = np.zeros(image.shape, np.float32)
    if sample.get("mask1") is not None:  # the unpadded region at full resolution (the mask is at 1/8)
        rows = int(sample["mask1"].any(1).sum()) * image.shape[0] // sample["mask1"].shape[0]
        cols = int(sample["mask1"].any(0).sum()) * image.shape[1] // sample["mask1"].shape[1]
        valid[:rows, :cols] = 1
    else:
        valid[:] = 1
    warped = cv2.warpPerspective(image * valid, H_img, size, flags=cv2.INTER_LINEAR)
    out["image1"] = torch.from_numpy(warped * valid)[None]

    depth = sample["depth1"].numpy()
    h_orig, w_orig = int(round(valid.sum(0).max() * sy)), int(round(valid.sum(1).max() * sx))
    depth_valid = np.zeros(depth.shape, np.float32)
    depth_valid[:h_orig, :w_orig] = 1
    warped_depth = cv2.warpPerspective(depth * depth_valid, H_orig, depth.shape[::-1], flags=cv2.INTER_NEAREST)
    out["depth1"] = torch.from_numpy(warped_depth * depth_valid)

    T = np.eye(4)
    T[:3, :3] = Rz
    T_0to1 = T @ sample["T_0to1"].double().numpy()
    out["T_0to1"] = torch.tensor(T_0to1, dtype=torch.float32)
    out["T_1to0"] = torch.tensor(np.linalg.inv(T_0to1), dtype=torch.float32)
    return out
