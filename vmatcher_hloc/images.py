"""Image reading and preprocessing for the model (grayscale float in [0, 1], sides multiple of 8).

Keypoint convention (hloc's): (x, y) with the origin at the centre of the top-left pixel; a keypoint k in
a resized image maps back to the original as (k + 0.5) * s - 0.5, s = original size / resized size.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .errors import ImageError

MIN_SIDE = 32
ImageLike = str | os.PathLike | np.ndarray | torch.Tensor


def read_image(path: str | os.PathLike, grayscale: bool = True) -> np.ndarray:
    """Read an image file as uint8 (gray HxW or RGB HxWx3), ignoring EXIF orientation like hloc."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"image file not found: {path}")
    flags = (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ImageError(f"cannot read image {path}: not an image or corrupt")
    return image if grayscale else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def to_grayscale_float(image: np.ndarray | torch.Tensor, name: str = "image") -> np.ndarray:
    """Gray or RGB(A), uint8/uint16/float/bool-free array -> float32 HxW in [0, 1]."""
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
        if image.ndim == 3 and image.shape[0] in (1, 3):  # (C, H, W) tensors
            image = np.moveaxis(image, 0, -1)
    if not isinstance(image, np.ndarray) or image.dtype == object:
        raise ImageError(f"{name}: expected an image array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY) \
            if image.dtype in (np.uint8, np.uint16, np.float32) else image[..., :3].astype(np.float32) @ \
            np.array([0.299, 0.587, 0.114], dtype=np.float32)
    if image.ndim != 2:
        raise ImageError(f"{name}: expected a HxW or HxWx3 image, got shape {image.shape}")
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 65535.0
    if np.issubdtype(image.dtype, np.floating):
        image = image.astype(np.float32)
        if not np.isfinite(image).all():
            raise ImageError(f"{name}: image contains NaN or infinite values")
        if image.size and (image.min() < -1e-3 or image.max() > 1.0 + 1e-3):
            raise ImageError(f"{name}: float images must be in [0, 1] (got range "
                             f"[{image.min():.3g}, {image.max():.3g}]); divide uint8 data by 255")
        return np.clip(image, 0.0, 1.0)
    raise ImageError(f"{name}: unsupported image dtype {image.dtype}")


def load_grayscale(image: ImageLike, name: str = "image") -> np.ndarray:
    """A path or an array -> float32 HxW in [0, 1]."""
    if isinstance(image, (str, os.PathLike)):
        return read_image(image, grayscale=True).astype(np.float32) / 255.0
    return to_grayscale_float(image, name)


@dataclass
class Prepared:
    """An image ready for the network and the factors that map its pixels back to the original."""

    tensor: torch.Tensor  # (1, 1, H', W') float32 in [0, 1]
    scale: np.ndarray  # (2,) original (w, h) / processed (w', h')
    original_size: tuple[int, int]  # (w, h)


def prepare(image: np.ndarray, resize_max: int | None = None, dfactor: int = 8, name: str = "image",
            resize_force: bool = False) -> Prepared:
    """Resize (long side to ``resize_max`` if larger, or always with ``resize_force``, as hloc's feature
    extraction) and fit both sides to multiples of ``dfactor``.

    One OpenCV resize to the final size: INTER_AREA when shrinking, INTER_CUBIC (clipped to [0, 1]) when
    enlarging. Enlarging trades time for precision: the fine stage is precise to a fraction of *its* pixel.
    """
    h, w = image.shape
    if min(h, w) < MIN_SIDE:
        raise ImageError(f"{name} is {h}x{w} px: VMatcher needs at least {MIN_SIDE} px per side")
    if resize_force and not resize_max:
        raise ImageError(f"{name}: resize_force needs resize_max (the long side to resize to)")
    s = resize_max / max(h, w) if resize_max and (resize_force or max(h, w) > resize_max) else 1.0
    new_w, new_h = (int(round(w * s)) // dfactor) * dfactor, (int(round(h * s)) // dfactor) * dfactor
    if min(new_w, new_h) < MIN_SIDE:
        raise ImageError(f"{name} would be {new_h}x{new_w} px after resizing to {resize_max}: "
                         f"VMatcher needs at least {MIN_SIDE} px per side")
    if (new_w, new_h) != (w, h):
        if new_w * new_h < w * h:
            image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
        else:
            image = np.clip(cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
    tensor = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None, None]
    return Prepared(tensor, np.array([w / new_w, h / new_h], dtype=np.float64), (w, h))


def to_original(keypoints: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Keypoints in processed pixels -> original pixels, hloc's centre-origin convention."""
    return ((keypoints.astype(np.float64) + 0.5) * scale - 0.5).astype(np.float32)
