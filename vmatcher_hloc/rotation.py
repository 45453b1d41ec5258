"""Test-time rotation search: image 1 is also matched turned by other angles, and the turn whose matches have
the most RANSAC inliers is kept, with image 1's keypoints mapped back to its own pixels.

VMatcher is trained on near-upright pairs (rotations up to about 35 degrees per view). A quarter turn is exact
on a pixel grid (``torch.rot90``: no resampling, and sides that are multiples of 8 stay so), so
``[0, 90, 180, 270]`` costs four forwards and leaves residual rotations of up to 45 degrees. Other angles
(``[0, 45, ..., 315]``: residuals up to 22.5 degrees, at 2.5-3x the cost) are resampled bilinearly into the
turned image's bounding canvas (its sides rounded up to multiples of 8, zeros outside), and keypoints that map
back outside image 1 are dropped. Angles are counter-clockwise as displayed (x right, y down), like
``np.rot90``. Keypoints use hloc's convention (integer coordinates at pixel centres), under which a quarter turn
of an H x W image sends (x, y) to (y, W - 1 - x).

Inliers are counted for a fundamental matrix (general 3-D scenes; pairs related by a homography satisfy it
too) from OpenCV's USAC MAGSAC++ with a :data:`RANSAC_THRESHOLD` of 1 px in the processed image: correct
VMatcher matches are sub-pixel, while matches of a wrong turn reach F's chance level (15-20 % inliers at 1 px).
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

#: epipolar threshold (px of the processed image), confidence and iteration cap of the inlier count
RANSAC_THRESHOLD = 1.0
RANSAC_CONFIDENCE = 0.999
RANSAC_MAX_ITERS = 10000
#: a turn other than the fallback wins only with at least this many inliers, and more than every other turn
MIN_INLIERS = 30


Angle = int | float  # degrees; integral angles are ints


def parse_rotations(rotations: Iterable[float] | None) -> tuple[Angle, ...]:
    """Validate angles in degrees -> distinct angles in [0, 360) (ints where integral), the fallback first (0
    when listed, else the first given), the rest ascending. None or empty: ``(0,)``, i.e. no search."""
    angles: list[Angle] = []
    for value in (() if rotations is None else rotations):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"rotations: {value!r} is not an angle in degrees")
        if not np.isfinite(value):
            raise ValueError(f"rotations: {value!r} is not a finite angle in degrees")
        angle = float(value) % 360.0
        angle = int(angle) if angle.is_integer() else angle
        if angle not in angles:
            angles.append(angle)
    if not angles:
        return (0,)
    fallback = 0 if 0 in angles else angles[0]
    return (fallback, *sorted(a for a in angles if a != fallback))


def is_quarter_turn(angle: Angle) -> bool:
    """Whether ``angle`` is a multiple of 90 degrees (an exact ``rot90``)."""
    return float(angle) % 90 == 0


def turned_size(size: tuple[int, int], angle: Angle) -> tuple[int, int]:
    """(H, W) of an image of ``size`` (H, W) turned by ``angle``: swapped or kept for quarter turns, else the
    bounding box of the turned image with its sides rounded up to multiples of 8."""
    height, width = size
    if is_quarter_turn(angle):
        return (width, height) if (int(angle) // 90) % 2 else (height, width)
    c, s = abs(math.cos(math.radians(angle))), abs(math.sin(math.radians(angle)))
    return (8 * math.ceil((width * s + height * c) / 8 - 1e-6), 8 * math.ceil((width * c + height * s) / 8 - 1e-6))


def _turn_frame(size: tuple[int, int], angle: Angle) -> tuple[float, float, float, float, float, float]:
    """cos, sin and the centres (cx, cy) of the image and (cx', cy') of its turned canvas, in pixel-centre
    coordinates: x' = cx' + (x - cx) cos + (y - cy) sin, y' = cy' - (x - cx) sin + (y - cy) cos."""
    (height, width), (turned_h, turned_w) = size, turned_size(size, angle)
    rad = math.radians(angle)
    return math.cos(rad), math.sin(rad), (width - 1) / 2, (height - 1) / 2, (turned_w - 1) / 2, (turned_h - 1) / 2


def rotate_image(image: torch.Tensor, angle: Angle) -> torch.Tensor:
    """``image`` (B, C, H, W) turned ``angle`` degrees counter-clockwise: exactly for multiples of 90, else
    resampled bilinearly into its :func:`turned_size` canvas (zeros outside the image)."""
    if is_quarter_turn(angle):
        return torch.rot90(image, int(angle) // 90, dims=(-2, -1)) if int(angle) % 360 else image
    height, width = image.shape[-2:]
    turned_h, turned_w = turned_size((height, width), angle)
    c, s, cx, cy, tcx, tcy = _turn_frame((height, width), angle)
    ys, xs = torch.meshgrid(torch.arange(turned_h, device=image.device, dtype=torch.float32) - tcy,
                            torch.arange(turned_w, device=image.device, dtype=torch.float32) - tcx, indexing="ij")
    x, y = cx + xs * c - ys * s, cy + xs * s + ys * c  # the source pixel of each canvas pixel
    grid = torch.stack([2 * x / max(width - 1, 1) - 1, 2 * y / max(height - 1, 1) - 1], dim=-1)
    return F.grid_sample(image.float(), grid[None].expand(image.shape[0], -1, -1, -1), mode="bilinear",
                         padding_mode="zeros", align_corners=True).to(image.dtype)


def unrotate_keypoints(keypoints: torch.Tensor, angle: Angle, size: tuple[int, int]) -> torch.Tensor:
    """(N, 2) keypoints of the image turned by ``angle`` -> keypoints of the unturned image of ``size`` (H, W)
    (exact for quarter turns; points of the canvas outside the image map outside it, see :func:`inside`)."""
    height, width = size
    x, y = keypoints[:, 0], keypoints[:, 1]
    if not is_quarter_turn(angle):
        c, s, cx, cy, tcx, tcy = _turn_frame(size, angle)
        dx, dy = x - tcx, y - tcy
        return torch.stack([cx + dx * c - dy * s, cy + dx * s + dy * c], dim=-1)
    quarter = (int(angle) // 90) % 4
    if quarter == 0:
        return keypoints
    if quarter == 1:
        x, y = (width - 1) - y, x
    elif quarter == 2:
        x, y = (width - 1) - x, (height - 1) - y
    else:
        x, y = y, (height - 1) - x
    return torch.stack([x, y], dim=-1)


def inside(keypoints: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N,) whether each (x, y) keypoint lies on the (H, W) image (within half a pixel of a pixel centre)."""
    height, width = size
    x, y = keypoints[:, 0], keypoints[:, 1]
    return (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)


def count_inliers(keypoints0: torch.Tensor, keypoints1: torch.Tensor) -> int:
    """Inliers of a fundamental matrix fitted to the matches (0 when there are fewer than ``MIN_INLIERS``)."""
    if len(keypoints0) < MIN_INLIERS:
        return 0
    p0 = keypoints0.detach().cpu().double().numpy()
    p1 = keypoints1.detach().cpu().double().numpy()
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.USAC_MAGSAC, RANSAC_THRESHOLD, RANSAC_CONFIDENCE,
                                     RANSAC_MAX_ITERS)
    return 0 if mask is None else int(mask.sum())


def select_rotation(inliers: Sequence[int]) -> int:
    """Index of the winning turn given each turn's inlier count, index 0 being the fallback: the unique
    maximum if it has at least ``MIN_INLIERS`` inliers, else the fallback (ties and weak evidence)."""
    best = int(np.argmax(inliers))
    if inliers[best] < MIN_INLIERS or sum(count == inliers[best] for count in inliers) > 1:
        return 0
    return best
