"""The shipped vmatcher-t weights match real photos: a held-out image under a known homography and the
Middlebury motorcycle pair (both from scikit-image). Bounds sit well below the measured figures (README
model card), so they catch a broken or wrongly loaded file, not a small change in accuracy."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import vmatcher_hloc
from vmatcher_hloc.demo import disparity_errors, stereo_pair
from vmatcher_hloc.weights import shipped_weights

pytestmark = [pytest.mark.slow,  # real-weights forwards on photos
              pytest.mark.skipif(shipped_weights("vmatcher-t") is None, reason="no shipped vmatcher-t weights")]


@pytest.fixture(scope="module")
def matcher():
    return vmatcher_hloc.load_model("T", weights="shipped", precision="fp32", device="cpu")


def test_held_out_photo_under_a_known_homography(matcher) -> None:
    from skimage.data import coffee  # held out from training (configs/train_homography_t.yaml)

    gray = cv2.cvtColor(coffee(), cv2.COLOR_RGB2GRAY)
    image0 = cv2.resize(gray, (320, 240), interpolation=cv2.INTER_AREA)
    H = np.array([[0.95, 0.12, 10.0], [-0.08, 1.02, 6.0], [2e-5, 1e-4, 1.0]])  # ~7 degrees, mild perspective
    image1 = cv2.warpPerspective(image0, H, (320, 240), flags=cv2.INTER_LINEAR)
    out = matcher.match(image0, image1)
    k0, k1 = out["keypoints0"].astype(np.float64), out["keypoints1"].astype(np.float64)
    projected = cv2.perspectiveTransform(k0[None], H)[0]
    inside = (projected > 4).all(1) & (projected < [316, 236]).all(1)
    errors = np.linalg.norm(k1 - projected, axis=1)[inside]
    assert inside.sum() > 300
    assert np.median(errors) < 1.0 and (errors < 3).mean() > 0.85
    H_est, _ = cv2.findHomography(k0, k1, cv2.USAC_MAGSAC, 3.0)
    corners = np.array([[0, 0], [319, 0], [319, 239], [0, 239]], np.float64)[None]
    corner_error = np.linalg.norm(cv2.perspectiveTransform(corners, H_est) - cv2.perspectiveTransform(corners, H), axis=2)
    assert corner_error.mean() < 2.0


def test_middlebury_motorcycle_disparities(matcher) -> None:
    left, right, disparity = stereo_pair()
    out = matcher.match(left, right)  # the demo's path: keypoints in the original 741 x 500 pixels
    errors = disparity_errors(out["keypoints0"], out["keypoints1"], disparity)
    errors = errors[np.isfinite(errors)]
    assert len(errors) > 2000
    assert (errors < 1).mean() > 0.8 and (errors < 1 / 3).mean() > 0.45


def test_enlarged_input_is_more_precise_in_original_pixels(matcher) -> None:
    """resize_force 2x on a crop of the motorcycle pair: the fine stage is precise to a fraction of the pixels
    it sees, so errors in original pixels shrink (README, input scale)."""
    left, right, disparity = stereo_pair()
    crop = (slice(120, 376), slice(200, 584))  # 256 x 384, on the motorcycle
    pair = [np.ascontiguousarray(im[crop]) for im in (left, right)]
    fractions = []
    for kwargs in ({}, {"resize_max": 768, "resize_force": True}):
        out = matcher.match(*pair, **kwargs)
        errors = disparity_errors(out["keypoints0"], out["keypoints1"], disparity[crop])
        errors = errors[np.isfinite(errors)]
        assert len(errors) > 500
        fractions.append((errors < 1 / 3).mean())
    assert fractions[1] > fractions[0] + 0.08 and fractions[1] > 0.58, fractions
