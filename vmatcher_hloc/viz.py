"""Pictures: matches side by side (OpenCV); reconstructions are drawn by :mod:`vmatcher_hloc.sfm.viz`."""

from __future__ import annotations

import cv2
import numpy as np

from .images import ImageLike, load_gray255


def draw_matches(image0: ImageLike, image1: ImageLike, kpts0: np.ndarray, kpts1: np.ndarray,
                 correct: np.ndarray | None = None, max_lines: int = 2000, seed: int = 0) -> np.ndarray:
    """Side-by-side BGR picture of matches; lines green where ``correct`` is True, red where False, else
    yellow; at most ``max_lines`` (a seeded random subset)."""
    a, b = (cv2.cvtColor(load_gray255(img).round().astype(np.uint8), cv2.COLOR_GRAY2BGR) for img in (image0, image1))
    canvas = np.zeros((max(a.shape[0], b.shape[0]), a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[:a.shape[0], :a.shape[1]] = a
    canvas[:b.shape[0], a.shape[1]:] = b
    order = np.arange(len(kpts0))
    if len(order) > max_lines:
        order = np.random.default_rng(seed).choice(len(order), max_lines, replace=False)
    for i in order:
        color = (0, 255, 255) if correct is None else ((0, 200, 0) if correct[i] else (0, 0, 255))
        p0 = (int(round(kpts0[i][0])), int(round(kpts0[i][1])))
        p1 = (int(round(kpts1[i][0])) + a.shape[1], int(round(kpts1[i][1])))
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, color, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, color, -1, cv2.LINE_AA)
    return canvas


def write_image(path, image: np.ndarray) -> None:
    """``cv2.imwrite`` that raises (naming the file) instead of returning False."""
    if not cv2.imwrite(str(path), image):
        raise ValueError(f"cannot write picture {path}")
