"""Reference points for the motorcycle's "within 1/3 px" figure (bench_homography.py): what an estimator
reaches when the hard parts are given to it. Neither is a matcher; both use the ground truth.

1. Nearest pixel: every keypoint on its nearest integer disparity, no sub-pixel step. The fraction of valid
   ground-truth disparities within 1/3 px of an integer.
2. Oracle NCC: textured left pixels (mean |Sobel x| of the patch >= ``--texture``), the true row and a search
   over integer shifts centred on the true disparity (stage 1 given), then normalised cross-correlation of
   a (2r+1)^2 patch and a parabola through the peak (the classic sub-pixel step, x only: y is exact).
   Among the pixels it puts within 1 px, the fraction within 1/3 px is what a good classical sub-pixel
   step reaches on this pair with the epipolar geometry known; a matcher must also find y.

    python benchmarks/motorcycle_ceiling.py [--radius 5] [--step 3] [--texture 8]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import skimage.data


def nearest_pixel_ceiling(disp: np.ndarray) -> float:
    d = disp[np.isfinite(disp)]
    return float((np.abs(d - np.round(d)) < 1 / 3).mean())


def oracle_ncc_errors(left: np.ndarray, right: np.ndarray, disp: np.ndarray, radius: int, step: int,
                      texture: float, search: int = 3) -> np.ndarray:
    """x errors (px) of NCC + parabola disparities at textured left pixels, searched around the truth."""
    g0, g1 = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (left, right))
    h, w = g0.shape
    grad = np.abs(cv2.Sobel(g0, cv2.CV_32F, 1, 0))
    margin = radius + search + 1
    errors = []
    for y in range(margin, h - margin, step):
        for x in range(margin, w - margin, step):
            d = disp[y, x]
            if not np.isfinite(d) or grad[y - radius:y + radius + 1, x - radius:x + radius + 1].mean() < texture:
                continue
            x1 = int(round(x - d))
            if x1 - margin < 0 or x1 + margin >= w:
                continue
            p = g0[y - radius:y + radius + 1, x - radius:x + radius + 1]
            p = (p - p.mean()) / (p.std() + 1e-6)
            scores = np.empty(2 * search + 1)
            for k, s in enumerate(range(-search, search + 1)):
                q = g1[y - radius:y + radius + 1, x1 + s - radius:x1 + s + radius + 1]
                scores[k] = (p * (q - q.mean()) / (q.std() + 1e-6)).mean()
            k = int(np.argmax(scores))
            if k in (0, 2 * search):  # peak on the search border: no parabola
                continue
            a, b, c = scores[k - 1:k + 2]
            denom = a - 2 * b + c
            offset = 0.5 * (a - c) / denom if denom < 0 else 0.0
            errors.append(abs((x - d) - (x1 + k - search + offset)))
    return np.array(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--radius", type=int, default=5, help="patch radius (px)")
    parser.add_argument("--step", type=int, default=3, help="left pixels on a grid of this step")
    parser.add_argument("--texture", type=float, default=8.0, help="min mean |Sobel x| in the patch")
    args = parser.parse_args()
    left, right, disp = skimage.data.stereo_motorcycle()
    h, w = left.shape[0] // 8 * 8, left.shape[1] // 8 * 8  # the crop bench_homography.py matches
    left, right, disp = left[:h, :w], right[:h, :w], disp[:h, :w]
    print(f"nearest pixel: {nearest_pixel_ceiling(disp):.3f} of the valid disparities within 1/3 px of an integer")
    e = oracle_ncc_errors(left, right, disp, args.radius, args.step, args.texture)
    within1 = e < 1
    print(f"oracle NCC + parabola ({2 * args.radius + 1}px patches, true row, search centred on the truth): "
          f"{len(e)} pixels, within 1 px {within1.mean():.3f}, within 1/3 px {(e < 1 / 3).mean():.3f}, "
          f"among those within 1 px {(e[within1] < 1 / 3).mean():.3f}, median {np.median(e):.2f} px")


if __name__ == "__main__":
    main()
